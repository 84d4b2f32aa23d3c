"""The device-resident embodiment pool: consistent constants, masked resets, determinism, resume."""

from __future__ import annotations

import copy

import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDictBase

from activeid.envs import LeggedEnv
from activeid.factory import make_env
from activeid.pool import DERIVED_FIELDS


def _pool_env(seed: int = 0, backend: str = "mujoco", **kw: object):  # noqa: ANN202
    return make_env(
        backend=backend,
        robots=("go2", "t1"),
        num_envs=4,
        seed=seed,
        pool_size=8,
        pool_refresh=3,
        init_joint_noise=0.05,
        **kw,
    )


def _run(env, steps: int, seed: int = 1) -> torch.Tensor:  # noqa: ANN001
    gen = torch.Generator().manual_seed(seed)
    td = env.reset()
    out = []
    for _ in range(steps):
        td["action"] = torch.rand(env.action_spec.shape, generator=gen) * 2 - 1
        td, nxt = env.step_and_maybe_reset(td)
        out.append(td["next", "obs", "joint_state"].clone())
        td = nxt
    return torch.stack(out)


def _model_arrays(m: mujoco.MjModel) -> dict[str, np.ndarray]:
    """Every array of an ``MjModel`` (and its statistics), copied, but the cameras' and lights'
    (rendering only)."""
    out = {f"stat.{k}": np.array(getattr(m.stat, k)) for k in ("meaninertia", "meanmass")}
    for name in dir(m):
        if name.startswith(("_", "cam_", "light_")):
            continue
        value = getattr(m, name, None)
        if isinstance(value, np.ndarray):
            out[name] = value.copy()
    return out


def test_pool_reset_writes_consistent_derived_constants() -> None:
    """After a pool reset, re-running mj_setConst changes nothing in any env's model: the pool
    writes every constant it derives that the simulation reads (geometry frames and bounds
    included), not only the invweights."""
    env = _pool_env()
    env.reset()
    for block in env.blocks:
        for m in block.backend.models:
            fresh = copy.copy(m)
            mujoco.mj_setConst(fresh, mujoco.MjData(fresh))
            after = _model_arrays(fresh)
            for name, value in _model_arrays(m).items():
                np.testing.assert_allclose(value, after[name], rtol=1e-12, atol=1e-12, err_msg=name)


def test_pool_partial_reset_touches_only_masked_rows() -> None:
    """A masked reset from the pool changes the masked row's embodiment and state only."""
    env = _pool_env()
    td = env.reset()
    for _ in range(3):
        td["action"] = torch.zeros(env.action_spec.shape)
        td = env.step(td)["next"]
    before_mass = [m.body_mass.copy() for m in env.blocks[0].backend.models]
    before_target = td["target", "general"].clone()
    before_qpos = env.blocks[0].backend.qpos
    mask = torch.tensor([[False], [True], [False], [False]])
    for _ in range(5):  # draws may repeat an entry; some draw must change row 1
        out = env.reset(td.clone().set("_reset", mask))
        if not torch.equal(out["target", "general"][1], before_target[1]):
            break
    assert not torch.equal(out["target", "general"][1], before_target[1])
    torch.testing.assert_close(
        out["target", "general"][[0, 2, 3]], before_target[[0, 2, 3]], rtol=0, atol=0
    )
    np.testing.assert_array_equal(env.blocks[0].backend.models[0].body_mass, before_mass[0])
    assert torch.equal(env.blocks[0].backend.qpos[0], before_qpos[0])
    assert out["step_count"][1].item() == 0


def test_pool_runs_are_deterministic_and_seed_dependent() -> None:
    """Same seed and actions give identical trajectories with pools; another seed differs."""
    a, b = _run(_pool_env(0), 12), _run(_pool_env(0), 12)
    assert torch.equal(a, b)
    assert not torch.equal(a, _run(_pool_env(7), 12))


def test_pool_refresh_replaces_entries_and_state_resumes_exactly() -> None:
    """refresh_pools replaces entries; get_state/set_state (pools included) resume bit for bit."""
    env = _pool_env()
    pool = env.blocks[0].pool
    old = pool.entries["general_phys"].clone()
    env.refresh_pools()
    changed = (pool.entries["general_phys"] != old).any(-1)
    assert int(changed.sum()) == 3 and pool.sampled == 8 + 3
    td = env.reset()
    state = env.get_state()
    actions = [torch.rand(env.action_spec.shape) * 2 - 1 for _ in range(8)]

    def roll() -> torch.Tensor:
        t, out = td.clone(), []
        for a in actions:
            t["action"] = a
            t, nxt = env.step_and_maybe_reset(t)
            out.append(t["next", "obs", "joint_state"].clone())
            t = nxt
        env.refresh_pools()
        return torch.stack(out)

    first = roll()
    env.set_state(state)
    assert torch.equal(first, roll())


def test_pool_saved_without_collision_geometry_loads_and_starts_at_the_nominal_height() -> None:
    """A pool saved before its entries held their collision geometry loads with a warning; its
    starts then take the nominal pose's height (as in the run that saved it), not a height from
    the fresh pool's own geometry, which belongs to other embodiments."""
    from activeid.descriptions import START_GEOMETRY_KEYS

    env = _pool_env()
    state = env.get_state()
    for pool_state in state["pools"]:
        for key in START_GEOMETRY_KEYS:
            del pool_state["entries"][key]
    other = _pool_env(seed=5)
    with pytest.warns(UserWarning, match="no collision geometry"):
        other.set_state(state)
    assert not any(b.pool.start_geometry for b in other.blocks)
    resaved = other.get_state()
    other.reset()
    b = other.blocks[0]
    height = b.backend.qpos[:, 2].float()
    torch.testing.assert_close(height, other.spawn_height[b.rows] + 0.005)
    # Saved again, the pool still has no geometry of its own embodiments: the fresh pool's
    # (other embodiments') is not saved as if it were theirs.
    assert not any(key in p["entries"] for p in resaved["pools"] for key in START_GEOMETRY_KEYS)
    third = _pool_env(seed=6)
    with pytest.warns(UserWarning, match="no collision geometry"):
        third.set_state(resaved)
    assert not any(b.pool.start_geometry for b in third.blocks)


def test_pool_with_collision_geometry_loads_into_an_env_without_joint_noise() -> None:
    """A pool saved with joint noise (entries with collision geometry) loads into an env without
    noise, whose pool keeps no geometry: the entries it keeps are restored."""
    noisy = _pool_env()
    state = noisy.get_state()
    plain = make_env(
        backend="mujoco", robots=("go2", "t1"), num_envs=4, seed=3, pool_size=8, pool_refresh=3
    )
    plain.set_state(state)
    for a, b in zip(noisy.blocks, plain.blocks, strict=True):
        assert not b.pool.start_geometry and "collider_pos" not in b.pool.entries
        for key, value in b.pool.entries.items():
            assert torch.equal(value, a.pool.entries[key]), key


def test_pool_refresh_goes_round_the_pool_and_resumes_where_it_was() -> None:
    """Refreshes replace the oldest entries in turn (3 then 3 more of 8, not the same 3 again),
    and a restored state continues the round where the saved run was."""
    env = _pool_env()
    pool = env.blocks[0].pool
    old = pool.entries["general_phys"].clone()
    env.refresh_pools()
    env.refresh_pools()
    changed = (pool.entries["general_phys"] != old).any(-1)
    assert changed.nonzero().flatten().tolist() == [0, 1, 2, 3, 4, 5]
    state = env.get_state()
    env.refresh_pools()
    after = pool.entries["general_phys"].clone()
    other = _pool_env(seed=5)
    other.set_state(state)
    other.refresh_pools()
    assert torch.equal(other.blocks[0].pool.entries["general_phys"], after)


def _roll_with_partial_resets(env: LeggedEnv, actions: list[torch.Tensor]) -> TensorDictBase:
    """``env``'s steps under ``actions``, with every third step followed by a reset of changing
    rows (of 4 envs); the stacked ``"next"`` entries."""
    td, out = env.reset(), []
    for k, a in enumerate(actions):
        td["action"] = a
        step, td = env.step_and_maybe_reset(td)
        out.append(step["next"].clone())
        if k % 3 == 2:
            j = k // 3
            mask = torch.tensor([[j % 2 == 1], [j % 3 == 0], [False], [j % 3 == 1]])
            td = env.reset(td.set("_reset", mask))
    return torch.stack(out)


def test_cpu_row_resets_equal_the_full_batch_masked_path() -> None:
    """The CPU's pool resets of the reset rows only give bit for bit the rollout of the
    full-batch masked path (the one CUDA runs, and captures as graphs): partial resets of
    changing rows, and auto-resets."""
    gen = torch.Generator().manual_seed(4)
    actions = [torch.rand(4, 23, generator=gen) * 2 - 1 for _ in range(24)]
    for auto_reset in (False, True):
        rows, full = (_pool_env(seed=2, auto_reset=auto_reset) for _ in range(2))
        full._row_pool_resets = False
        a, b = (_roll_with_partial_resets(env, actions) for env in (rows, full))
        for key in a.keys(True, True):
            assert torch.equal(a[key], b[key]), (auto_reset, key)
        for x, y in zip(rows.blocks, full.blocks, strict=True):
            for m, n in zip(x.backend.models, y.backend.models, strict=True):
                np.testing.assert_array_equal(m.body_mass, n.body_mass)
                np.testing.assert_array_equal(m.dof_armature, n.dof_armature)


@pytest.mark.warp
def test_pool_on_warp_cpu_device_gives_finite_rollout() -> None:
    """The warp backend takes pool resets through its masked field write (warp on the CPU
    device, made to take the full-batch masked path that CUDA runs instead of the CPU's row
    path): each reset world gets the body masses of the pool entry it drew, the world not reset
    keeps its own, and a rollout stays finite."""
    pytest.importorskip("mujoco_warp")
    env = make_env(backend="warp", device="cpu", robots=("go2",), num_envs=3, pool_size=4, seed=0)
    env._row_pool_resets = False
    td = env.reset()
    block = env.blocks[0]
    before = block.backend.read_field("body_mass")
    mask = torch.tensor([True, False, True])
    rng_state = env.device_rng.get_state()
    index, _ = env._pool_draw(block)  # the draw the reset below makes
    env.device_rng.set_state(rng_state)
    env.reset(td.set("_reset", mask[:, None]))
    after = block.backend.read_field("body_mass")
    drawn = block.pool.entries["field.body_mass"][index].to(after.dtype)
    assert not torch.equal(drawn[mask], before[mask])  # the reset worlds must change
    torch.testing.assert_close(after[mask], drawn[mask], rtol=0, atol=0)
    torch.testing.assert_close(after[~mask], before[~mask], rtol=0, atol=0)
    rollout = env.rollout(5, break_when_any_done=False)
    assert torch.isfinite(rollout["next", "obs", "joint_state"]).all()


def test_failed_reset_capture_falls_back_to_the_eager_reset() -> None:
    """If a robot's graphed pool reset cannot be captured, the reset warns and runs eagerly: the
    env ends up exactly as one that never tried."""
    envs = [make_env(robots=("go2",), num_envs=4, seed=5, pool_size=8) for _ in range(2)]
    tried, plain = envs
    for env in envs:  # the full-batch reset path, the one CUDA graphs capture
        env._row_pool_resets = False
    block = tried.blocks[0]

    def failing_capture(*args):
        raise RuntimeError("operation not permitted when stream is capturing")

    tried._pool_writers[id(block)] = failing_capture
    mask = torch.tensor([True, False, True, False])
    with pytest.warns(UserWarning, match="resetting eagerly"):
        tried._reset_rows(mask)
    plain._reset_rows(mask)
    assert tried._pool_writers[id(block)] is not failing_capture
    for name in ("true_joint_phys", "q_nominal", "spawn_height"):
        assert torch.equal(getattr(tried, name), getattr(plain, name))
    assert np.array_equal(block.backend.qpos.numpy(), plain.blocks[0].backend.qpos.numpy())


def test_entries_computed_in_threads_equal_one_thread(monkeypatch) -> None:
    """Pool entries (mj_setConst per embodiment, in per-thread scratch models) and the CPU
    backend's recomputed constants do not depend on how many threads computed them."""
    from activeid.backends import mujoco_cpu
    from activeid.backends.mujoco_cpu import MujocoCpuBackend
    from activeid.ground_truth import GroundTruth
    from activeid.pool import embodiment_entries
    from activeid.randomization import EmbodimentSampler
    from activeid.robots import get_robot
    from activeid.robots.model import load_robot_model

    robot = load_robot_model(get_robot("go2"))
    sample = EmbodimentSampler(robot).sample(24, torch.Generator().manual_seed(2))
    fields = sample.model_fields(robot)
    results = []
    for per_thread in (10**9, 4):  # one thread; then up to 6 (24 rows, 4 per thread)
        monkeypatch.setattr(mujoco_cpu, "_MIN_PER_THREAD", per_thread)
        monkeypatch.setattr(mujoco_cpu, "_CPU_COUNT", 6)
        monkeypatch.setattr(mujoco_cpu, "default_threads", lambda: 6)
        entries = embodiment_entries(robot, sample, GroundTruth(robot))
        backend = MujocoCpuBackend(robot.mjmodel, 24)
        backend.write_fields(fields)
        consts = {n: np.stack([getattr(m, n) for m in backend.models]) for n in DERIVED_FIELDS}
        results.append((entries, consts))
    (one, one_consts), (many, many_consts) = results
    assert one.keys() == many.keys()
    for key in one:
        assert torch.equal(one[key], many[key]), key
    for name in DERIVED_FIELDS:
        np.testing.assert_array_equal(one_consts[name], many_consts[name])
        # and the pool derives what the backend recomputes for the same embodiments
        np.testing.assert_allclose(one[f"field.{name}"].numpy(), one_consts[name], rtol=1e-12)
