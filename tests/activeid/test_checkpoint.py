"""Checkpoints (activeid.checkpoint): atomic writes, safe loads, and the stop request; and the
configuration a resumed run takes from one (activeid.config.saved_cfg)."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from activeid import checkpoint
from activeid.checkpoint import StopRequest, load_checkpoint, save_checkpoint
from activeid.config import ConfigError, changed_keys, load_cfg, saved_cfg

CONFIG = Path(__file__).resolve().parents[2] / "recipes" / "configs" / "ppo_active_id.yaml"


def test_a_write_that_fails_midway_leaves_the_previous_checkpoint_and_no_temp_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = save_checkpoint(tmp_path / "checkpoint.pt", {"iteration": 1, "w": torch.ones(3)})
    real_save = torch.save

    def half_written(state: object, f: object) -> None:
        real_save({"iteration": 2, "w": torch.zeros(1000)}, f)
        f.truncate(100)  # a partial file, then the failure (disk full, killed)
        raise OSError("no space left on device")

    monkeypatch.setattr(checkpoint.torch, "save", half_written)
    with pytest.raises(OSError, match="no space left"):
        save_checkpoint(path, {"iteration": 2})
    assert load_checkpoint(path)["iteration"] == 1
    assert os.listdir(tmp_path) == ["checkpoint.pt"]


def test_a_write_removes_a_killed_writers_temp_file_and_leaves_a_readable_file(
    tmp_path: Path,
) -> None:
    """A writer killed mid-write (SIGKILL: no cleanup) leaves its temp file; the next write of the
    same checkpoint removes it, and not other files' temp files. The checkpoint gets an ordinary
    file's mode (the umask's), not mkstemp's owner-only 0o600."""
    (tmp_path / ".checkpoint.pt.k1ll3d.tmp").write_bytes(b"half a checkpoint")
    (tmp_path / ".weights.pt.other.tmp").write_bytes(b"another file's")
    old = os.umask(0o022)
    try:
        path = save_checkpoint(tmp_path / "checkpoint.pt", {"iteration": 1})
    finally:
        os.umask(old)
    assert sorted(os.listdir(tmp_path)) == [".weights.pt.other.tmp", "checkpoint.pt"]
    assert path.stat().st_mode & 0o777 == 0o644


def test_stop_request_names_the_signal_it_received() -> None:
    """The first signal is kept (the recipe's exit status is 128 + its number)."""
    with StopRequest() as stop:
        assert stop.signal is None
        signal.raise_signal(signal.SIGINT)
    assert stop.requested and stop.signal == signal.SIGINT


class _Payload:
    def __reduce__(self) -> tuple:
        return (print, ("unpickled code ran",))


def test_a_file_holding_more_than_tensors_and_values_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "evil.pt"
    torch.save({"x": _Payload()}, path)
    with pytest.raises(ValueError, match="is not a checkpoint"):
        load_checkpoint(path)


def test_stop_request_flags_the_first_signal_interrupts_at_the_second_and_restores() -> None:
    """The first signal sets the flag; one right after it is the same request delivered twice
    (a batch system and torchrun both signal a worker) and is ignored; a later one interrupts;
    the previous handlers come back."""
    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    with StopRequest(repeat_window_s=0.2) as stop:
        assert not stop.requested
        signal.raise_signal(signal.SIGTERM)
        assert stop.requested
        signal.raise_signal(signal.SIGTERM)  # within the window: no interruption
        time.sleep(0.25)
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before


def test_saved_cfg_validates_drops_stale_keys_and_applies_overrides(
    capsys: pytest.CaptureFixture,
) -> None:
    saved = OmegaConf.to_container(load_cfg(CONFIG, ["loss.gamma=0.95"]))
    saved["loss"]["retired_option"] = 3  # a key of an older version
    cfg = saved_cfg(saved, ["env.num_envs=4"])
    assert cfg.loss.gamma == 0.95 and cfg.env.num_envs == 4
    assert "loss.retired_option is no longer used" in capsys.readouterr().out
    with pytest.raises(ConfigError, match="loss.gamma=1.5 must be in"):
        saved_cfg(saved, ["loss.gamma=1.5"])


def test_changed_keys_name_what_a_resume_computes_differently_not_where_it_writes() -> None:
    saved = OmegaConf.to_container(load_cfg(CONFIG))
    now = load_cfg(CONFIG, ["loss.gamma=0.9", "logger.exp_name=other", "resume=/x/checkpoint.pt"])
    assert changed_keys(saved, now) == ["loss.gamma (0.99 -> 0.9)"]
