"""CPU MuJoCo (float64) vs MuJoCo-Warp (float32): the same embodiment, start and actions agree.

All checks use 2 Go2 envs over 25 control steps (100 physics steps), the same
``EmbodimentSample`` (``EmbodimentSampler`` driven by the same seed) and the same initial state.

* **Converged solver, env level** (``make_env(backend="mujoco")`` vs ``make_env(backend="warp")``
  on a scene with 50 Newton / 50 line-search iterations): what remains is float32 vs float64
  rounding. Tolerances: qpos 1e-4, qvel 1e-3, observations 1e-3. Measured on warp's CPU device
  (seeds 0-3): qpos <= 1.7e-6, qvel <= 4.5e-5.
* **Converged solver, backend level** (the sample written through ``write_fields``, ctrl straight
  to the backends): same tolerances; measured qpos 6.7e-7, qvel 2.3e-5.
* **Project solver, env level** (4 Newton / 8 line-search iterations, as trained). C MuJoCo and
  mujoco_warp implement the *truncated* iterations differently, so discrete events (foot contact,
  frictionloss stick-slip, joint-limit activation) amplify the difference: about 1e-3 rad after
  the first contact, up to ~1e-1 rad after a limit hit. This is not a precision problem (see the
  converged checks) but it bounds how closely the two backends can be expected to agree.
  Tolerances (max abs over the run): trunk position 2e-2 m, quaternion 5e-2, joint positions
  0.2 rad, joint velocity 5 rad/s, applied torque 0.5 of the nominal limit, previous action
  exact. Measured (seed 0, actions U(-0.5, 0.5)): 3.7e-3 m, 1.3e-2, 8.1e-2 rad, 2.7 rad/s, 0.17;
  seeds 1-7: at most 2.6e-3 m, 4.6e-3, 1.5e-2 rad, 1.6 rad/s, 0.05. Printed with ``-s``.

Marked ``warp``; skipped when the warp backend does not import. Runs on ``--warp-device``
(warp's CPU device by default; kernels compile once, ~30 s cold on CPU).
"""

from __future__ import annotations

import copy
import dataclasses

import pytest
import torch

pytest.importorskip("mujoco_warp")
mujoco_warp_backend = pytest.importorskip("activeid.backends.mujoco_warp")

import activeid.envs.legged_env as legged_env  # noqa: E402
from activeid import keys  # noqa: E402
from activeid.backends.mujoco_cpu import MujocoCpuBackend  # noqa: E402
from activeid.envs import LeggedEnv  # noqa: E402
from activeid.factory import make_env  # noqa: E402
from activeid.randomization import EmbodimentSampler, RandomizationCfg  # noqa: E402
from activeid.robots import get_robot  # noqa: E402
from activeid.robots.builder import SUBSTEPS  # noqa: E402
from activeid.robots.model import RobotModel, load_robot_model  # noqa: E402

pytestmark = pytest.mark.warp

STEPS = 25
NUM_ENVS = 2
ACTION_SCALE = 0.5
CONVERGED_ITERATIONS = 50

# Converged solver: float32 vs float64 only.
CONVERGED_QPOS_ATOL = 1e-4
CONVERGED_QVEL_ATOL = 1e-3
CONVERGED_OBS_ATOL = 1e-3
# Project solver (truncated Newton), env level: see the module docstring.
ROOT_POS_ATOL = 2e-2
ROOT_QUAT_ATOL = 5e-2
JOINT_POS_ATOL = 0.2
JOINT_VEL_ATOL = 5.0
TORQUE_RATIO_ATOL = 0.5


@pytest.fixture(scope="module")
def device(pytestconfig: pytest.Config) -> str:
    """The warp device (``--warp-device``, CPU by default); skips for CUDA without a GPU."""
    dev = str(pytestconfig.getoption("--warp-device", default="cpu"))
    if dev.startswith("cuda") and not torch.cuda.is_available():
        pytest.skip("--warp-device cuda but torch sees no CUDA device")
    return dev


def _converged(robot: RobotModel) -> RobotModel:
    """A copy of ``robot`` whose scene runs Newton to convergence (50 / 50 iterations)."""
    mjmodel = copy.deepcopy(robot.mjmodel)
    mjmodel.opt.iterations = CONVERGED_ITERATIONS
    mjmodel.opt.ls_iterations = CONVERGED_ITERATIONS
    return dataclasses.replace(robot, mjmodel=mjmodel)


def _actions(num_joints: int, seed: int = 0) -> torch.Tensor:
    """``(STEPS, N, J)`` reproducible actions in ``[-ACTION_SCALE, ACTION_SCALE]``."""
    g = torch.Generator().manual_seed(seed)
    return ACTION_SCALE * (2 * torch.rand(STEPS, NUM_ENVS, num_joints, generator=g) - 1)


def _env_pair(device: str, seed: int = 0) -> tuple[LeggedEnv, LeggedEnv]:
    """A CPU and a warp env of 2 Go2s built from the same seed (same samples, same start)."""
    cpu = make_env(backend="mujoco", robots=("go2",), num_envs=NUM_ENVS, seed=seed)
    wrp = make_env(backend="warp", robots=("go2",), num_envs=NUM_ENVS, seed=seed, device=device)
    return cpu, wrp


def _run_pair(cpu: LeggedEnv, wrp: LeggedEnv, device: str) -> dict[str, float]:
    """Reset both envs, check they start identically, step both with the same actions.

    Returns:
        The max abs deviations over the run: ``root_pos`` (m), ``root_quat``, ``joint_pos``
        (rad), ``qvel``, ``joint_vel`` (rad/s, from the observation), ``torque_ratio``
        (applied torque / nominal limit) and ``obs`` (every float observation entry).
    """
    td_cpu, td_wrp = cpu.reset(), wrp.reset()
    # The same EmbodimentSample reached both simulators.
    assert torch.equal(td_cpu[keys.TRUE_JOINT_PHYSICAL], td_wrp[keys.TRUE_JOINT_PHYSICAL].cpu())
    sim_cpu, sim_wrp = cpu.blocks[0].backend, wrp.blocks[0].backend
    for name in ("body_mass", "body_pos", "jnt_range", "dof_armature", "actuator_gainprm"):
        torch.testing.assert_close(
            sim_wrp.read_field(name).cpu().double(), sim_cpu.read_field(name), rtol=1e-6, atol=1e-6
        )
    torch.testing.assert_close(sim_wrp.qpos.cpu().double(), sim_cpu.qpos, rtol=0, atol=1e-6)

    names = ("root_pos", "root_quat", "joint_pos", "qvel", "joint_vel", "torque_ratio", "obs")
    dev = dict.fromkeys(names, 0.0)
    for a in _actions(cpu.max_joints):
        td_cpu.set(keys.ACTION, a.clone())
        td_wrp.set(keys.ACTION, a.clone().to(device))
        out_cpu, out_wrp = cpu.step(td_cpu)["next"], wrp.step(td_wrp)["next"]
        diff = (sim_cpu.qpos - sim_wrp.qpos.cpu().double()).abs()
        # joint_state: [q - q_nom, qd / 10, previous action, tau / tau_nom]
        js = (out_cpu[keys.JOINT_STATE] - out_wrp[keys.JOINT_STATE].cpu()).abs()
        gs = (out_cpu[keys.GENERAL_STATE] - out_wrp[keys.GENERAL_STATE].cpu()).abs()
        assert (js[..., 2] == 0).all()
        assert torch.equal(out_cpu[keys.TERMINATED], out_wrp[keys.TERMINATED].cpu())
        for name, value in (
            ("root_pos", diff[:, :3]),
            ("root_quat", diff[:, 3:7]),
            ("joint_pos", diff[:, 7:]),
            ("qvel", (sim_cpu.qvel - sim_wrp.qvel.cpu().double()).abs()),
            ("joint_vel", 10.0 * js[..., 1]),
            ("torque_ratio", js[..., 3]),
            ("obs", torch.cat([js.flatten(1), gs], dim=1)),
        ):
            dev[name] = max(dev[name], value.max().item())
        td_cpu, td_wrp = out_cpu, out_wrp
    return dev


def _report(label: str, dev: dict[str, float]) -> None:
    """Print the measured deviations (visible with ``pytest -s``)."""
    print(
        f"\n{label} (go2, {STEPS} steps, max abs): "
        + ", ".join(f"{k}={v:.2e}" for k, v in dev.items())
    )


def test_backend_parity_env_converged_solver(device: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """With a converged solver, CPU and warp env trajectories agree to float32 rounding."""
    monkeypatch.setattr(
        legged_env, "load_robot_model", lambda spec: _converged(load_robot_model(spec))
    )
    dev = _run_pair(*_env_pair(device), device)
    _report("env parity, converged solver", dev)
    assert dev["root_pos"] < CONVERGED_QPOS_ATOL
    assert dev["root_quat"] < CONVERGED_QPOS_ATOL
    assert dev["joint_pos"] < CONVERGED_QPOS_ATOL
    assert dev["qvel"] < CONVERGED_QVEL_ATOL
    assert dev["obs"] < CONVERGED_OBS_ATOL


def test_backend_parity_env_project_solver(device: str) -> None:
    """With the project's truncated solver, CPU and warp env trajectories stay within bounds."""
    dev = _run_pair(*_env_pair(device), device)
    _report("env parity, project solver", dev)
    assert dev["root_pos"] < ROOT_POS_ATOL
    assert dev["root_quat"] < ROOT_QUAT_ATOL
    assert dev["joint_pos"] < JOINT_POS_ATOL
    assert dev["joint_vel"] < JOINT_VEL_ATOL
    assert dev["torque_ratio"] < TORQUE_RATIO_ATOL


def test_backend_parity_backend_converged_solver(device: str) -> None:
    """Same sample written to both backends, same ctrl: they differ only by float32 rounding."""
    robot = load_robot_model(get_robot("go2"))
    mjmodel = _converged(robot).mjmodel
    cpu = MujocoCpuBackend(mjmodel, NUM_ENVS)
    wrp = mujoco_warp_backend.MujocoWarpBackend(mjmodel, NUM_ENVS, device=device)
    sample = EmbodimentSampler(robot, RandomizationCfg()).sample(
        NUM_ENVS, torch.Generator().manual_seed(0)
    )
    fields = sample.model_fields(robot)
    cpu.write_fields(fields, recompute=True)
    wrp.write_fields(fields, recompute=True)

    qpos = torch.zeros(NUM_ENVS, mjmodel.nq, dtype=torch.float64)
    qpos[:, 2] = 0.35
    qpos[:, 3] = 1.0
    qpos[:, torch.as_tensor(robot.qpos_adr)] = sample.nominal_position
    mask = torch.ones(NUM_ENVS, dtype=torch.bool)
    qvel = torch.zeros(NUM_ENVS, mjmodel.nv, dtype=torch.float64)
    cpu.reset(mask, qpos, qvel)
    wrp.reset(mask.to(device), qpos.float().to(device), qvel.float().to(device))

    dev = {"qpos": 0.0, "qvel": 0.0}
    for a in _actions(robot.num_joints):
        ctrl = sample.nominal_position + sample.action_scale[:, None] * a.double()
        cpu.step(ctrl, SUBSTEPS)
        wrp.step(ctrl.float().to(device), SUBSTEPS)
        dev["qpos"] = max(dev["qpos"], (cpu.qpos - wrp.qpos.cpu().double()).abs().max().item())
        dev["qvel"] = max(dev["qvel"], (cpu.qvel - wrp.qvel.cpu().double()).abs().max().item())
    _report("backend parity, converged solver", dev)
    assert dev["qpos"] < CONVERGED_QPOS_ATOL
    assert dev["qvel"] < CONVERGED_QVEL_ATOL
