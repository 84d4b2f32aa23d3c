"""The :class:`~activeid.backends.base.PhysicsBackend` contract, for every available backend.

Parametrized over ``_AVAILABLE_BACKENDS`` (built from the availability flags, TorchRL style):
``mujoco`` always, ``warp`` (marked ``warp``) when ``activeid.backends.mujoco_warp`` imports. Warp
runs on the device of ``--warp-device`` (``tests/conftest.py``; warp's CPU device by default) with
2 worlds. On the CPU device its kernels compile on first use and are cached in ``~/.cache/warp``
(or ``--warp-cache-dir``): the 7 warp tests take ~36 s with a cold cache (2-core Xeon; ~23 s of it
the step kernels, ~3 s ``set_const``, ~2 s ``reset_data``) and ~4 s warm.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable

import pytest
import torch

from activeid.backends import PhysicsBackend
from activeid.robots import get_robot
from activeid.robots.builder import SUBSTEPS
from activeid.robots.model import RobotModel, load_robot_model

_has_warp = (
    importlib.util.find_spec("warp") is not None
    and importlib.util.find_spec("mujoco_warp") is not None
)

_AVAILABLE_BACKENDS = [
    pytest.param("mujoco", id="mujoco"),
    pytest.param(
        "warp",
        id="warp",
        marks=[
            pytest.mark.warp,
            pytest.mark.skipif(not _has_warp, reason="needs warp-lang and mujoco-warp"),
        ],
    ),
]

NUM_ENVS = 2


@pytest.fixture(scope="module")
def go2() -> RobotModel:
    """The Go2's compiled nominal model (shared; never mutated)."""
    return load_robot_model(get_robot("go2"))


@pytest.fixture(params=_AVAILABLE_BACKENDS)
def make_backend(request: pytest.FixtureRequest, go2: RobotModel) -> Callable[[], PhysicsBackend]:
    """Factory of a fresh 2-env backend of the parametrized kind."""
    name = request.param
    if name == "mujoco":
        from activeid.backends.mujoco_cpu import MujocoCpuBackend

        return lambda: MujocoCpuBackend(go2.mjmodel, NUM_ENVS)
    pytest.importorskip("mujoco_warp")
    module = pytest.importorskip("activeid.backends.mujoco_warp")
    device = request.config.getoption("--warp-device", default="cpu")
    if str(device).startswith("cuda") and not torch.cuda.is_available():
        pytest.skip("--warp-device cuda but torch sees no CUDA device")
    return lambda: module.MujocoWarpBackend(go2.mjmodel, NUM_ENVS, device=device)


def _standing(sim: PhysicsBackend, go2: RobotModel, height: float = 0.35) -> torch.Tensor:
    """``(N, nq)`` the nominal pose with the trunk at ``height`` (m), in the backend's dtype."""
    qpos = torch.zeros(sim.num_envs, sim.nq, dtype=sim.dtype, device=sim.device)
    qpos[:, 2] = height
    qpos[:, 3] = 1.0
    home = go2.nominal["home"].to(sim.device, sim.dtype)
    qpos[:, torch.as_tensor(go2.qpos_adr, device=sim.device)] = home
    return qpos


def _home_ctrl(sim: PhysicsBackend, go2: RobotModel) -> torch.Tensor:
    """``(N, nu)`` PD targets at the nominal pose."""
    return go2.nominal["home"].to(sim.device, sim.dtype).expand(sim.num_envs, sim.nu).clone()


def _reset_all(sim: PhysicsBackend, go2: RobotModel) -> None:
    """Put every env at the nominal standing pose, at rest."""
    mask = torch.ones(sim.num_envs, dtype=torch.bool, device=sim.device)
    zeros = torch.zeros(sim.num_envs, sim.nv, dtype=sim.dtype, device=sim.device)
    sim.reset(mask, _standing(sim, go2), zeros)


def test_backend_satisfies_protocol(make_backend: Callable[[], PhysicsBackend]) -> None:
    """The backend is a PhysicsBackend with consistent sizes, dtypes and devices."""
    sim = make_backend()
    assert isinstance(sim, PhysicsBackend)
    assert sim.num_envs == NUM_ENVS
    assert sim.dtype in (torch.float32, torch.float64)
    shapes = {"qpos": sim.nq, "qvel": sim.nv, "actuator_force": sim.nu}
    for name, width in shapes.items():
        value = getattr(sim, name)
        assert value.shape == (NUM_ENVS, width), name
        assert value.dtype == sim.dtype and value.device.type == sim.device.type, name


def test_backend_step_advances_qpos(
    make_backend: Callable[[], PhysicsBackend], go2: RobotModel
) -> None:
    """One control step moves qpos (the robot settles under gravity) and stays finite."""
    sim = make_backend()
    _reset_all(sim, go2)
    before = sim.qpos.clone()
    sim.step(_home_ctrl(sim, go2), SUBSTEPS)
    after = sim.qpos.clone()
    assert torch.isfinite(after).all()
    assert ((after - before).abs().amax(-1) > 1e-5).all()
    assert (after[:, 2] < before[:, 2]).all()  # dropped from 5 mm above its standing height
    assert torch.isfinite(sim.actuator_force).all()


def test_backend_reset_mask_only_touches_masked_rows(
    make_backend: Callable[[], PhysicsBackend], go2: RobotModel
) -> None:
    """reset(mask) sets exactly the masked rows' state, with no torque applied yet (a reset row's
    ``actuator_force`` is 0, not the PD law's pull at the new pose, which depends on the true
    gains and limits), and leaves the others bitwise unchanged."""
    sim = make_backend()
    _reset_all(sim, go2)
    for _ in range(3):
        sim.step(_home_ctrl(sim, go2), SUBSTEPS)
    qpos_before, qvel_before = sim.qpos.clone(), sim.qvel.clone()
    force_before = sim.actuator_force.clone()

    new_qpos = _standing(sim, go2, height=0.5)
    new_qvel = torch.full((sim.num_envs, sim.nv), 0.25, dtype=sim.dtype, device=sim.device)
    mask = torch.tensor([True, False], device=sim.device)
    sim.reset(mask, new_qpos, new_qvel)

    assert torch.equal(sim.qpos[0], new_qpos[0])
    assert torch.equal(sim.qvel[0], new_qvel[0])
    assert not sim.actuator_force[0].any()
    assert torch.equal(sim.qpos[1], qpos_before[1])
    assert torch.equal(sim.qvel[1], qvel_before[1])
    assert torch.equal(sim.actuator_force[1], force_before[1])


def test_backend_snapshot_restores_the_reported_outputs(
    make_backend: Callable[[], PhysicsBackend], go2: RobotModel
) -> None:
    """set_state(get_state()) restores what the env reads (qpos, qvel, actuator_force) bit for
    bit, and the simulation continues from there as it did the first time."""
    sim = make_backend()
    _reset_all(sim, go2)
    ctrl = _home_ctrl(sim, go2)
    sim.step(ctrl, SUBSTEPS)
    snapshot = sim.get_state()
    seen = [sim.qpos.clone(), sim.qvel.clone(), sim.actuator_force.clone()]
    sim.step(ctrl, SUBSTEPS)
    after = sim.qpos.clone()
    sim.set_state(snapshot)
    for restored, expected in zip((sim.qpos, sim.qvel, sim.actuator_force), seen, strict=True):
        assert torch.equal(restored, expected)
    sim.step(ctrl, SUBSTEPS)
    if sim.device.type == "cpu":
        assert torch.equal(sim.qpos, after)
    else:  # GPU atomics are not bit-reproducible by default
        torch.testing.assert_close(sim.qpos, after, atol=1e-5, rtol=0)


def test_backend_write_fields_only_touches_given_rows(
    make_backend: Callable[[], PhysicsBackend],
) -> None:
    """write_fields(env_ids) changes the listed rows only."""
    sim = make_backend()
    mass = sim.read_field("body_mass").clone()
    damping = sim.read_field("dof_damping").clone()
    sim.write_fields(
        {"body_mass": mass[1:] * 1.5, "dof_damping": damping[1:] + 0.3},
        env_ids=torch.tensor([1]),
        recompute=True,
    )
    new_mass, new_damping = sim.read_field("body_mass"), sim.read_field("dof_damping")
    assert torch.equal(new_mass[0], mass[0])
    assert torch.equal(new_damping[0], damping[0])
    torch.testing.assert_close(new_mass[1], mass[1] * 1.5)
    torch.testing.assert_close(new_damping[1], damping[1] + 0.3)


def test_backend_write_fields_persist_through_reset_and_steps(
    make_backend: Callable[[], PhysicsBackend], go2: RobotModel
) -> None:
    """Written model fields survive reset() and step() (randomization persists)."""
    sim = make_backend()
    mass = sim.read_field("body_mass").clone()
    sim.write_fields({"body_mass": mass * 1.2}, recompute=True)
    written = sim.read_field("body_mass").clone()
    _reset_all(sim, go2)
    sim.step(_home_ctrl(sim, go2), SUBSTEPS)
    sim.reset(
        torch.tensor([False, True], device=sim.device),
        _standing(sim, go2),
        torch.zeros(sim.num_envs, sim.nv, dtype=sim.dtype, device=sim.device),
    )
    assert torch.equal(sim.read_field("body_mass"), written)


def test_backend_recompute_updates_subtreemass(
    make_backend: Callable[[], PhysicsBackend],
) -> None:
    """recompute=True refreshes body_subtreemass after a body_mass write (that row only); every
    backend reads body_subtreemass (no skip: a backend that cannot read it breaks the contract)."""
    sim = make_backend()
    sub_before = sim.read_field("body_subtreemass").clone()
    mass = sim.read_field("body_mass").clone()
    # Body 0 is the world: its subtree holds the whole scene.
    torch.testing.assert_close(sub_before[:, 0], mass.sum(-1), rtol=1e-5, atol=1e-5)
    new = mass[:1] * 2.0
    sim.write_fields({"body_mass": new}, env_ids=torch.tensor([0]), recompute=True)
    sub = sim.read_field("body_subtreemass")
    torch.testing.assert_close(sub[0, 0], new[0].sum(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(sub[1], sub_before[1])


def test_backend_overflow_is_bool_vector(
    make_backend: Callable[[], PhysicsBackend], go2: RobotModel
) -> None:
    """The overflow flag is an (N,) bool tensor, False for a robot standing on the floor."""
    sim = make_backend()
    _reset_all(sim, go2)
    sim.step(_home_ctrl(sim, go2), SUBSTEPS)
    flag = sim.overflow
    assert isinstance(flag, torch.Tensor)
    assert flag.shape == (NUM_ENVS,) and flag.dtype == torch.bool
    assert not flag.any()
