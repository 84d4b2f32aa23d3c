"""The README's example of the modules composed by hand in plain TorchRL runs as written."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[2] / "README.md"


def test_readme_composition_example_runs_one_ppo_step() -> None:
    text = README.read_text()
    section = text.split("## The modules in another TorchRL project", 1)[1].split("\n## ", 1)[0]
    (code,) = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    scope: dict = {}
    exec(compile(code, str(README), "exec"), scope)  # noqa: S102
    losses, identifier = scope["losses"], scope["identifier"]
    assert {"loss_objective", "loss_critic", "loss_identification"} <= set(losses.keys())
    assert scope["rollout"].shape == (4, 16)
    grads = [p.grad for p in identifier.parameters()]
    assert all(g is not None for g in grads) and any(g.abs().sum() > 0 for g in grads)
