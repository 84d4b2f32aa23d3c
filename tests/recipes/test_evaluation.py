"""Evaluation (:mod:`activeid.evaluation`, ``recipes/evaluate.py``): which steps count, which
embodiments are evaluated, how the baselines excite the robot, and how the report is laid out."""

from __future__ import annotations

import csv
import math
import os
import signal
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import pytest
import torch

from activeid import evaluation, keys
from activeid.checkpoint import StopRequest, load_checkpoint, save_checkpoint
from activeid.config import load_cfg
from activeid.descriptions import GENERAL_SLICES, JOINT_SLICES
from activeid.evaluation import EvalResult, write_report
from activeid.robots.builder import CONTROL_DT
from activeid.training import ActiveIdTrainer, chirp_phase

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "recipes" / "configs" / "ppo_active_id.yaml"
TINY = [
    "robots=[go2,t1]",
    "env.num_envs=2",
    "collector.rollout_steps=8",
    "collector.total_frames=16",
    "loss.num_minibatches=2",
    "loss.ppo_epochs=1",
]
FIELDS = (*JOINT_SLICES, *GENERAL_SLICES)


def _result(method: str, scale: float = 1.0) -> EvalResult:
    """Two envs (go2, t1) over 4 steps; the go2 env's first episode ends at step 1."""
    error = scale * torch.tensor([[1.0, 2.0, 30.0, 40.0], [5.0, 6.0, 7.0, 8.0]])
    valid = torch.tensor([[True, True, False, False], [True, True, True, True]])
    return EvalResult(
        method, ("go2", "t1"), torch.tensor([0, 1]), {k: error for k in FIELDS}, valid
    )


def test_final_errors_are_read_at_each_envs_last_step_of_its_first_episode() -> None:
    """Per env the last valid step, per robot the mean over its envs; over time, steps of a
    later episode do not count."""
    r = _result("hold")
    assert r.final()["mass"].tolist() == [2.0, 8.0]
    assert r.per_robot_final() == {
        "go2": pytest.approx(dict.fromkeys(FIELDS, 2.0)),
        "t1": pytest.approx(dict.fromkeys(FIELDS, 8.0)),
    }
    assert r.per_robot_over_time()["go2"]["mass"].tolist() == [1.0, 2.0, 0.0, 0.0]


@pytest.mark.parametrize("hold_iterations", [50, 3814])
def test_report_says_when_the_identifiers_budgets_differ(
    tmp_path: Path, hold_iterations: int
) -> None:
    """The table's header gives each identifier's iterations, and a note where they differ (the
    paper-scale overlay trains the baselines' identifiers 50 iterations against thousands)."""
    results = [_result("active"), _result("hold")]
    table = write_report(results, tmp_path, {"active": 3814, "hold": hold_iterations})
    assert f"active 3814, hold {hold_iterations}" in table
    assert ("different numbers of iterations" in table) == (hold_iterations != 3814)


def test_report_columns_follow_the_methods(tmp_path: Path) -> None:
    write_report([_result("active", 1.0), _result("hold", 10.0)], tmp_path)
    with (tmp_path / "final_errors.csv").open() as f:
        rows = list(csv.DictReader(f))
    row = next(r for r in rows if r["robot"] == "t1" and r["field"] == "mass")
    assert (float(row["active"]), float(row["hold"])) == (8.0, 80.0)


@pytest.fixture
def trainer(small_networks: list[str]) -> ActiveIdTrainer:
    return ActiveIdTrainer(load_cfg(CONFIG, [*TINY, *small_networks]))


@pytest.mark.parametrize("method", ["active", "sine"])
def test_a_method_is_evaluated_on_held_out_embodiments_with_its_own_actions(
    trainer: ActiveIdTrainer, method: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Each robot gets ``eval.num_embodiments`` envs seeded with ``eval.seed``; the actions are
    the policy's for ``active`` and the baseline's otherwise; an episode's last step (where it
    ends) is still valid."""
    cfg = load_cfg(
        CONFIG, [*TINY, "eval.num_embodiments=3", "eval.seed=123", "env.episode_length_s=0.2"]
    )
    built = {}
    make_env = evaluation.make_env_from_cfg

    def spy(c, seed):  # noqa: ANN001, ANN202
        built.update(num_envs=c.env.num_envs, seed=seed)
        return make_env(c, seed=seed)

    monkeypatch.setattr(evaluation, "make_env_from_cfg", spy)
    result = evaluation.evaluate_method(trainer, cfg, method)
    assert built == {"num_envs": 6, "seed": 123}
    assert trainer.actions == ("policy" if method == "active" else method)
    assert result.valid.shape == (6, 10) and result.robot_id.tolist() == [0, 0, 0, 1, 1, 1]
    assert result.valid.all(), "no env falls in 0.2 s: every step, the truncating one included"


def test_passive_excitations_hold_random_and_sine(trainer: ActiveIdTrainer) -> None:
    """hold: zero actions; random: uniform over [-1, 1]; sine: amplitude 0.5 with a phase per
    joint, ``0.5 sin(chirp_phase(t) + phase)`` at the step count's time ``t``: at step 7 the
    chirp has moved on from step 0."""
    td = trainer.carry
    n, j = trainer.base_env.num_envs, trainer.base_env.max_joints
    trainer.actions = "hold"
    assert torch.equal(trainer._passive_action(td), torch.zeros(n, j))
    trainer.actions = "random"
    a = torch.cat([trainer._passive_action(td) for _ in range(50)])
    assert a.min() < -0.9 and a.max() > 0.9 and abs(float(a.mean())) < 0.1
    trainer.actions = "sine"
    start = td.clone().set(keys.STEP_COUNT, torch.zeros_like(td[keys.STEP_COUNT]))
    later = td.clone().set(keys.STEP_COUNT, torch.full_like(td[keys.STEP_COUNT], 7))
    s0, s = trainer._passive_action(start), trainer._passive_action(later)
    assert s.shape == (n, j) and s.abs().max() <= 0.5
    assert s[0].unique().numel() == j
    joint_phase = trainer._sine_phase
    torch.testing.assert_close(s0, (0.5 * torch.sin(joint_phase)).expand(n, j))
    cfg = trainer.cfg
    phase = chirp_phase(
        torch.tensor(7 * CONTROL_DT), cfg.eval.sine_frequency_hz, cfg.env.episode_length_s
    )
    assert float(phase) > 0.05
    torch.testing.assert_close(s, (0.5 * torch.sin(phase + joint_phase)).expand(n, j))
    assert float((s - s0).abs().max()) > 0.01


def test_the_sine_chirp_sweeps_from_a_fifth_to_twice_its_base_frequency() -> None:
    """The instantaneous frequency (the phase's derivative over 2 pi) rises linearly from 0.2 x to
    2 x ``eval.sine_frequency_hz`` over the episode."""
    base_hz, duration = 1.5, 4.0
    t = torch.linspace(0.0, duration, 401, dtype=torch.float64)
    hz = torch.gradient(chirp_phase(t, base_hz, duration), spacing=(t,), edge_order=2)[0] / math.tau
    expected = base_hz * (0.2 + 1.8 * t / duration)
    torch.testing.assert_close(hz, expected, rtol=1e-9, atol=1e-9)
    assert float(chirp_phase(torch.zeros(()), base_hz, duration)) == 0.0


def _saved_run(tmp_path: Path, small_networks: list[str], iteration: int = 0) -> Path:
    """A checkpoint of a tiny run (training seed 3) at ``iteration``, for ``evaluate.py``."""
    trainer = ActiveIdTrainer(load_cfg(CONFIG, [*TINY, *small_networks, "seed=3"]))
    trainer.iteration = iteration
    return save_checkpoint(tmp_path / "checkpoint.pt", trainer.state_dict())


@pytest.fixture
def evaluate_script(load_recipe: Callable[[str], ModuleType]) -> ModuleType:
    return load_recipe("evaluate")


def test_evaluate_refuses_the_training_seed_and_gives_baselines_the_active_budget(
    evaluate_script: ModuleType,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    small_networks: list[str],
    capsys: pytest.CaptureFixture,
) -> None:
    """Held-out embodiments need another seed than training's, and a positive number of
    embodiments and sine frequency, and no negative baseline budget; with
    ``eval.baseline_iterations=0`` each baseline's identifier trains as many iterations as the
    checkpoint's."""
    path = _saved_run(tmp_path, small_networks, iteration=2)
    assert evaluate_script.main([f"checkpoint={path}", "eval.seed=3"]) == 2
    # Values no evaluation can take stop it before any baseline trains, in one line.
    for item, message in [
        ("eval.num_embodiments=0", "eval.num_embodiments=0 must be > 0"),
        ("eval.baseline_iterations=-1", "eval.baseline_iterations=-1 must be >= 0"),
        ("eval.sine_frequency_hz=0", "eval.sine_frequency_hz=0.0 must be > 0"),
    ]:
        capsys.readouterr()
        assert evaluate_script.main([f"checkpoint={path}", "eval.seed=4", item]) == 2
        lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert len(lines) == 1 and message in lines[0], lines
    budgets, train_baseline = [], evaluate_script.train_baseline

    def recording_budget(c, method: str, **kwargs) -> ActiveIdTrainer:  # noqa: ANN001, ANN003
        budgets.append(c.eval.baseline_iterations)
        return train_baseline(c, method, **kwargs)

    monkeypatch.setattr(evaluate_script, "train_baseline", recording_budget)
    out = tmp_path / "eval"
    args = [f"checkpoint={path}", f"out={out}", "methods=active,hold", "eval.num_embodiments=1"]
    assert evaluate_script.main([*args, "eval.baseline_iterations=0", "eval.seed=4"]) == 0
    assert budgets == [2]
    assert "hold" in (out / "table.txt").read_text()


def _identifier_weights(trainer: ActiveIdTrainer) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in trainer.identifier.state_dict().items()}


@pytest.fixture
def counted_steps(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """The iteration at which each ``ActiveIdTrainer.iteration_step`` call starts, from now on."""
    steps: list[int] = []
    step = ActiveIdTrainer.iteration_step

    def counted_step(self: ActiveIdTrainer) -> dict[str, float]:
        steps.append(self.iteration)
        return step(self)

    monkeypatch.setattr(ActiveIdTrainer, "iteration_step", counted_step)
    return steps


#: Baselines of 2 iterations in a run of 4 (the annealed learning rate is not 0 at the second).
TWO_OF_FOUR = ["collector.total_frames=64", "eval.baseline_iterations=2", "checkpoint.every=1"]


def test_a_stopped_baseline_training_resumes_exactly(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    small_networks: list[str],
    request: pytest.FixtureRequest,
) -> None:
    """A stop after the first of two iterations leaves the training in its checkpoint and returns
    nothing; the same call then resumes at iteration 1 and ends with the identifier that two
    uninterrupted iterations give, bit for bit (random actions: the env's generator resumes
    too). A checkpoint of another excitation is not resumed but replaced."""
    cfg = load_cfg(CONFIG, [*TINY, *small_networks, *TWO_OF_FOUR])
    whole = _identifier_weights(evaluation.train_baseline(cfg, "random"))

    path = tmp_path / "baselines" / "random.pt"
    stop = StopRequest()
    step = ActiveIdTrainer.iteration_step

    def step_then_stop(self: ActiveIdTrainer) -> dict[str, float]:
        metrics = step(self)
        stop.requested = True
        return metrics

    monkeypatch.setattr(ActiveIdTrainer, "iteration_step", step_then_stop)
    assert evaluation.train_baseline(cfg, "random", checkpoint=path, stop=stop) is None
    halfway = load_checkpoint(path)
    assert halfway["iteration"] == 1
    assert any(
        not torch.equal(value, whole[name]) for name, value in halfway["identifier"].items()
    ), "the second iteration changes the identifier: the comparison below can fail"
    monkeypatch.undo()

    steps = request.getfixturevalue("counted_steps")
    resumed = evaluation.train_baseline(cfg, "random", checkpoint=path, stop=StopRequest())
    assert resumed is not None and resumed.iteration == 2
    assert steps == [1], "one iteration, from the checkpoint's, not two from the start"
    for name, value in _identifier_weights(resumed).items():
        torch.testing.assert_close(value, whole[name], rtol=0, atol=0, msg=name)
    assert load_checkpoint(path)["iteration"] == 2

    steps.clear()
    hold = evaluation.train_baseline(cfg, "hold", checkpoint=path)
    assert hold is not None and hold.iteration == 2 and steps == [0, 1]
    saved = load_checkpoint(path)
    assert saved["actions"] == "hold" and saved["iteration"] == 2


def test_evaluate_stops_on_sigterm_and_the_same_command_continues(
    evaluate_script: ModuleType,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    small_networks: list[str],
    capsys: pytest.CaptureFixture,
) -> None:
    """SIGTERM during a baseline's training: exit status 143, its iteration kept, no table; the
    same command resumes that training (not from the start) and writes the table."""
    path = _saved_run(tmp_path, small_networks)
    out = tmp_path / "eval"
    args = [
        f"checkpoint={path}",
        f"out={out}",
        "methods=active,sine",
        "eval.num_embodiments=1",
        "eval.seed=4",
        "eval.baseline_iterations=2",
        "checkpoint.every=1",
        "env.episode_length_s=0.2",
    ]
    step = ActiveIdTrainer.iteration_step

    def step_then_signal(self: ActiveIdTrainer) -> dict[str, float]:
        metrics = step(self)
        os.kill(os.getpid(), signal.SIGTERM)
        return metrics

    monkeypatch.setattr(ActiveIdTrainer, "iteration_step", step_then_signal)
    assert evaluate_script.main(args) == 128 + signal.SIGTERM
    assert "while training the identifier of the sine method" in capsys.readouterr().err
    assert load_checkpoint(out / "baselines" / "sine.pt")["iteration"] == 1
    assert not (out / "table.txt").exists()
    monkeypatch.undo()

    assert evaluate_script.main(args) == 0
    printed = capsys.readouterr().out
    assert "resumed from" in printed and "at iteration 1" in printed
    assert "sine iteration 2" in printed and "sine iteration 1:" not in printed
    assert "sine" in (out / "table.txt").read_text()


def test_a_baseline_checkpoint_is_resumed_only_for_the_same_training(
    tmp_path: Path,
    small_networks: list[str],
    capsys: pytest.CaptureFixture,
    request: pytest.FixtureRequest,
) -> None:
    """The training is written at its end; a finished one is neither trained nor written again
    (folders, logging and the evaluation's own keys do not matter); a smaller budget or a
    training setting that differs is not resumed: the old file is moved aside, with the reason
    printed."""
    base = [*TINY, *small_networks, *TWO_OF_FOUR]
    path = tmp_path / "hold.pt"
    evaluation.train_baseline(
        load_cfg(CONFIG, [*base, "checkpoint.every=5"]), "hold", checkpoint=path
    )
    assert load_checkpoint(path)["iteration"] == 2, "written at the end, not only every 5"
    written = path.stat().st_mtime_ns
    steps = request.getfixturevalue("counted_steps")
    bookkeeping = ["logger.exp_name=elsewhere", "eval.seed=99", "checkpoint.every=1"]
    again = evaluation.train_baseline(
        load_cfg(CONFIG, [*base, *bookkeeping]), "hold", checkpoint=path
    )
    assert again is not None and again.iteration == 2 and steps == []
    assert path.stat().st_mtime_ns == written
    capsys.readouterr()

    for item, reason in [
        ("eval.baseline_iterations=1", "more than eval.baseline_iterations=1"),
        ("loss.clip_epsilon=0.3", "loss.clip_epsilon (0.1 -> 0.3)"),
    ]:
        steps.clear()
        trainer = evaluation.train_baseline(
            load_cfg(CONFIG, [*base, item]), "hold", checkpoint=path
        )
        printed = capsys.readouterr().out
        assert "not resuming" in printed and reason in printed, printed
        assert steps[0] == 0, "trained from the start"
        assert load_checkpoint(path)["iteration"] == trainer.iteration
        assert (tmp_path / "hold.pt.replaced").exists()


def test_a_stop_during_an_evaluation_ends_before_the_next_method(
    evaluate_script: ModuleType,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    small_networks: list[str],
    capsys: pytest.CaptureFixture,
) -> None:
    """SIGTERM while the active method is evaluated: that evaluation ends, the next method's
    identifier does not start training, exit status 143, no table."""
    path = _saved_run(tmp_path, small_networks)
    out = tmp_path / "eval"
    evaluate = evaluate_script.evaluate_method

    def evaluate_then_signal(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        os.kill(os.getpid(), signal.SIGTERM)
        return evaluate(*args, **kwargs)

    monkeypatch.setattr(evaluate_script, "evaluate_method", evaluate_then_signal)
    args = [f"checkpoint={path}", f"out={out}", "methods=active,hold", "eval.seed=4"]
    status = evaluate_script.main([*args, "eval.num_embodiments=1", "env.episode_length_s=0.2"])
    assert status == 128 + signal.SIGTERM
    assert "before the hold method" in capsys.readouterr().err
    assert not (out / "baselines" / "hold.pt").exists() and not (out / "table.txt").exists()
