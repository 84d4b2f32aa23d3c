"""A device-resident pool of pre-sampled embodiments, so that resets cost no host work.

Sampling an embodiment, computing its ground truth (Pinocchio), its descriptions and its derived
model constants (``mj_setConst``) is CPU work of a few hundred microseconds. Doing it at every
reset forces a host synchronization and, on MuJoCo-Warp, a ``set_const`` over all worlds inside
the step. :class:`EmbodimentPool` does that work once per entry, ahead of time, and keeps the
results as tensors on the env's device; a reset then only gathers pool rows into the reset envs
with ``torch.where`` (no ``.nonzero()``, no ``.item()``, no ``set_const``).

Diversity is kept by :meth:`EmbodimentPool.refresh`, which replaces the oldest entries with fresh
samples (the trainer calls it once per iteration, between rollouts). With ``size`` a few times the
number of envs and a refresh of a few percent per iteration, every env still meets a new
embodiment at nearly every reset, and a run sees millions of distinct embodiments.

The derived constants are computed with CPU MuJoCo (float64) and written as they are; MuJoCo-Warp
would compute the same quantities in float32 with ``set_const``.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Sequence

import mujoco
import numpy as np
import torch

from activeid.backends.mujoco_cpu import run_in_chunks
from activeid.descriptions import (
    GENERAL_NORMALIZER,
    JOINT_NORMALIZER,
    START_GEOMETRY_KEYS,
    describe,
)
from activeid.ground_truth import GroundTruth
from activeid.randomization import (
    DERIVED_FIELDS,
    EmbodimentSample,
    EmbodimentSampler,
    write_model_fields,
)
from activeid.robots.model import RobotModel


def embodiment_targets(
    robot: RobotModel,
    sample: EmbodimentSample,
    truth: GroundTruth,
    start_geometry: bool = False,
) -> dict[str, torch.Tensor]:
    """What the env keeps per embodiment of ``sample`` besides model fields: descriptions, ground
    truth and actuation parameters, float64 on the CPU.

    Keys: ``joint_phys``, ``joint_norm`` ``(N, J, Dj)``; ``general_phys``, ``general_norm``
    ``(N, Dg)``; ``total_mass (N, 1)``, ``com (N, 3)``, ``inertia (N, 3, 3)``; ``q_nominal``,
    ``max_torque``, ``max_velocity`` ``(N, J)``; ``jnt_range (N, J, 2)``; ``action_scale``,
    ``spawn_height`` ``(N,)``; with ``start_geometry`` also the collision geoms at the nominal
    pose (:data:`~activeid.descriptions.START_GEOMETRY_KEYS`), from which
    :class:`~activeid.descriptions.StartHeight` finds the height of a start pose around it.
    """
    gt = truth.compute(sample)
    desc = describe(robot, sample, gt)
    geometry = {key: getattr(desc, key) for key in START_GEOMETRY_KEYS} if start_geometry else {}
    return {
        **geometry,
        "joint_phys": desc.joint,
        "joint_norm": JOINT_NORMALIZER.normalize(desc.joint),
        "general_phys": desc.general,
        "general_norm": GENERAL_NORMALIZER.normalize(desc.general),
        "total_mass": gt["total_mass"],
        "com": gt["com"],
        "inertia": gt["inertia"],
        "q_nominal": sample.nominal_position,
        "max_torque": sample.max_torque,
        "max_velocity": sample.max_velocity,
        "jnt_range": sample.jnt_range,
        "action_scale": sample.action_scale,
        "spawn_height": desc.spawn_height,
    }


def embodiment_entries(
    robot: RobotModel,
    sample: EmbodimentSample,
    truth: GroundTruth,
    scratch: mujoco.MjModel | None = None,
    derived_fields: Sequence[str] = DERIVED_FIELDS,
    start_geometry: bool = False,
) -> dict[str, torch.Tensor]:
    """Everything a reset writes for each embodiment of ``sample``: the
    :func:`embodiment_targets` (with ``start_geometry``) plus the model fields under
    ``field.<mujoco name>`` ``(N, *shape)``, float64 on the CPU, with the ``derived_fields`` as
    ``mj_setConst`` leaves them (a derived field that is also sampled, such as a geom bound,
    takes the derived value)."""
    fields = sample.model_fields(robot)
    n = sample.batch_size[0]
    first = scratch if scratch is not None else copy.copy(robot.mjmodel)
    derived = {name: np.empty((n, *getattr(first, name).shape)) for name in derived_fields}
    batch = {name: v.numpy() for name, v in fields.items()}

    def fill(rows: range, k: int) -> None:
        # One scratch model per thread: write a sample, derive its constants, read them out.
        m = first if k == 0 else copy.copy(robot.mjmodel)
        d = mujoco.MjData(m)
        views = {name: getattr(m, name) for name in batch}
        for i in rows:
            write_model_fields(views, {key: v[i] for key, v in batch.items()})
            mujoco.mj_setConst(m, d)
            for name in derived_fields:
                derived[name][i] = getattr(m, name)

    run_in_chunks(fill, n)
    out = {f"field.{k}": v for k, v in fields.items()}
    out.update({f"field.{k}": torch.from_numpy(v) for k, v in derived.items()})
    out.update(embodiment_targets(robot, sample, truth, start_geometry))
    return out


def entry_model_fields(entries: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The model fields among :func:`embodiment_entries`' (or a pool gather's) entries, under
    their MuJoCo names (the ``field.`` prefix removed)."""
    return {k.removeprefix("field."): v for k, v in entries.items() if k.startswith("field.")}


class EmbodimentPool:
    """Pre-sampled embodiments of one robot, held on the env's device.

    Args:
        robot: The robot's compiled nominal model.
        sampler: Its embodiment sampler.
        truth: Its Pinocchio ground truth.
        size: Number of entries P.
        generator: CPU generator for sampling (the env's).
        device: Device of the entries.
        field_dtype: Dtype of the model-field entries (the backend's).
        derived_fields: The derived constants to precompute (the backend's ``derived_fields``).
        start_geometry: Keep the entries' collision geometry too (:func:`embodiment_targets`),
            for starts away from the nominal pose.
    """

    def __init__(
        self,
        robot: RobotModel,
        sampler: EmbodimentSampler,
        truth: GroundTruth,
        size: int,
        generator: torch.Generator,
        device: torch.device,
        field_dtype: torch.dtype,
        derived_fields: Sequence[str] = DERIVED_FIELDS,
        start_geometry: bool = False,
    ) -> None:
        if size < 1:
            raise ValueError(f"pool size must be >= 1, got {size}")
        self.robot, self.sampler, self.truth = robot, sampler, truth
        self.size, self.device, self.field_dtype = size, device, field_dtype
        self.derived_fields = tuple(derived_fields)
        #: Whether the entries hold their collision geometry (False after loading a pool saved
        #: without it).
        self.start_geometry = start_geometry
        self._scratch = copy.copy(robot.mjmodel)
        self._next = 0
        first = self._make(size, generator)
        # One (P, width) table per dtype, every entry a view of its columns, so that a gather is
        # one index_select per dtype (on CUDA: one kernel instead of one per entry).
        self._tables: dict[torch.dtype, torch.Tensor] = {}
        self._columns: dict[str, tuple[torch.dtype, int, int, tuple[int, ...]]] = {}
        widths: dict[torch.dtype, int] = {}
        for k, v in first.items():
            start = widths.get(v.dtype, 0)
            widths[v.dtype] = start + v[0].numel()
            self._columns[k] = (v.dtype, start, widths[v.dtype], tuple(v.shape[1:]))
        for dtype, width in widths.items():
            self._tables[dtype] = torch.empty(size, width, dtype=dtype, device=device)
        #: Entry name -> ``(P, *shape)`` view of the pool's tables.
        self.entries = self._views(self._tables, size)
        self._store(torch.arange(size, device=device), first)
        self.sampled = size

    def _views(self, tables: dict[torch.dtype, torch.Tensor], rows: int) -> dict[str, torch.Tensor]:
        """Every entry as a ``(rows, *shape)`` view of its columns in ``tables``."""
        return {
            k: tables[dtype][:, start:stop].view(rows, *shape)
            for k, (dtype, start, stop, shape) in self._columns.items()
        }

    def _make(self, n: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
        entries = embodiment_entries(
            self.robot,
            self.sampler.sample(n, generator),
            self.truth,
            self._scratch,
            self.derived_fields,
            self.start_geometry,
        )
        out = {}
        for k, v in entries.items():
            dtype = self.field_dtype if k.startswith("field.") else torch.float32
            out[k] = v.to(device=self.device, dtype=dtype)
        return out

    def _store(self, rows: torch.Tensor, entries: dict[str, torch.Tensor]) -> None:
        for k, v in entries.items():
            self.entries[k][rows] = v

    def refresh(self, count: int, generator: torch.Generator) -> None:
        """Replace the ``count`` oldest entries with fresh samples (round robin)."""
        count = min(int(count), self.size)
        if count <= 0:
            return
        rows = (torch.arange(count) + self._next) % self.size
        self._store(rows.to(self.device), self._make(count, generator))
        self._next = int((self._next + count) % self.size)
        self.sampled += count

    def gather(self, index: torch.Tensor) -> dict[str, torch.Tensor]:
        """Entries ``index`` (``(n,)`` int64 on the pool's device), keyed as in
        :func:`embodiment_entries`."""
        tables = {dtype: t.index_select(0, index) for dtype, t in self._tables.items()}
        return self._views(tables, index.shape[0])

    def state_dict(self) -> dict[str, object]:
        """The pool's contents and refresh pointer (for exact resume); the collision geometry only
        where the entries hold it (:attr:`start_geometry`)."""
        skip = () if self.start_geometry else START_GEOMETRY_KEYS
        return {
            "entries": {k: v.cpu() for k, v in self.entries.items() if k not in skip},
            "next": self._next,
            "sampled": self.sampled,
        }

    def load_state_dict(self, state: dict[str, object]) -> None:
        """Restore :meth:`state_dict`. Saved collision geometry this pool does not keep is left
        out. A pool saved without the geometry this one keeps (by a version before it, or with
        ``init_joint_noise=0``) restores the rest and clears :attr:`start_geometry`: its starts
        then take the nominal pose's height."""
        saved: dict[str, torch.Tensor] = state["entries"]  # type: ignore[assignment]
        for k, v in saved.items():
            if k in self.entries:
                self.entries[k].copy_(v.to(self.device))
        if self.start_geometry and not all(key in saved for key in START_GEOMETRY_KEYS):
            warnings.warn(
                "the saved embodiment pool has no collision geometry (saved by an earlier version "
                "or with env.init_joint_noise=0): starts away from the nominal pose take the "
                "nominal pose's height, which may put feet into the floor",
                stacklevel=2,
            )
            self.start_geometry = False
        self._next = int(state["next"])  # type: ignore[arg-type]
        self.sampled = int(state["sampled"])  # type: ignore[arg-type]
