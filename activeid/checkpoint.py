"""Checkpoints: written atomically, loaded safely, and complete enough to resume a run exactly.

A checkpoint is a nested dict of tensors and plain Python values (saved with ``torch.save`` and
loaded with ``torch.load(weights_only=True)``, so loading a file runs no pickled code). It is
written to a temporary file in the same folder, flushed and fsynced, then renamed over the target
(``os.replace`` is atomic on POSIX), and the folder is fsynced: a run killed mid-write leaves the
previous checkpoint intact, and its temporary file, which the next write of that checkpoint
removes. The file gets the mode an ordinary file gets (``0o666`` less the umask), so that other
users of a shared machine can evaluate it as they can read the run's logs.
"""

from __future__ import annotations

import glob
import os
import signal
import tempfile
import time
from pathlib import Path
from types import FrameType
from typing import Any

import torch


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> Path:
    """Write ``state`` to ``path`` atomically (temp file + fsync + rename); return the path.

    Temporary files of ``path`` left by an earlier writer that was killed mid-write are removed
    first (one run writes a checkpoint path at a time)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    prefix = f".{path.name}."
    for stale in path.parent.glob(f"{glob.escape(prefix)}*.tmp"):
        stale.unlink(missing_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=".tmp", dir=path.parent)
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp's 0o600 would keep it from other users
        with os.fdopen(fd, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_folder(path.parent)
    return path


def _umask() -> int:
    """The process's umask: from ``/proc/self/status`` where Linux gives it, else by setting it
    and setting it back at once (which other threads could see for that instant)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _fsync_folder(folder: Path) -> None:
    """Make a rename in ``folder`` durable (after a power loss the folder could otherwise still
    name the previous file). A no-op where folders cannot be opened (Windows)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint with ``weights_only=True``.

    Raises:
        FileNotFoundError: When ``path`` does not exist.
        ValueError: When ``path`` is not a checkpoint (not a torch file, or one that holds more
            than tensors and plain values).
    """
    path = Path(path)
    if path.is_dir():
        raise FileNotFoundError(
            f"{path} is a folder, not a checkpoint file (a run's is {path / 'checkpoint.pt'})"
        )
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several kinds (unpickling, zip, EOF, runtime)
        raise ValueError(f"{path} is not a checkpoint ({type(err).__name__})") from err
    if not isinstance(state, dict):
        raise ValueError(f"{path} is not a checkpoint (it holds a {type(state).__name__})")
    return state


def load_run_checkpoint(path: str | Path) -> dict[str, Any]:
    """:func:`load_checkpoint` of a file the recipe wrote: one that holds its run's configuration
    (``"config"``), which resuming and evaluating start from.

    Raises:
        FileNotFoundError: As :func:`load_checkpoint`.
        ValueError: As :func:`load_checkpoint`, and for a checkpoint without a configuration.
    """
    state = load_checkpoint(path)
    if "config" not in state:
        raise ValueError(f"{path} is not a checkpoint of this recipe (it holds no configuration)")
    return state


class StopRequest:
    """Turns SIGINT/SIGTERM into a flag that the training loop checks between iterations, so that
    it can write a final checkpoint and exit cleanly instead of dying mid-update. A second signal
    stops at once (``KeyboardInterrupt``), unless it comes within ``repeat_window_s`` of the
    first: then it is the same request delivered twice (a batch system signals every process of
    a job, and torchrun forwards the signal it got to its workers as well)."""

    def __init__(self, repeat_window_s: float = 2.0) -> None:
        self.requested = False
        #: The first signal received (None: none).
        self.signal: signal.Signals | None = None
        self.repeat_window_s = repeat_window_s
        self._first_at = 0.0
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        del frame
        if self.requested:
            if time.monotonic() - self._first_at < self.repeat_window_s:
                return  # the first request again, from another sender
            raise KeyboardInterrupt  # a second request: stop now
        self.requested = True
        self._first_at = time.monotonic()
        self.signal = signal.Signals(signum)
        print(f"\nreceived {self.signal.name}: finishing this iteration, writing a checkpoint")

    @property
    def exit_status(self) -> int:
        """128 + the signal's number, as a shell reports a process that signal ended (SIGTERM's
        when the stop came from another rank), so that a job script can tell "resume me" from
        "done"."""
        return 128 + (self.signal or signal.SIGTERM)

    def __enter__(self) -> StopRequest:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
