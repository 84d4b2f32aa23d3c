"""Behavior of :class:`activeid.envs.LeggedEnv` on the CPU MuJoCo backend.

Covers the TorchRL contract (specs, rollouts, transforms, collectors), partial resets and
per-row re-randomization, determinism, the handling of bad actions and bad states, the three
ways an episode ends (truncation, falls, divergence), the actuation parameters acting on the
dynamics, and the factory's errors. Every env is tiny (N <= 4, <= 20 steps).
"""

from __future__ import annotations

import math

import mujoco
import pytest
import torch
from tensordict import TensorDictBase
from torchrl.envs import (
    CatTensors,
    Compose,
    FlattenObservation,
    InitTracker,
    ObservationNorm,
    RewardScaling,
    RewardSum,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.utils import check_env_specs

from activeid import keys
from activeid.descriptions import GENERAL_SLICES, JOINT_SLICES
from activeid.envs import LeggedEnv, LeggedTransformedEnv, observations
from activeid.envs.legged_env import EnvCfg

# Not ``activeid.make_env``: under pytest's default import mode the test folder ``tests/activeid``
# (on sys.path through ``tests/conftest.py``) shadows the package's ``__init__`` as a namespace.
from activeid.factory import make_env
from activeid.robots.builder import FLOOR_NAME

_NO_RANDOMIZATION = {"enabled": False}


def _make(
    num_envs: int = 2, robots: tuple[str, ...] = ("go2",), seed: int | None = 0, **options: object
) -> LeggedEnv:
    """A CPU env of ``num_envs`` envs (the factory, so that its defaults are what is tested)."""
    return make_env(backend="mujoco", robots=robots, num_envs=num_envs, seed=seed, **options)


def _actions(env: LeggedEnv, steps: int, seed: int = 0, scale: float = 1.0) -> torch.Tensor:
    """``(steps, N, J)`` reproducible uniform actions in ``[-scale, scale]``."""
    g = torch.Generator().manual_seed(seed)
    return scale * (2 * torch.rand(steps, env.num_envs, env.max_joints, generator=g) - 1)


def _run(env: LeggedEnv, actions: torch.Tensor, td: TensorDictBase | None = None) -> TensorDictBase:
    """Reset (unless ``td`` is given), then ``step_and_maybe_reset`` through ``actions``.

    Returns the stacked step outputs ``(N, T)`` (TorchRL rollout layout); the root tensordict
    for the next step is ``env.last_td`` (set here).
    """
    td = env.reset() if td is None else td
    out = []
    for a in actions:
        td.set(keys.ACTION, a.clone())
        step, td = env.step_and_maybe_reset(td)
        out.append(step)
    env.last_td = td
    return torch.stack(out, dim=1)


def _partial_reset(env: LeggedEnv, rows: list[bool]) -> TensorDictBase:
    """Reset the ``rows`` of ``env`` the TorchRL way: the current tensordict plus ``"_reset"``.

    TorchRL fills the rows that are not reset from the input tensordict, so it must be the full
    current one (as in ``step_and_maybe_reset``).
    """
    td = env.last_td.exclude(keys.ACTION)
    td.set("_reset", torch.tensor(rows)[:, None])
    out = env.reset(td)
    env.last_td = out
    return out


def _inject(
    env: LeggedEnv, row: int, qpos: torch.Tensor | None = None, qvel: torch.Tensor | None = None
) -> None:
    """Overwrite the simulator state of one row (block 0) through the backend's ``reset``."""
    sim = env.blocks[0].backend
    new_qpos, new_qvel = sim.qpos.clone(), sim.qvel.clone()
    if qpos is not None:
        new_qpos[row] = qpos
    if qvel is not None:
        new_qvel[row] = qvel
    mask = torch.zeros(sim.num_envs, dtype=torch.bool)
    mask[row] = True
    sim.reset(mask, new_qpos, new_qvel)


def _current(env: LeggedEnv) -> TensorDictBase:
    """The env's observation of its current state (no step, no reset)."""
    zero = torch.zeros(env.num_envs, 1, dtype=torch.int64)
    return env._observe(zero, zero.clone())


# ----------------------------------------------------------------------------------- specs
def test_env_check_specs_single_robot() -> None:
    """check_env_specs passes for a single-robot (go2) env."""
    env = _make(2)
    check_env_specs(env, seed=None)


@pytest.mark.parametrize("auto_reset", [False, True])
def test_env_check_specs_multi_robot_padded(auto_reset: bool) -> None:
    """check_env_specs passes for go2 + g1, padded to J = 29 with the right joint masks."""
    env = _make(2, robots=("go2", "g1"), auto_reset=auto_reset)
    assert env.max_joints == 29
    check_env_specs(env, seed=None)
    td = env.reset()
    mask = td[keys.JOINT_MASK]
    assert mask[0].sum() == 12 and mask[1].sum() == 29
    assert td[keys.ROBOT_ID].tolist() == [0, 1]
    assert (td[keys.JOINT_STATE][0, 12:] == 0).all()
    assert (td[keys.TRUE_JOINT_DESCRIPTION][0, 12:] == 0).all()


def test_env_rollout_finite() -> None:
    """A 10-step random rollout has finite observations, rewards and targets."""
    env = _make(2, robots=("go2", "g1"))
    r = env.rollout(10, break_when_any_done=False)
    assert r.batch_size == torch.Size([2, 10])
    for key, value in r.items(include_nested=True, leaves_only=True):
        if value.is_floating_point():
            assert torch.isfinite(value).all(), key


# ---------------------------------------------------------------------------- partial reset
def test_env_partial_reset_only_touches_masked_row() -> None:
    """A ``_reset`` on one row re-samples only that row's state, step count and embodiment."""
    env = _make(3)
    td = env.reset()
    _run(env, _actions(env, 4), td)
    sim = env.blocks[0].backend
    before = _current(env)
    qpos_before, mass_before = sim.qpos, sim.read_field("body_mass")
    assert (before[keys.STEP_COUNT] == 4).all()

    reset = torch.tensor([False, True, False])
    after = _partial_reset(env, reset.tolist())
    qpos_after, mass_after = sim.qpos, sim.read_field("body_mass")

    keep = ~reset
    assert after[keys.STEP_COUNT].flatten().tolist() == [4, 0, 4]
    assert torch.equal(qpos_after[keep], qpos_before[keep])
    assert not torch.allclose(qpos_after[1], qpos_before[1])
    assert torch.equal(mass_after[keep], mass_before[keep])
    assert not torch.allclose(mass_after[1], mass_before[1])
    for key in (
        keys.TRUE_JOINT_DESCRIPTION,
        keys.TRUE_GENERAL_DESCRIPTION,
        keys.TRUE_GENERAL_PHYSICAL,
        keys.GT_TOTAL_MASS,
        keys.GT_COM,
        keys.GT_INERTIA,
        (keys.OBS, "joint_state"),
    ):
        assert torch.equal(after[key][keep], before[key][keep]), key
        assert not torch.equal(after[key][1], before[key][1]), key
    # The nominal description (policy input) is fixed per robot and never re-sampled.
    assert torch.equal(
        after[keys.NOMINAL_JOINT_DESCRIPTION], before[keys.NOMINAL_JOINT_DESCRIPTION]
    )


def test_env_partial_reset_multi_robot_maps_rows_to_blocks() -> None:
    """In a go2 + g1 env, resetting env row 3 re-samples g1's local row 1 and nothing else."""
    env = _make(4, robots=("go2", "g1"))
    env.last_td = env.reset()
    _run(env, _actions(env, 2), env.last_td)
    go2, g1 = env.blocks[0].backend, env.blocks[1].backend
    go2_mass, g1_mass = go2.read_field("body_mass"), g1.read_field("body_mass")
    before = _current(env)
    after = _partial_reset(env, [False, False, False, True])
    assert torch.equal(go2.read_field("body_mass"), go2_mass)
    assert torch.equal(g1.read_field("body_mass")[0], g1_mass[0])
    assert not torch.allclose(g1.read_field("body_mass")[1], g1_mass[1])
    assert after[keys.STEP_COUNT].flatten().tolist() == [2, 2, 2, 0]
    assert torch.equal(after[keys.TRUE_JOINT_PHYSICAL][:3], before[keys.TRUE_JOINT_PHYSICAL][:3])
    assert not torch.equal(after[keys.TRUE_JOINT_PHYSICAL][3], before[keys.TRUE_JOINT_PHYSICAL][3])


def test_env_randomization_persists_through_steps_and_other_resets() -> None:
    """Per-row model fields and targets survive steps and the resets of other rows."""
    env = _make(3)
    td = env.reset()
    sim = env.blocks[0].backend
    # actuator_forcerange is excluded: the env rewrites it every step (torque-speed curve).
    fields = (
        "body_mass",
        "body_inertia",
        "body_pos",
        "jnt_axis",
        "dof_damping",
        "actuator_gainprm",
    )
    ref = {f: sim.read_field(f) for f in fields}
    target = td[keys.TRUE_JOINT_PHYSICAL].clone()
    truth = td[keys.GT_TOTAL_MASS].clone()
    assert not torch.allclose(ref["body_mass"][0], ref["body_mass"][1])  # really randomized

    td = _run(env, _actions(env, 3), td)
    for f in fields:
        assert torch.equal(sim.read_field(f), ref[f]), f
    assert torch.equal(td["next", keys.TRUE_JOINT_PHYSICAL][:, -1], target)

    _partial_reset(env, [True, False, False])
    _run(env, _actions(env, 3, seed=1), env.last_td)
    now = _current(env)
    for f in fields:
        assert torch.equal(sim.read_field(f)[1:], ref[f][1:]), f
        assert not torch.equal(sim.read_field(f)[0], ref[f][0]), f
    assert torch.equal(now[keys.TRUE_JOINT_PHYSICAL][1:], target[1:])
    assert torch.equal(now[keys.GT_TOTAL_MASS][1:], truth[1:])


# ------------------------------------------------------------------------------ determinism
def test_env_same_seed_bitwise_identical_trajectories() -> None:
    """Same seed and actions give bitwise-identical trajectories, re-randomizing resets included."""
    kw = {"episode_length_s": 0.1, "init_joint_noise": 0.05}
    a, b = _make(2, seed=7, **kw), _make(2, seed=7, **kw)
    actions = _actions(a, 12)
    ra, rb = _run(a, actions), _run(b, actions)
    assert ra["next", keys.TRUNCATED].any()  # episodes ended and re-sampled mid-way
    for key, value in ra.items(include_nested=True, leaves_only=True):
        assert torch.equal(value, rb[key]), key


def test_env_different_seed_differs() -> None:
    """Different seeds give different embodiments and trajectories."""
    a, b = _make(2, seed=0), _make(2, seed=1)
    actions = _actions(a, 5)
    ra, rb = _run(a, actions), _run(b, actions)
    assert not torch.equal(ra[keys.TRUE_JOINT_PHYSICAL], rb[keys.TRUE_JOINT_PHYSICAL])
    assert not torch.equal(ra["next", keys.OBS, "joint_state"], rb["next", keys.OBS, "joint_state"])


def test_env_seed_none_draws_a_fresh_seed() -> None:
    """``seed=None`` (at construction or in ``set_seed``) gives a fresh seed each time, not a
    fixed default: two such envs, or one env reseeded, get different embodiments."""
    a, b, fixed = _make(2, seed=None), _make(2, seed=None), _make(2, seed=0)
    truth = [e.reset()[keys.TRUE_JOINT_PHYSICAL] for e in (a, b, fixed)]
    assert not torch.equal(truth[0], truth[1])
    assert not torch.equal(truth[0], truth[2]) and not torch.equal(truth[1], truth[2])
    fixed.set_seed(None)
    assert not torch.equal(fixed.reset()[keys.TRUE_JOINT_PHYSICAL], truth[2])


# --------------------------------------------------------------------------------- bad input
def test_env_nan_actions_do_not_leak() -> None:
    """NaN and infinite actions neither crash the env nor leak non-finite values."""
    env = _make(2)
    actions = torch.full((5, 2, env.max_joints), float("nan"))
    actions[:, 1, ::2] = float("inf")
    r = _run(env, actions)
    for key, value in r.items(include_nested=True, leaves_only=True):
        if value.is_floating_point() and key != keys.ACTION:
            assert torch.isfinite(value).all(), key
    assert not r["next", keys.TERMINATED].any()


def test_env_exploding_state_terminates_only_that_env(
    tmp_path: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A huge velocity terminates that env with nan_resets = 1 and finite obs; others unaffected."""
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working directory
    env, twin = _make(2, seed=3), _make(2, seed=3)
    td, td_twin = env.reset(), twin.reset()
    qvel = torch.zeros(env.blocks[0].backend.nv, dtype=torch.float64)
    qvel[:] = 1e6
    _inject(env, 0, qvel=qvel)
    actions = _actions(env, 3)
    r, r_twin = _run(env, actions, td), _run(twin, actions, td_twin)

    first = r[:, 0]
    assert first["next", keys.TERMINATED].flatten().tolist() == [True, False]
    assert first["next", keys.NAN_RESETS].flatten().tolist() == [1, 0]
    for key, value in r.items(include_nested=True, leaves_only=True):
        if value.is_floating_point():
            assert torch.isfinite(value).all(), key
    # The row was re-sampled by step_and_maybe_reset and runs normally afterwards.
    assert r["next", keys.NAN_RESETS][0, 1:].sum() == 0
    assert r[keys.STEP_COUNT][0, 1].item() == 0
    # Row 1 is bitwise what it would have been without the explosion in row 0.
    for key, value in r.items(include_nested=True, leaves_only=True):
        assert torch.equal(value[1], r_twin[key][1]), key


# ----------------------------------------------------------------------------- episode ends
def test_env_truncates_at_episode_length() -> None:
    """An episode of 0.1 s truncates after 5 control steps, not terminated."""
    env = _make(2, episode_length_s=0.1)
    assert env.max_episode_steps == 5
    r = _run(env, torch.zeros(6, 2, env.max_joints))
    truncated, terminated = r["next", keys.TRUNCATED][..., 0], r["next", keys.TERMINATED][..., 0]
    assert truncated[:, :4].sum() == 0 and truncated[:, 4].all()
    assert not terminated.any()
    assert torch.equal(r["next", keys.DONE][..., 0], truncated)
    assert (r[keys.STEP_COUNT][:, 5] == 0).all()  # auto-reset started a new episode


@pytest.mark.parametrize("how", ["low", "tilted"])
def test_env_fallen_robot_terminates(how: str) -> None:
    """A trunk dropped near the floor, or tilted past max_tilt, terminates that env only."""
    env = _make(2)
    td = env.reset()
    qpos = env.blocks[0].backend.qpos[0].clone()
    if how == "low":
        qpos[2] = 0.05
    else:
        angle = math.pi / 2  # about the x axis, beyond max_tilt = 1.2 rad
        qpos[3:7] = torch.tensor(
            [math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0], dtype=qpos.dtype
        )
    _inject(env, 0, qpos=qpos, qvel=torch.zeros(env.blocks[0].backend.nv, dtype=torch.float64))
    td.set(keys.ACTION, torch.zeros(2, env.max_joints))
    out = env.step(td)
    assert out["next", keys.TERMINATED].flatten().tolist() == [True, False]
    assert out["next", keys.TRUNCATED].flatten().tolist() == [False, False]
    assert out["next", keys.NAN_RESETS].sum() == 0


# --------------------------------------------------------------------------------- actuation
def _twin_rows_rollout(
    param: str, factor: float, steps: int = 10
) -> tuple[torch.Tensor, torch.Tensor]:
    """Roll out two identical (nominal) rows with bang-bang actions, with and without scaling.

    The second run scales row 1's ``param`` (an env attribute) by ``factor`` after the reset.

    Returns:
        The ``(2, T, J, Sj)`` joint states of the unchanged run and of the scaled run.
    """
    runs = []
    for f in (1.0, factor):
        env = _make(2, randomization=_NO_RANDOMIZATION)
        td = env.reset()
        getattr(env, param)[1] *= f
        actions = torch.sign(_actions(env, steps, seed=5)[:, :1]).expand(steps, 2, env.max_joints)
        r = _run(env, actions.contiguous(), td)
        runs.append(r["next", keys.OBS, "joint_state"])
    return runs[0], runs[1]


def test_env_max_velocity_acts_on_dynamics() -> None:
    """A lower max velocity changes the trajectory of an otherwise identical embodiment."""
    same, slowed = _twin_rows_rollout("max_velocity", 0.05)
    assert torch.equal(same[0], same[1])  # control: identical rows stay identical
    assert torch.equal(slowed[0], same[0])
    assert (slowed[1] - slowed[0]).abs().max() > 1e-2
    # Slower motors: the joints never spin faster than their (now lower) no-load speed allows.
    assert slowed[1][..., 1].abs().max() < same[1][..., 1].abs().max()


def test_env_action_scale_acts_on_dynamics() -> None:
    """A smaller action scale changes the trajectory of an otherwise identical embodiment."""
    same, scaled = _twin_rows_rollout("action_scale", 0.3)
    assert torch.equal(same[0], same[1])
    assert (scaled[1] - scaled[0]).abs().max() > 1e-2
    # Joint position error from nominal shrinks with the scale.
    assert scaled[1][..., 0].abs().mean() < scaled[0][..., 0].abs().mean()


# ------------------------------------------------------------------------ TorchRL integration
@pytest.mark.parametrize("auto_reset", [False, True])
def test_env_transformed_env_with_standard_transforms(auto_reset: bool) -> None:
    """The env works under InitTracker, StepCounter and RewardSum, also across resets."""
    env = TransformedEnv(
        _make(2, alive_reward=1.0, episode_length_s=0.06, auto_reset=auto_reset),  # 3 steps
        Compose(InitTracker(), StepCounter(), RewardSum()),
    )
    check_env_specs(env, seed=None)
    r = env.rollout(5, break_when_any_done=False)
    assert r[keys.IS_INIT][:, [0, 3]].all() and not r[keys.IS_INIT][:, [1, 2, 4]].any()
    assert r["next", keys.STEP_COUNT][:, -1].flatten().tolist() == [2, 2]
    assert r["next", keys.TRUNCATED][:, 2].all()
    assert torch.allclose(r["next", "episode_reward"][:, 2], torch.full((2, 1), 3.0))
    assert torch.allclose(r["next", "episode_reward"][:, -1], torch.full((2, 1), 2.0))


@pytest.mark.parametrize("wrapper", [None, TransformedEnv, LeggedTransformedEnv])
def test_env_auto_reset_gives_the_data_of_torchrl_resets(wrapper: type | None) -> None:
    """An env that resets itself (``auto_reset``, TorchRL's native auto-reset) yields what
    TorchRL's resets do: the same steps, "next" holding the terminal observation and the next
    root the reset one, stepped directly (where the env skips TorchRL's NaN-fill), inside
    TorchRL's transforms and inside ``LeggedTransformedEnv`` (which skips the fill of the env's
    own entries); with a pool (1 entry, so the draws at steps without a reset do not matter) and
    without (fresh samples)."""
    wrapped = wrapper is not None
    for options in ({}, {"pool_size": 1}):
        runs = []
        for auto_reset in (False, True):
            env = _make(
                4,
                robots=("go2", "g1"),
                episode_length_s=0.1,
                init_joint_noise=0.0 if options else 0.05,
                alive_reward=1.0,
                auto_reset=auto_reset,
                **options,
            )
            base = env
            if wrapped:
                env = wrapper(env, Compose(InitTracker(), RewardSum()))
            td = env.reset()
            base.step_count[0] = 2  # env 0 ends alone: partial resets
            steps, roots = [], []
            for a in _actions(base, 12):
                td.set(keys.ACTION, a)
                step, td = env.step_and_maybe_reset(td)
                steps.append(step)
                roots.append(td.exclude(keys.ACTION))
            runs.append((torch.stack(steps, 1), torch.stack(roots, 1)))
        (plain, plain_roots), (auto, auto_roots) = runs
        done = plain["next", keys.DONE].squeeze(-1)
        assert done[0, 2] and not done[1:, 2].any() and done[1:, 4].all()
        for a, b in ((plain, auto), (plain_roots, auto_roots)):
            assert set(a.keys(True, True)) == set(b.keys(True, True))
            for key in a.keys(True, True):
                assert torch.equal(a.get(key), b.get(key)), (options, key)
        if wrapped:
            assert auto_roots[keys.IS_INIT][0, 2] and not auto_roots[keys.IS_INIT][1:, 2].any()
            assert auto["next", "episode_reward"][0, 2].item() == 3.0  # a transform's, at a reset


def _rewriting_transforms(kind: str) -> Compose:
    """Transforms that rewrite the env's observations: in place, into a new key and both, with a
    reward transform that must not run twice ("values"); reshaping in place and deleting the
    entries they read ("shapes")."""
    gs, js = (keys.OBS, "general_state"), (keys.OBS, "joint_state")
    if kind == "values":
        return Compose(
            InitTracker(),
            RewardSum(),
            ObservationNorm(loc=0.5, scale=3.0, in_keys=[gs], out_keys=["gs_norm"]),
            ObservationNorm(loc=0.0, scale=100.0, in_keys=[gs]),
            CatTensors([gs, "gs_norm"], "gs_cat", del_keys=False),
            RewardScaling(loc=0.0, scale=10.0),
        )
    return Compose(FlattenObservation(-2, -1, in_keys=[js]), CatTensors([gs], "gs_cat"))


@pytest.mark.parametrize("kind", ["values", "shapes"])
def test_env_auto_reset_with_observation_transforms(kind: str) -> None:
    """Transforms that rewrite observations under the env's auto-reset: LeggedTransformedEnv
    gives TorchRL's resets' data bit for bit (the terminal observation transformed in done
    rows, the reward transformed once); a plain TransformedEnv the same but in the done rows of
    the rewritten entries, which hold the env's untransformed terminal observation or TorchRL's
    NaN (the rows of the envs not done are right)."""
    runs = {}
    for name, wrapper, auto_reset in (
        ("plain", TransformedEnv, False),
        ("legged", LeggedTransformedEnv, True),
        ("transformed", TransformedEnv, True),
    ):
        base = _make(4, episode_length_s=0.1, alive_reward=1.0, auto_reset=auto_reset)
        env = wrapper(base, _rewriting_transforms(kind))
        td = env.reset()
        base.step_count[0] = 2  # env 0 ends alone: partial resets
        steps = []
        for a in _actions(base, 8):
            step, td = env.step_and_maybe_reset(td.set(keys.ACTION, a))
            steps.append(step.exclude(keys.ACTION))
        runs[name] = torch.stack(steps, 1)
    plain, legged, transformed = runs["plain"], runs["legged"], runs["transformed"]
    done = plain["next", keys.DONE].squeeze(-1)
    assert done[0, 2] and not done[1:, 2].any() and done[1:, 4].all()
    assert set(plain.keys(True, True)) == set(legged.keys(True, True))
    for key in plain.keys(True, True):
        assert torch.equal(plain.get(key), legged.get(key)), key
    rewritten = [("next", "gs_cat")]
    if kind == "values":
        rewritten += [("next", keys.OBS, "general_state"), ("next", "gs_norm")]
    else:
        rewritten += [("next", keys.OBS, "joint_state")]
    for key in rewritten:
        assert torch.equal(plain.get(key)[~done], transformed.get(key)[~done]), key
        assert not torch.equal(plain.get(key)[done], transformed.get(key)[done]), key


def _staggered_pool_run(
    env: LeggedEnv, steps: int, wrapped: bool = False
) -> tuple[TensorDictBase, TensorDictBase]:
    """``steps`` random-action steps of a pool env with 2-step episodes, started half a
    period apart (env rows alternate), so that some envs are reset at every step (``wrapped``:
    inside InitTracker and RewardSum); returns the stacked steps and next roots."""
    base = env
    if wrapped:
        env = TransformedEnv(env, Compose(InitTracker(), RewardSum()))
    td = env.reset()
    base.step_count[::2] = 1
    out, roots = [], []
    for a in _actions(base, steps):
        td.set(keys.ACTION, a)
        step, td = env.step_and_maybe_reset(td)
        out.append(step)
        roots.append(td.exclude(keys.ACTION))
    return torch.stack(out, 1), torch.stack(roots, 1)


def _same_staggered_runs(
    variant: dict, steps: int, wrapped: bool, backend: str = "mujoco"
) -> LeggedEnv:
    """Run :func:`_staggered_pool_run` on a 4-env go2 + g1 auto_reset pool env (CPU device)
    without and with the options ``variant``; assert that every step resets some envs and that
    both give the same data bit for bit. Returns the ``variant`` env."""
    runs = []
    for options in ({}, variant):
        env = make_env(
            backend=backend,
            robots=("go2", "g1"),
            num_envs=4,
            episode_length_s=0.04,
            init_joint_noise=0.05,
            pool_size=16,
            alive_reward=1.0,
            auto_reset=True,
            **options,
        )
        runs.append(_staggered_pool_run(env, steps, wrapped))
    (plain, plain_roots), (other, other_roots) = runs
    assert plain["next", keys.DONE].any(0).all()  # every step resets some envs
    for a, b in ((plain, other), (plain_roots, other_roots)):
        assert set(a.keys(True, True)) == set(b.keys(True, True))
        for key in a.keys(True, True):
            assert torch.equal(a.get(key), b.get(key)), key
    return env


@pytest.mark.parametrize("wrapped", [False, True])
def test_env_graph_step_function_gives_the_auto_reset_steps(wrapped: bool) -> None:
    """The step function that ``graph_step`` replays as a CUDA graph (on the CPU: run eagerly,
    its pool draws made before it at every step) gives the auto_reset step's data bit for bit,
    the same pool entries and joint noise included, stepped directly and inside transforms; the
    constant entries stay the env buffers."""
    env = _same_staggered_runs({"graph_step": True}, 6, wrapped)
    td = env.reset()
    td.set(keys.ACTION, torch.zeros(4, env.max_joints))
    step, _ = env.step_and_maybe_reset(td)
    assert step["next", keys.JOINT_MASK] is env.joint_mask


def _compare_compile_step(backend: str, graph_step: bool, compiled_names: set[str]) -> None:
    """``compile_step`` traced with the ``aot_eager`` backend (Dynamo and functionalization,
    no generated kernels) against the eager env, on the CPU device: the functions
    ``compiled_names`` were compiled with no fallback to eager, and the data are the eager env's
    bit for bit through resets at every step (inside transforms)."""
    variant = {"graph_step": graph_step, "compile_step": True, "compile_backend": "aot_eager"}
    env = _same_staggered_runs(variant, 5, wrapped=True, backend=backend)
    assert set(env._compiled_fns) == compiled_names
    assert not any(f.eager for f in env._compiled_fns.values())


_STEP_FUNCTIONS = {"actuate", "step_terms", "reset_terms", "fresh_terms"}


@pytest.mark.parametrize("graph_step", [False, True])
def test_env_compile_step_gives_the_eager_data(graph_step: bool) -> None:
    """CPU MuJoCo: every step function and the tensor part of the pool resets compile (the
    model writes go through the host, outside them) and give the eager data."""
    _compare_compile_step("mujoco", graph_step, {*_STEP_FUNCTIONS, "pool_rows_0", "pool_rows_1"})


@pytest.mark.warp
def test_env_compile_step_on_warp_traces_the_model_writes_too() -> None:
    """MuJoCo-Warp (CPU device): the pool resets compile whole, model-field writes included,
    and the data are the eager env's."""
    pytest.importorskip("mujoco_warp")
    _compare_compile_step("warp", True, {*_STEP_FUNCTIONS, "pool_rows_0", "pool_rows_1"})


def test_graphed_call_output_copies_are_equal_and_own_their_memory() -> None:
    """The copies GraphedCall hands out (one multi-tensor copy) have the outputs' structure,
    values and dtypes, and share no memory with them (a replay overwrites those)."""
    from tensordict import TensorDict

    from activeid.envs.graph import copy_outputs

    td = TensorDict(
        {"a": torch.randn(4, 3), "b": {"c": torch.rand(4) > 0.5, "d": torch.arange(4)}},
        batch_size=[4],
    )
    outputs = (td, torch.randn(2, 2))
    copies = copy_outputs(outputs)
    assert isinstance(copies, tuple) and isinstance(copies[0], TensorDict)
    assert copies[0].batch_size == td.batch_size
    for want, got in ((td, copies[0]), (outputs[1], copies[1])):
        want = want if isinstance(want, TensorDict) else TensorDict({"x": want})
        got = got if isinstance(got, TensorDict) else TensorDict({"x": got})
        for key in want.keys(True, True):
            assert (
                torch.equal(want.get(key), got.get(key))
                and want.get(key).dtype == got.get(key).dtype
            )
            assert want.get(key).data_ptr() != got.get(key).data_ptr()


def test_env_graph_step_updates_its_buffers_in_place() -> None:
    """A CUDA graph reads and writes the tensors it was captured with, so the step that
    ``graph_step`` replays must never rebind an env or backend tensor: after steps with resets,
    every tensor attribute is the same object as before, and the values did change."""
    env = _make(
        2,
        episode_length_s=0.04,
        pool_size=4,
        auto_reset=True,
        graph_step=True,
        init_joint_noise=0.1,
    )
    holders = [env, *env.blocks, *(b.backend for b in env.blocks)]

    def tensors() -> dict:
        return {
            (id(h), name): value
            for h in holders
            for name, value in vars(h).items()
            if isinstance(value, torch.Tensor)
        }

    before = tensors()
    snapshot = {k: v.clone() for k, v in before.items()}
    _staggered_pool_run(env, 5)
    after = tensors()
    assert after.keys() == before.keys()
    assert all(after[k] is before[k] for k in before)
    assert not torch.equal(env.prev_action, snapshot[(id(env), "prev_action")])
    assert not torch.equal(env._last_qd, snapshot[(id(env), "_last_qd")])


def test_env_graph_step_needs_auto_reset_and_a_pool() -> None:
    """``graph_step`` without auto_reset or without a pool is refused with what it needs."""
    for options in ({"pool_size": 4}, {"auto_reset": True}):
        with pytest.raises(ValueError, match="auto_reset=true and env.pool_size > 0"):
            _make(2, graph_step=True, **options)


@pytest.mark.parametrize("auto_reset", [False, True])
def test_env_collector_random_policy(auto_reset: bool) -> None:
    """A TorchRL Collector with a random policy yields 2 full batches."""
    from torchrl.collectors import Collector

    env = _make(2, episode_length_s=0.1, auto_reset=auto_reset)
    collector = Collector(env, policy=None, frames_per_batch=8, total_frames=16)
    batches = []
    try:
        for batch in collector:
            batches.append(batch)
    finally:
        collector.shutdown()
    assert len(batches) == 2
    for batch in batches:
        assert batch.numel() == 8
        assert torch.isfinite(batch["next", keys.OBS, "joint_state"]).all()


# ---------------------------------------------------------------------------------- factory
def test_make_env_unknown_option_lists_valid_ones() -> None:
    """An unknown make_env option raises TypeError naming the valid options."""
    with pytest.raises(TypeError, match="episode_length_s"):
        make_env(num_envs=2, episode_lenght_s=1.0)


def test_make_env_unknown_robot_raises_key_error() -> None:
    """An unknown robot name raises KeyError listing the known robots."""
    with pytest.raises(KeyError, match="go2"):
        make_env(robots=("no_such_robot",), num_envs=2)


def test_env_options_of_the_wrong_type_and_a_missing_action_are_clear_errors() -> None:
    with pytest.raises(TypeError, match="env.alive_reward='1' must be of type float"):
        make_env(num_envs=1, alive_reward="1")
    with pytest.raises(TypeError, match="env.num_envs=2.0"):
        make_env(num_envs=2.0)
    env = make_env(num_envs=1, alive_reward=1)  # an int is a float
    with pytest.raises(KeyError, match="no 'action' entry"):
        env.step(env.reset())
    with pytest.raises(ValueError, match=r"has shape \(1, 11\); expected \(1, 12\)"):
        env.step(env.reset().set(keys.ACTION, torch.zeros(1, 11)))


def test_env_robots_may_be_one_name_or_path() -> None:
    """``EnvCfg(robots="go2")`` is one robot, as in ``make_env`` (not the characters g, o, 2)."""
    env = LeggedEnv(EnvCfg(robots="go2", num_envs=2))
    assert [b.model.spec.name for b in env.blocks] == ["go2"]


def test_env_observation_terms_are_bounded_by_their_clip(monkeypatch: pytest.MonkeyPatch) -> None:
    """The observation terms' specs say what the env guarantees: values clipped to [-10, 10], and
    actions outside [-1, 1] act (and are observed as the previous action) clipped to it. With the
    velocity scales shrunk 1000x, ordinary motion drives both terms into the clip."""
    monkeypatch.setattr(observations, "JOINT_VELOCITY_SCALE", 0.01)
    monkeypatch.setattr(observations, "ANGULAR_VELOCITY_SCALE", 0.005)
    env = _make(2)
    actions = _actions(env, 6, scale=5.0)
    r = _run(env, actions)
    for key in (keys.JOINT_STATE, keys.GENERAL_STATE):
        spec = env.observation_spec[key]
        assert spec.space.low.min().item() == -10.0 and spec.space.high.max().item() == 10.0
        assert spec.is_in(r["next", *key][:, -1])
        assert r["next", *key].abs().max() == 10.0  # reached, not exceeded
    mask = r[keys.JOINT_MASK]
    previous = r["next", *keys.JOINT_STATE][..., 2]
    assert (actions.abs() > 1).any()
    assert torch.equal(previous[mask], actions.transpose(0, 1).clamp(-1, 1)[mask])


# ------------------------------------------------- resets, episode ends and counts (audit)
def test_env_partial_reset_zeroes_the_previous_action_of_reset_rows_only() -> None:
    """The first observation of a new episode carries no action of the old one."""
    env = _make(3)
    _run(env, torch.full((2, 3, env.max_joints), 0.5))
    prev = _partial_reset(env, [False, True, False])[keys.JOINT_STATE][..., 2]
    j = env.blocks[0].model.num_joints
    assert (prev[1] == 0).all()
    assert (prev[[0, 2], :j] == 0.5).all()


def test_env_a_fall_on_the_truncation_step_is_terminated_not_truncated() -> None:
    """Termination wins: the bootstrap must be cut, so the step is not also truncated."""
    env = _make(2, episode_length_s=0.1)
    _run(env, torch.zeros(env.max_episode_steps - 1, 2, env.max_joints))
    qpos = env.blocks[0].backend.qpos[0].clone()
    qpos[2] = 0.05  # the trunk on the floor
    _inject(env, 0, qpos=qpos)
    last = _run(env, torch.zeros(1, 2, env.max_joints), env.last_td)[:, 0]
    assert last["next", keys.TERMINATED].flatten().tolist() == [True, False]
    assert last["next", keys.TRUNCATED].flatten().tolist() == [False, True]


@pytest.mark.parametrize("what", ["joint_velocity", "joint_nan"])
def test_env_a_diverging_joint_alone_terminates_and_is_counted(
    what: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A joint velocity over ``max_joint_velocity``, or a NaN in one joint position, with the
    root state sound, terminates that env as a NaN reset with a finite observation (the state
    read is patched: CPU MuJoCo NaNs a whole diverged row, and the root follows its joints)."""
    env = _make(2)
    td = env.reset()
    gather, j = env._gather_state, env.max_joints

    def one_bad_joint() -> torch.Tensor:
        full = gather().clone()
        if what == "joint_velocity":
            full[0, 13 + j] = 2 * env.cfg.max_joint_velocity  # the first joint's velocity
        else:
            full[0, 13] = float("nan")  # the first joint's position
        return full

    monkeypatch.setattr(env, "_gather_state", one_bad_joint)
    out = env.step(td.set(keys.ACTION, torch.zeros(2, j)))
    assert out["next", keys.TERMINATED].flatten().tolist() == [True, False]
    assert out["next", keys.NAN_RESETS].flatten().tolist() == [1, 0]
    assert torch.isfinite(out["next", *keys.JOINT_STATE]).all()


def test_env_a_buffer_overflow_is_counted_as_overflow_not_as_divergence(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A world whose contact buffers overflowed ends with ``overflow_resets`` = 1 and, although
    its state is garbage, ``nan_resets`` = 0."""
    env = _make(2)
    td = env.reset()
    sim = env.blocks[0].backend
    overflow = torch.tensor([True, False])
    monkeypatch.setattr(type(sim), "overflow", property(lambda self: overflow))
    _inject(env, 0, qvel=torch.full_like(sim.qvel[0], 1e6))
    first = _run(env, torch.zeros(1, 2, env.max_joints), td)[:, 0]
    assert first["next", keys.TERMINATED].flatten().tolist() == [True, False]
    assert first["next", keys.OVERFLOW_RESETS].flatten().tolist() == [1, 0]
    assert first["next", keys.NAN_RESETS].flatten().tolist() == [0, 0]


def test_env_auto_reset_starts_the_next_episode_with_zero_counts() -> None:
    """With ``auto_reset``, a diverged env's step reports the reset, and the next root (the new
    episode's first observation) counts none, as after TorchRL's own reset."""
    env = _make(2, auto_reset=True)
    td = env.reset()
    _inject(env, 0, qvel=torch.full_like(env.blocks[0].backend.qvel[0], 1e6))
    out, root = env.step_and_maybe_reset(td.set(keys.ACTION, torch.zeros(2, env.max_joints)))
    assert out["next", keys.NAN_RESETS].flatten().tolist() == [1, 0]
    assert root[keys.NAN_RESETS].flatten().tolist() == [0, 0]


def test_env_initial_joint_noise_is_symmetric_and_bounded() -> None:
    """Start poses scatter ``init_joint_noise`` rad both ways around the nominal position."""
    noise = 0.05
    env = _make(64, init_joint_noise=noise, randomization=_NO_RANDOMIZATION)
    env.reset()
    b = env.blocks[0]
    q = b.backend.qpos[:, b.qpos_index].float()
    offset = q - env.q_nominal[:, : b.model.num_joints]
    lo, hi = b.model.nominal["jnt_range"].float().unbind(-1)
    inside = (q > lo + 1e-4) & (q < hi - 1e-4)  # not clipped at a joint limit
    assert offset.abs().max() <= noise + 1e-6
    assert offset[inside].min() < -0.8 * noise and offset[inside].max() > 0.8 * noise


def _floor_clearance(env: LeggedEnv) -> torch.Tensor:
    """``(N,)`` MuJoCo's distance (m) from the floor to each env's nearest collision geom."""
    b = env.blocks[0]
    geoms = b.model.geom_ids[b.model.geom_is_collider].tolist()
    out = []
    for m, d in zip(b.backend.models, b.backend.datas, strict=True):
        floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, FLOOR_NAME)
        out.append(min(mujoco.mj_geomDistance(m, d, floor, g, 1.0, None) for g in geoms))
    return torch.tensor(out)


@pytest.mark.parametrize("pool_size", [0, 8])
@pytest.mark.parametrize("robot", ["go2", "g1"])
def test_env_starts_away_from_the_nominal_pose_just_above_the_floor(
    robot: str, pool_size: int
) -> None:
    """With joint noise, each start pose's trunk height is that pose's own (the nominal pose's
    sank feet into the floor, up to 23 mm at 0.1 rad): the nearest collision geom is 5 mm above
    the floor, as at the nominal pose, sampled afresh or drawn from a pool (float32 entries);
    the joints did move away from the nominal pose."""
    env = _make(8, robots=(robot,), init_joint_noise=0.2, pool_size=pool_size)
    env.reset()
    b = env.blocks[0]
    q = b.backend.qpos[:, b.qpos_index].float()
    assert (q - env.q_nominal[:, : b.model.num_joints]).abs().amax(-1).min() > 0.1
    atol = 1e-7 if pool_size == 0 else 2e-5
    torch.testing.assert_close(_floor_clearance(env), torch.full((8,), 0.005), rtol=0, atol=atol)


def test_env_actuation_is_the_sampled_embodiments() -> None:
    """The env actuates with the embodiment its targets describe (nominal position, torque and
    velocity limits, action scale), and the torque limit reaches the model: from rest, the
    first step's force range is the sampled stall torque."""
    env = _make(3)
    td = env.reset()
    joint, general = td[keys.TRUE_JOINT_PHYSICAL], td[keys.TRUE_GENERAL_PHYSICAL]
    j = env.blocks[0].model.num_joints
    for buffer, field in (
        ("q_nominal", "nominal_position"),
        ("max_torque", "max_torque"),
        ("max_velocity", "max_velocity"),
    ):
        expected = joint[:, :j, JOINT_SLICES[field]][..., 0]
        torch.testing.assert_close(getattr(env, buffer)[:, :j], expected, msg=buffer)
    torch.testing.assert_close(env.action_scale, general[:, GENERAL_SLICES["action_scale"]][:, 0])
    _run(env, torch.zeros(1, 3, env.max_joints), td)
    force_range = env.blocks[0].backend.read_field("actuator_forcerange").float()
    limit = env.max_torque[:, :j]
    torch.testing.assert_close(force_range, torch.stack([-limit, limit], -1))


def test_env_torque_observation_is_scaled_by_the_nominal_limit() -> None:
    """The torque channel divides by the robot's nominal limit, not the sampled one (which is an
    identification target and must not reach the observation)."""
    env = _make(2)
    step = _run(env, torch.full((1, 2, env.max_joints), 0.7))[:, 0]
    b = env.blocks[0]
    force = b.backend.actuator_force.float()
    expected = (force / b.model.nominal["max_torque"].float()).clamp(-10.0, 10.0)
    observed = step["next", *keys.JOINT_STATE][:, : b.model.num_joints, 3]
    torch.testing.assert_close(observed, expected)


@pytest.mark.parametrize("auto_reset", [False, True])
def test_env_an_episode_starts_with_no_torque_observed(auto_reset: bool) -> None:
    """The first observation of an episode (reset, or a done row's auto-reset) shows zero torque:
    none was applied yet. (MuJoCo's ``mj_forward`` after a reset reports the PD law's pull
    towards ``ctrl = 0``, clipped at the sampled torque limit, an identification target.)"""
    env = _make(2, auto_reset=auto_reset)
    td = env.reset()
    assert not td[keys.JOINT_STATE][..., 3].any()
    _inject(env, 0, qvel=torch.full_like(env.blocks[0].backend.qvel[0], 1e6))
    _, root = env.step_and_maybe_reset(td.set(keys.ACTION, torch.zeros(2, env.max_joints)))
    assert not root[keys.JOINT_STATE][0, :, 3].any() and root[keys.JOINT_STATE][1, :, 3].any()


def test_env_joint_position_is_observed_against_the_nominal_robot() -> None:
    """The joint-position channel is ``q`` minus the robot's nominal joint position, not the
    sampled one (an identification target, which a real robot's observation cannot use): a reset
    without joint noise starts at the sampled nominal pose, so the channel shows exactly the
    sampled offset."""
    env = _make(3)
    td = env.reset()
    b = env.blocks[0]
    j = b.model.num_joints
    sampled = td[keys.TRUE_JOINT_PHYSICAL][:, :j, JOINT_SLICES["nominal_position"]][..., 0]
    offset = sampled - b.model.nominal["home"].float()
    assert offset.abs().max() > 0.05  # randomized: the channel would read 0 against the sample
    observed = td[keys.JOINT_STATE][:, :j, 0]
    torch.testing.assert_close(observed, offset.clamp(-10.0, 10.0), rtol=0, atol=1e-5)


@pytest.mark.parametrize("robot", ["go2", "g1"])
def test_env_spawns_each_embodiment_just_above_the_floor(robot: str) -> None:
    """At reset, every randomized robot is clear of the floor (no contact, nothing below it)
    and lands within two control steps (a drop of under 8 mm), whatever its size."""
    env = _make(4, robots=(robot,), init_joint_noise=0.0)
    td = env.reset()
    sim = env.blocks[0].backend
    for m, d in zip(sim.models, sim.datas, strict=True):
        mujoco.mj_forward(m, d)
        assert d.ncon == 0
    landed = torch.zeros(4, dtype=torch.bool)
    for _ in range(2):
        _run(env, torch.zeros(1, 4, env.max_joints), td)
        td = env.last_td
        landed |= torch.tensor([d.ncon > 0 for d in sim.datas])
    assert landed.all()
