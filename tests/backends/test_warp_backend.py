"""MuJoCo-Warp backend: the contract, masking, model fields, overflow, and parity with CPU MuJoCo.

Runs on warp's CPU device by default (``--warp-device cuda`` on a GPU machine). Every backend has
3 worlds of the Go2 scene so that warp compiles each kernel once per session.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np
import pytest
import torch

pytest.importorskip("mujoco_warp")

from activeid.backends.base import RANDOMIZED_FIELDS, PhysicsBackend  # noqa: E402

pytestmark = pytest.mark.warp

N = 3
SUBSTEPS = 4


def _standing(
    backend: Any, standing: tuple[np.ndarray, np.ndarray]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Reset every world to the standing pose; return the full-batch ``(qpos, ctrl)``."""
    qpos0, ctrl0 = standing
    qpos = torch.as_tensor(qpos0, dtype=torch.float64).expand(backend.num_envs, -1).clone()
    ctrl = torch.as_tensor(ctrl0, dtype=torch.float64).expand(backend.num_envs, -1).clone()
    backend.reset(
        torch.ones(backend.num_envs, dtype=torch.bool),
        qpos,
        torch.zeros(backend.num_envs, backend.nv),
    )
    return qpos.to(backend.device), ctrl.to(backend.device)


def _up_z(quat: torch.Tensor) -> torch.Tensor:
    """World z component of the trunk's z axis from ``(..., 4)`` wxyz quaternions."""
    x, y = quat[..., 1], quat[..., 2]
    return 1.0 - 2.0 * (x * x + y * y)


def test_backend_conforms_to_physics_backend(
    make_warp_backend: Callable[..., Any], go2_mjmodel: Any
) -> None:
    """The backend satisfies PhysicsBackend, with float32 tensors of the right shapes."""
    b = make_warp_backend(N)
    assert isinstance(b, PhysicsBackend)
    assert b.dtype == torch.float32 and isinstance(b.device, torch.device)
    assert (b.nq, b.nv, b.nu) == (go2_mjmodel.nq, go2_mjmodel.nv, go2_mjmodel.nu)
    for t, shape in ((b.qpos, (N, b.nq)), (b.qvel, (N, b.nv)), (b.actuator_force, (N, b.nu))):
        assert t.shape == shape and t.dtype == torch.float32 and t.device == b.device
    assert b.overflow.shape == (N,) and b.overflow.dtype == torch.bool
    assert b.read_field("geom_aabb").shape == (N, go2_mjmodel.ngeom, 6)


def test_state_views_are_zero_copy(make_warp_backend: Callable[..., Any]) -> None:
    """Torch views alias the warp arrays: an in-place torch write is seen by mujoco_warp."""
    b = make_warp_backend(N)
    b.qpos[1, 0] = 1.25
    b.field_view("body_mass")[2, 1] = 7.5
    assert float(b.data.qpos.numpy()[1, 0]) == 1.25
    assert float(b.model.body_mass.numpy()[2, 1]) == 7.5


def test_step_advances_and_go2_stands(
    make_warp_backend: Callable[..., Any], go2_standing: Any
) -> None:
    """Stepping changes qpos, and a Go2 held at its nominal pose stays up for 50 control steps."""
    b = make_warp_backend(N)
    qpos, ctrl = _standing(b, go2_standing)
    b.step(ctrl, SUBSTEPS)
    assert not torch.equal(b.qpos, qpos.float())
    for _ in range(49):
        b.step(ctrl, SUBSTEPS)
    assert torch.isfinite(b.qpos).all() and torch.isfinite(b.qvel).all()
    assert (b.qpos[:, 2] > 0.15).all(), b.qpos[:, 2]
    assert (_up_z(b.qpos[:, 3:7]) > 0.9).all()
    assert (b.actuator_force.abs().sum(-1) > 0).all()
    assert not b.overflow.any()


def test_reset_mask_only_touches_masked_rows(
    make_warp_backend: Callable[..., Any], go2_standing: Any
) -> None:
    """reset(mask) sets the masked rows (state, overflow bits) and leaves the others untouched."""
    b = make_warp_backend(N)
    _, ctrl = _standing(b, go2_standing)
    for _ in range(3):
        b.step(ctrl, SUBSTEPS)
    b.overflow_bits.fill_(1)  # pretend every world overflowed (NEFC)
    before = {k: getattr(b, k).clone() for k in ("qpos", "qvel", "actuator_force", "ctrl")}
    mask = torch.tensor([True, False, True], device=b.device)
    new_qpos = torch.randn(N, b.nq, dtype=torch.float64)
    new_qvel = torch.randn(N, b.nv, dtype=torch.float64)
    b.reset(mask, new_qpos, new_qvel)
    for k, v in before.items():
        assert torch.equal(getattr(b, k)[1], v[1]), k
    torch.testing.assert_close(b.qpos[mask], new_qpos.float()[mask.cpu()].to(b.device))
    torch.testing.assert_close(b.qvel[mask], new_qvel.float()[mask.cpu()].to(b.device))
    assert (b.actuator_force[mask] == 0).all() and (b.ctrl[mask] == 0).all()
    assert b.overflow.tolist() == [False, True, False]


def test_write_fields_only_touches_given_rows_and_persists(
    make_warp_backend: Callable[..., Any], go2_standing: Any
) -> None:
    """write_fields changes only the given rows; values survive steps and other rows' resets."""
    b = make_warp_backend(N)
    qpos, ctrl = _standing(b, go2_standing)
    mass0, damp0 = b.read_field("body_mass"), b.read_field("dof_damping")
    env_ids = torch.tensor([1], device=b.device)
    mass = mass0[1:2] * 1.5
    damp = torch.full((1, b.nv), 0.25)
    b.write_fields({"body_mass": mass, "dof_damping": damp}, env_ids)
    for _ in range(3):
        b.step(ctrl, SUBSTEPS)
    b.reset(torch.tensor([True, False, True], device=b.device), qpos, torch.zeros(N, b.nv))
    b.step(ctrl, SUBSTEPS)
    mass1, damp1 = b.read_field("body_mass"), b.read_field("dof_damping")
    torch.testing.assert_close(mass1[1], mass[0])
    torch.testing.assert_close(damp1[1], damp[0].float())
    for row in (0, 2):
        assert torch.equal(mass1[row], mass0[row]) and torch.equal(damp1[row], damp0[row])
    assert not torch.equal(b.qpos[0], b.qpos[1])  # the heavier world moves differently


def test_write_fields_rejects_unknown_fields_and_bad_shapes(
    make_warp_backend: Callable[..., Any],
) -> None:
    """Writing a shared field or a wrongly shaped value fails with an actionable error."""
    b = make_warp_backend(N)
    with pytest.raises(KeyError, match="per world"):
        b.write_fields({"geom_friction": torch.zeros(N, 24, 3)})
    with pytest.raises(ValueError, match="expected shape"):
        b.write_fields({"body_mass": torch.zeros(2, 14)}, torch.tensor([0]))


def test_set_const_updates_derived_fields(
    make_warp_backend: Callable[..., Any], go2_mjmodel: Any
) -> None:
    """recompute=True refreshes subtree mass, invweights and geom bounds of the written worlds."""
    b = make_warp_backend(N)
    sub0, inv0, rb0 = (
        b.read_field("body_subtreemass"),
        b.read_field("dof_invweight0"),
        b.read_field("geom_rbound"),
    )
    mass = b.read_field("body_mass")[2:3]
    mass[0, 1] += 5.0  # trunk +5 kg
    b.write_fields({"body_mass": mass}, torch.tensor([2], device=b.device), recompute=False)
    assert torch.equal(b.read_field("body_subtreemass"), sub0)  # stale until recomputed
    b.write_fields({"body_mass": mass}, torch.tensor([2], device=b.device), recompute=True)
    sub, inv = b.read_field("body_subtreemass"), b.read_field("dof_invweight0")
    torch.testing.assert_close(sub[2, 0], sub0[2, 0] + 5.0)
    assert (inv[2, :3] < inv0[2, :3]).all()  # heavier base: smaller translational inverse weight
    # Other worlds: unchanged up to float32 rounding (set_const recomputes every world).
    torch.testing.assert_close(sub[:2], sub0[:2])
    torch.testing.assert_close(inv[:2], inv0[:2])

    g = next(
        i
        for i in range(go2_mjmodel.ngeom)
        if go2_mjmodel.geom_type[i] == mujoco.mjtGeom.mjGEOM_SPHERE
    )
    size = b.read_field("geom_size")[0:1]
    size[0, g, 0] *= 2.0
    b.write_fields({"geom_size": size}, torch.tensor([0], device=b.device))
    rb = b.read_field("geom_rbound")
    torch.testing.assert_close(rb[0, g], 2.0 * rb0[0, g])
    torch.testing.assert_close(b.read_field("geom_aabb")[0, g, 3:], size[0, g, [0, 0, 0]])
    torch.testing.assert_close(rb[1:], rb0[1:])


def test_get_set_state_continues_bit_for_bit(
    make_warp_backend: Callable[..., Any], go2_standing: Any
) -> None:
    """Restoring a get_state snapshot (state and model fields) replays the same trajectory."""
    b = make_warp_backend(N)
    _, ctrl = _standing(b, go2_standing)
    for _ in range(2):
        b.step(ctrl, SUBSTEPS)
    snap = b.get_state()
    assert {"qpos", "qvel", "qacc_warmstart", "body_mass", "dof_invweight0"} <= set(snap)
    for _ in range(2):
        b.step(ctrl, SUBSTEPS)
    q_a = b.qpos.clone()
    b.write_fields({"body_mass": b.read_field("body_mass") * 2.0})
    b.set_state(snap)
    assert torch.equal(b.read_field("body_mass"), snap["body_mass"])
    for _ in range(2):
        b.step(ctrl, SUBSTEPS)
    if b.device.type == "cpu":
        assert torch.equal(b.qpos, q_a)
    else:  # GPU atomics are not bit-reproducible by default (opt.deterministic)
        torch.testing.assert_close(b.qpos, q_a, atol=1e-5, rtol=0)
    with pytest.raises(KeyError, match="unknown state key"):
        b.set_state({"nope": torch.zeros(1)})


def test_overflow_flags_small_buffers_without_abort(
    make_warp_backend: Callable[..., Any], go2_standing: Any
) -> None:
    """Too few constraint rows or contacts set the overflow flag (the simulation keeps running)."""
    b = make_warp_backend(N, njmax=8)  # 12 friction-loss rows alone exceed it
    _, ctrl = _standing(b, go2_standing)
    b.step(ctrl, 1)
    assert b.overflow.all()
    b = make_warp_backend(N, nconmax=1)  # a pool of 3 contacts for 3 standing robots
    _, ctrl = _standing(b, go2_standing)
    for _ in range(10):
        b.step(ctrl, SUBSTEPS)
    assert b.overflow.all()  # the contact pool is shared: mujoco_warp flags every world


def _cpu_models(mjm: mujoco.MjModel, backend: Any) -> list[mujoco.MjModel]:
    """One CPU MjModel per world holding that world's (float32) values of RANDOMIZED_FIELDS."""
    out = []
    values = {name: backend.read_field(name).double().cpu().numpy() for name in RANDOMIZED_FIELDS}
    for i in range(backend.num_envs):
        m = copy.deepcopy(mjm)
        for name, value in values.items():
            getattr(m, name)[:] = value[i]
        mujoco.mj_setConst(m, mujoco.MjData(m))
        out.append(m)
    return out


def _randomized_fields(mjm: mujoco.MjModel) -> dict[str, torch.Tensor]:
    """Three distinct embodiments: inertial, geometric, joint and actuator fields all differ."""
    names = (
        "body_mass",
        "body_ipos",
        "body_pos",
        "jnt_axis",
        "geom_size",
        "dof_damping",
        "dof_armature",
        "dof_frictionloss",
        "jnt_stiffness",
        "actuator_gainprm",
        "actuator_biasprm",
    )
    f = {
        k: torch.as_tensor(getattr(mjm, k), dtype=torch.float64)
        .expand(N, *getattr(mjm, k).shape)
        .clone()
        for k in names
    }
    r = torch.arange(N, dtype=torch.float64) - 1.0  # -1, 0, 1
    calves = [i for i in range(mjm.nbody) if mjm.body(i).name.endswith("calf")]
    feet = [i for i in range(mjm.ngeom) if mjm.geom_type[i] == mujoco.mjtGeom.mjGEOM_SPHERE]
    f["body_mass"][:, 1] *= 1.0 + 0.2 * r  # trunk mass
    f["body_ipos"][:, 1, 0] += 0.02 * r  # trunk COM
    f["body_pos"][:, calves] *= (1.0 + 0.1 * r)[:, None, None]  # thigh length
    tilt = 0.05 * r[:, None]
    axis = f["jnt_axis"][:, 1:] + tilt[..., None] * torch.tensor([0.0, 0.0, 1.0])
    f["jnt_axis"][:, 1:] = axis / axis.norm(dim=-1, keepdim=True)
    f["geom_size"][:, feet, 0] *= (1.0 + 0.2 * r)[:, None]  # foot radius
    f["dof_damping"][:, 6:] = 0.3 * (r[:, None] + 1.0)
    f["dof_armature"][:, 6:] = 0.01 * (r[:, None] + 1.0)
    f["dof_frictionloss"][:, 6:] *= (1.0 + 0.5 * r)[:, None]
    f["jnt_stiffness"][:, 1:] = 2.0 * (r[:, None] + 1.0)
    kp = 20.0 * (1.0 + 0.25 * r)
    f["actuator_gainprm"][:, :, 0] = kp[:, None]
    f["actuator_biasprm"][:, :, 1] = -kp[:, None]
    return f


#: ``converged``: the Newton solver runs to convergence, so only float32 vs float64 differs
#: (measured on warp's CPU device: qpos 5e-7, qvel 2e-5, actuator_force 1e-5). ``production``: the
#: scene's 4 Newton / 8 line-search iterations. Once a world hits the cap (here after ~15 control
#: steps) the two implementations stop at different unconverged points and drift apart (measured:
#: qpos 2e-3, qvel 0.11, actuator_force 0.07 N m), so that case only guards against gross errors.
#: Tuple: (solver options, atol qpos, atol qvel, atol actuator_force).
PARITY_CASES: dict[str, tuple[dict[str, float], float, float, float]] = {
    "converged": ({"iterations": 100, "ls_iterations": 50, "tolerance": 1e-10}, 1e-4, 1e-3, 1e-3),
    "production": ({}, 2e-2, 1.0, 1.0),
}


@pytest.mark.parametrize("case", list(PARITY_CASES))
def test_parity_with_cpu_mujoco(
    make_warp_backend: Callable[..., Any], go2_mjmodel: Any, go2_standing: Any, case: str
) -> None:
    """20 control steps (4 substeps) of 3 randomized Go2 worlds match mujoco.mj_step.

    Inputs are identical: the CPU models get the warp worlds' float32 field values (geom bounds as
    recomputed by set_const), then mj_setConst; controls follow a sine around the nominal pose.
    """
    opts, atol_qpos, atol_qvel, atol_force = PARITY_CASES[case]
    mjm = copy.deepcopy(go2_mjmodel)
    for k, v in opts.items():
        setattr(mjm.opt, k, v)
    b = make_warp_backend(N, mjmodel=mjm)
    b.write_fields(_randomized_fields(mjm))
    models = _cpu_models(mjm, b)
    datas = [mujoco.MjData(m) for m in models]

    _, ctrl = _standing(b, go2_standing)
    for d in datas:
        d.qpos[:] = b.qpos[0].double().cpu().numpy()
    for t in range(20):
        c = ctrl + 0.2 * np.sin(0.3 * t)
        b.step(c, SUBSTEPS)
        for i, (m, d) in enumerate(zip(models, datas, strict=True)):
            d.ctrl[:] = c[i].cpu().numpy()
            for _ in range(SUBSTEPS):
                mujoco.mj_step(m, d)
    ref = {
        k: torch.as_tensor(np.stack([getattr(d, k) for d in datas]), dtype=torch.float32)
        for k in ("qpos", "qvel", "actuator_force")
    }
    torch.testing.assert_close(b.qpos.cpu(), ref["qpos"], atol=atol_qpos, rtol=0)
    torch.testing.assert_close(b.qvel.cpu(), ref["qvel"], atol=atol_qvel, rtol=0)
    torch.testing.assert_close(
        b.actuator_force.cpu(), ref["actuator_force"], atol=atol_force, rtol=0
    )
    assert (ref["qpos"][:, 2] > 0.15).all()  # still standing: a meaningful comparison
    assert (ref["qpos"][0] - ref["qpos"][2]).abs().max() > 1e-2  # the worlds really differ


@pytest.mark.gpu
def test_cuda_graph_replay_matches_eager(
    make_warp_backend: Callable[..., Any], go2_standing: Any
) -> None:
    """On CUDA (--warp-device cuda), graph-replayed step/reset/set_const match eager launches."""
    eager, graphed = make_warp_backend(N, graph=False), make_warp_backend(N, graph=True)
    if not graphed.device.type == "cuda":
        pytest.skip("needs --warp-device cuda")
    mass = eager.read_field("body_mass") * torch.tensor([[0.9], [1.0], [1.1]], device=eager.device)
    for b in (eager, graphed):
        b.write_fields({"body_mass": mass})
        _, ctrl = _standing(b, go2_standing)
        for _ in range(5):
            b.step(ctrl, SUBSTEPS)
        b.reset(
            torch.tensor([True, False, False], device=b.device),
            b.qpos.double(),
            b.qvel.double() * 0,
        )
        for _ in range(5):
            b.step(ctrl, SUBSTEPS)
    torch.testing.assert_close(graphed.qpos, eager.qpos, atol=1e-4, rtol=0)
    torch.testing.assert_close(
        graphed.read_field("body_subtreemass"), eager.read_field("body_subtreemass")
    )


@pytest.mark.gpu
def test_deterministic_stepping_repeats_bitwise(
    make_warp_backend: Callable[..., Any], go2_mjmodel: Any, go2_standing: Any
) -> None:
    """On CUDA with ``deterministic=True``, two backends given the same motion without constraint
    rows (the robot 3 m above the floor for 20 control steps, random targets, joint friction
    zeroed) reach bitwise the same states.

    Only such motion: mujoco_warp 4.0.0's contact sort and canonical constraint-row order are
    stubs, and every joint friction (stiction) is a constraint row. With the robot's friction
    kept, this motion (12 rows per step) ended with different states on an H100 (2026-12-21)."""
    frictionless = copy.deepcopy(go2_mjmodel)
    frictionless.dof_frictionloss[:] = 0.0
    runs = [make_warp_backend(N, mjmodel=frictionless, deterministic=True) for _ in range(2)]
    if not runs[0].device.type == "cuda":
        pytest.skip("needs --warp-device cuda")
    gen = torch.Generator().manual_seed(0)
    ctrls = [torch.rand(N, runs[0].nu, generator=gen) * 2 - 1 for _ in range(20)]
    for b in runs:
        assert b.model.opt.deterministic
        qpos, ctrl = _standing(b, go2_standing)
        qpos[:, 2] += 3.0
        b.reset(torch.ones(N, dtype=torch.bool, device=b.device), qpos, b.qvel.double() * 0)
        for c in ctrls:
            b.step(ctrl + c.to(b.device), SUBSTEPS)
            assert (b.nefc == 0).all()  # no contact, no limit, no friction row
        assert (b.qpos[:, 2] > 1.0).all()
    one, two = runs
    gaps = [(one.qpos - two.qpos).abs().max().item(), (one.qvel - two.qvel).abs().max().item()]
    assert torch.equal(one.qpos, two.qpos) and torch.equal(one.qvel, two.qvel), gaps


@pytest.mark.gpu
def test_step_joins_a_torch_cuda_graph(
    make_warp_backend: Callable[..., Any], go2_standing: Any
) -> None:
    """step() called inside torch.cuda.graph, with torch ops around it, replays like eager calls."""
    eager, graphed = make_warp_backend(N), make_warp_backend(N)
    if graphed.device.type != "cuda":
        pytest.skip("needs --warp-device cuda")
    for b in (eager, graphed):
        _, target = _standing(b, go2_standing)
        b.step(target, SUBSTEPS)  # warm-up: compiles kernels outside any capture

    def policy_step(b: Any) -> None:
        b.step(target + 0.05 * b.qvel[:, 6:], SUBSTEPS)  # a torch op feeding the physics

    g = torch.cuda.CUDAGraph()
    stream = torch.cuda.Stream(device=graphed.device)
    stream.wait_stream(torch.cuda.current_stream(graphed.device))
    with torch.cuda.graph(g, stream=stream):
        policy_step(graphed)
    for _ in range(5):
        g.replay()
        policy_step(eager)
    torch.cuda.synchronize(graphed.device)
    torch.testing.assert_close(graphed.qpos, eager.qpos, atol=1e-4, rtol=0)
