"""GPU checks of the env on MuJoCo-Warp (on the device: ``pytest -m gpu``; skipped without CUDA)."""

from __future__ import annotations

import pytest
import torch

from activeid.factory import make_env

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.warp,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA"),
]


def _cuda_env(**options: object) -> object:
    """A warp env of go2 + g1 on CUDA, 8 envs, with the given env options."""
    return make_env(backend="warp", device="cuda", robots=("go2", "g1"), num_envs=8, **options)


@pytest.mark.parametrize("pool_size", [0, 16])
def test_env_on_cuda_rollout_is_finite_and_resets(pool_size: int) -> None:
    """A multi-robot warp env on CUDA steps, resets (fresh or from the pool) and stays finite."""
    env = _cuda_env(pool_size=pool_size, episode_length_s=0.2)
    td = env.rollout(25, break_when_any_done=False)
    assert td.device.type == "cuda"
    assert torch.isfinite(td["next", "obs", "joint_state"]).all()
    assert td["next", "truncated"].any()  # episodes of 10 steps ended and were reset


def test_env_cuda_matches_cpu_warp_first_steps() -> None:
    """Warp on CUDA and on the CPU device agree on the first control steps (same seed/actions)."""
    envs = [
        make_env(backend="warp", device=d, robots=("go2",), num_envs=2) for d in ("cpu", "cuda")
    ]
    gen = torch.Generator().manual_seed(0)
    actions = [torch.rand(2, 12, generator=gen) * 2 - 1 for _ in range(5)]
    out = []
    for env in envs:
        td, traj = env.reset(), []
        for a in actions:
            td["action"] = a.to(env.device)
            td = env.step(td)["next"]
            traj.append(td["obs", "joint_state"].cpu())
        out.append(torch.stack(traj))
    torch.testing.assert_close(out[0], out[1], atol=5e-3, rtol=0)


def test_graph_resets_match_eager_resets() -> None:
    """Pool resets replayed from CUDA graphs (graph_resets) give the eager resets' embodiments and
    trajectories: the same entries and joint noise are drawn from the same generator, also after
    a reseed has replaced the pools."""
    from tensordict.nn import CudaGraphModule

    envs = [
        _cuda_env(
            pool_size=16,
            episode_length_s=0.1,  # 5-step episodes: a pool reset every few steps
            init_joint_noise=0.05,
            graph_resets=graph,
            seed=1,
        )
        for graph in (False, True)
    ]
    gen = torch.Generator().manual_seed(0)
    actions = [torch.rand(8, envs[0].max_joints, generator=gen) * 2 - 1 for _ in range(16)]
    targets, states = [], []
    for env in envs:
        td, target, state = env.reset(), [], []
        for i, a in enumerate(actions):
            if i == len(actions) // 2:
                # Reseeding rebuilds the pools: the graphs must not go on reading the old ones.
                env.set_seed(7)
            td["action"] = a.to(env.device)
            _, td = env.step_and_maybe_reset(td)
            target.append(td["target", "joint"].cpu())
            state.append(td["obs", "joint_state"].cpu())
        targets.append(torch.stack(target))
        states.append(torch.stack(state))
    writers = list(envs[1]._pool_writers.values())
    assert len(writers) == 2 and all(isinstance(w, CudaGraphModule) for w in writers)
    assert torch.equal(targets[1], targets[0])
    torch.testing.assert_close(states[1], states[0], atol=1e-4, rtol=0)


def _graphed_pool_env(pool_size: int, auto_reset: bool, **options: object) -> object:
    """5-step episodes, graphed pool resets."""
    return _cuda_env(
        pool_size=pool_size,
        episode_length_s=0.1,
        graph_resets=True,
        auto_reset=auto_reset,
        **options,
    )


def _run_in_lockstep(reference: object, other: object, steps: int = 12) -> tuple[object, int]:
    """Step two envs with the same random actions, ``other`` taking ``reference``'s whole state
    (get_state / set_state: buffers, generators, simulators, pools) before each step, and assert
    that their steps and next roots agree to 1e-3. MuJoCo-Warp's CUDA stepping does not repeat
    bit for bit (contact order varies), so only one step's reordering separates them, which stays
    far below the tolerance; a wrong reset (a row of the other observation, a NaN) would not.
    Returns ``other``'s last next root and the number of envs that ended."""
    gen = torch.Generator().manual_seed(0)
    td_ref, td_other = reference.reset(), other.reset()
    resets = 0
    for _ in range(steps):
        other.set_state(reference.get_state())
        action = (torch.rand(8, reference.max_joints, generator=gen) * 2 - 1).to(reference.device)
        td_ref["action"], td_other["action"] = action, action.clone()
        step_ref, td_ref = reference.step_and_maybe_reset(td_ref)
        step_other, td_other = other.step_and_maybe_reset(td_other)
        resets += int(step_ref["next", "done"].sum())
        for want, got in ((step_ref, step_other), (td_ref, td_other)):
            assert set(got.keys(True, True)) == set(want.keys(True, True))
            for key in want.keys(True, True):
                torch.testing.assert_close(
                    got.get(key), want.get(key), atol=1e-3, rtol=0, msg=lambda m, k=key: f"{k}: {m}"
                )
    return td_other, resets


def test_auto_reset_on_cuda_gives_the_data_of_torchrl_resets() -> None:
    """On CUDA with graphed pool resets, an env that resets itself (auto_reset) yields the steps
    and next roots of TorchRL's resets (the two run in lockstep)."""
    plain = _graphed_pool_env(pool_size=1, auto_reset=False)
    auto = _graphed_pool_env(pool_size=1, auto_reset=True)
    _, resets = _run_in_lockstep(plain, auto)
    assert resets > 0


@pytest.mark.parametrize("graph_step", [False, True])
def test_auto_reset_step_makes_no_host_synchronization(graph_step: bool) -> None:
    """With a pool, graphed pool resets and auto_reset (and with the whole step replayed as one
    graph), ``step_and_maybe_reset`` never waits for the GPU (torch's sync debug mode raises on
    any synchronizing call), also at steps where envs are reset."""
    env = _graphed_pool_env(pool_size=4, auto_reset=True, graph_step=graph_step)
    td = env.reset()
    action = torch.zeros(8, env.max_joints, device=env.device)
    for _ in range(6):  # warm-up: graph captures synchronize
        td["action"] = action
        _, td = env.step_and_maybe_reset(td)
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        for _ in range(6):  # 5-step episodes: resets among them
            td["action"] = action
            _, td = env.step_and_maybe_reset(td)
    finally:
        torch.cuda.set_sync_debug_mode("default")
    assert env.step_count.max().item() <= 5


def test_graph_step_gives_the_eager_auto_reset_step() -> None:
    """The step replayed from CUDA graphs (graph_step; two robots: a graph before and one after
    their physics) gives the eager auto_reset step's data: outputs, next roots, the pool entries
    and joint noise of its resets (the two run in lockstep); the captures succeeded and the
    constant entries are still the env buffers."""
    from activeid.envs.graph import GraphedCall

    eager = _graphed_pool_env(pool_size=16, auto_reset=True, init_joint_noise=0.05)
    graphed = _graphed_pool_env(
        pool_size=16, auto_reset=True, init_joint_noise=0.05, graph_step=True
    )
    td_graph, resets = _run_in_lockstep(eager, graphed)
    assert resets > 0
    parts = graphed._step_graph_parts
    assert len(parts) == 2  # two robots: the graphs before and after their physics
    assert all(isinstance(c, GraphedCall) and c.graph is not None and not c.eager for c in parts)
    assert td_graph["obs", "joint_mask"] is graphed.joint_mask


@pytest.mark.parametrize("graph_step", [False, True])
def test_compile_step_gives_the_eager_step(graph_step: bool) -> None:
    """The step's tensor work compiled by inductor (compile_step), launched op by op or replayed
    inside the step's CUDA graph, gives the eager step's data (the two run in lockstep): every
    step function compiled (none fell back to eager)."""
    options = {"pool_size": 16, "auto_reset": True, "init_joint_noise": 0.05}
    eager = _graphed_pool_env(**options)
    compiled = _graphed_pool_env(**options, graph_step=graph_step, compile_step=True)
    _, resets = _run_in_lockstep(eager, compiled)
    assert resets > 0
    names = {"actuate", "step_terms", "reset_terms", "fresh_terms", "pool_rows_0", "pool_rows_1"}
    assert set(compiled._compiled_fns) == names
    assert not any(f.eager for f in compiled._compiled_fns.values())
    assert all(c.graph is not None and not c.eager for c in compiled._step_graph_parts)


def test_graphed_call_does_the_work_once_per_call() -> None:
    """GraphedCall: warm-up calls, the capturing call and replays each do the function's work
    exactly once, and outputs stay valid after the next call; a function that cannot be captured
    (it reads a value on the host) warns once and then runs eagerly, again once per call, and
    the failed capture leaves the current stream and the device's random generator usable."""
    from activeid.envs.graph import GraphedCall

    count = torch.zeros((), device="cuda")

    def bump(step: torch.Tensor) -> tuple[torch.Tensor]:
        count.add_(step)
        return (count * 1,)

    call = GraphedCall(bump, warmup=2)
    outs = [call(torch.tensor(1.0, device="cuda"))[0] for _ in range(5)]
    assert call.graph is not None
    assert [o.item() for o in outs] == [1.0, 2.0, 3.0, 4.0, 5.0]

    def bump_and_read(step: torch.Tensor) -> tuple[torch.Tensor]:
        count.add_(step)
        if count.item() < 0:  # a host read: not capturable
            count.zero_()
        return (count * 1,)

    count.zero_()
    failing = GraphedCall(bump_and_read, warmup=1)
    stream = torch.cuda.current_stream()
    with pytest.warns(UserWarning, match="running it eagerly"):
        outs = [failing(torch.tensor(1.0, device="cuda"))[0] for _ in range(4)]
    assert failing.eager and [o.item() for o in outs] == [1.0, 2.0, 3.0, 4.0]
    # The failed capture left nothing behind: the same current stream, random draws work.
    assert torch.cuda.current_stream() == stream
    assert torch.randn(3, device="cuda").isfinite().all()
