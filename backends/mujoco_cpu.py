"""CPU MuJoCo backend: one ``MjModel``/``MjData`` per env, stepped in a loop over chunks of envs,
one thread per core.

Per-env models are what make per-env embodiments possible on the C engine (an ``MjModel`` holds
one embodiment). Each control step copies the targets into every ``MjData`` and makes one
``mj_step`` call per env with ``nstep = n_substeps``; state is then gathered into float64 torch
tensors. MuJoCo releases the GIL inside ``mj_step`` and ``mj_setConst``, so chunks of envs run
in parallel threads (:func:`run_in_chunks`; on the 2-core CI machine 1.1-1.2x for Go2 and
1.4-1.5x for G1 at 64-256 envs, ``mj_setConst`` 1.5-1.8x); each env's results do not depend on
the thread count. The benchmark ``benchmarks/env_throughput.py`` compares this loop with
``mujoco.rollout`` (threads).

MuJoCo quietly resets an ``MjData`` whose ``qpos``/``qvel``/``qacc`` became non-finite or huge
(warnings ``mjWARN_BADQPOS/BADQVEL/BADQACC``). So that the env sees and counts such a divergence
instead of a silent teleport, this backend reports the state of an env whose step raised one of
these warnings as NaN (until its next :meth:`MujocoCpuBackend.reset`).
"""

from __future__ import annotations

import copy
import os
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor

import mujoco
import numpy as np
import torch

from activeid.backends.base import RANDOMIZED_FIELDS
from activeid.randomization import CPU_DERIVED_FIELDS, DERIVED_FIELDS, write_model_fields

_BAD_STATE_WARNINGS = [
    int(mujoco.mjtWarning.mjWARN_BADQPOS),
    int(mujoco.mjtWarning.mjWARN_BADQVEL),
    int(mujoco.mjtWarning.mjWARN_BADQACC),
]


#: Below this many items per thread, :func:`run_in_chunks` stays in the calling thread.
_MIN_PER_THREAD = 64

_executor: ThreadPoolExecutor | None = None

#: Read once: ``os.cpu_count()`` costs ~15 us on the CI-sized VM, and the step loop asks
#: every control step.
_CPU_COUNT = os.cpu_count() or 1


def default_threads() -> int:
    """Threads per process for the per-env MuJoCo loops: ``OMP_NUM_THREADS`` where it is set (as
    ``torchrun`` sets it to 1 for each of several processes sharing the cores), else the CPU
    count."""
    value = os.environ.get("OMP_NUM_THREADS", "").strip()
    return max(1, int(value)) if value.isdigit() else _CPU_COUNT


def _shared_executor() -> ThreadPoolExecutor:
    """The worker threads, started on first use and kept (a pool per call would cost more than
    a control step of a few envs)."""
    global _executor
    if _executor is None:
        _executor = ThreadPoolExecutor(_CPU_COUNT, thread_name_prefix="activeid-mujoco")
    return _executor


def run_in_chunks(
    work: Callable[[range, int], None],
    n: int,
    threads: int | None = None,
    min_per_thread: int | None = None,
) -> None:
    """``work(rows, k)`` over ``k``-th contiguous chunks of ``range(n)``, one thread per chunk.

    For loops over per-env MuJoCo calls that release the GIL (``mj_setConst``, ``mj_step``; on
    this project's 2-core CI machine two threads run them 1.5-1.8x faster). Each chunk's work must
    touch only its own rows and its own ``MjModel``/``MjData`` (``k`` picks a per-thread scratch
    model); the results then do not depend on the number of threads.

    Args:
        work: Called once per chunk with its rows and its chunk index ``k``.
        n: Number of rows.
        threads: Chunks (default: :func:`default_threads`), at most one per ``min_per_thread``
            rows.
        min_per_thread: Fewest rows worth a thread of their own (default ``_MIN_PER_THREAD``).
    """
    if threads is None:
        threads = min(default_threads(), _CPU_COUNT)
    per_thread = _MIN_PER_THREAD if min_per_thread is None else min_per_thread
    threads = max(1, min(threads, n // max(1, per_thread)))
    bounds = [n * k // threads for k in range(threads + 1)]
    chunks = [range(bounds[k], bounds[k + 1]) for k in range(threads)]
    if threads == 1:
        work(chunks[0], 0)
        return
    pool = _shared_executor()
    futures = [pool.submit(work, rows, k) for k, rows in enumerate(chunks[1:], 1)]
    work(chunks[0], 0)  # the calling thread takes the first chunk
    for future in futures:
        future.result()  # re-raises a chunk's exception


def _bad_state_count(warning_number: np.ndarray) -> int:
    """Bad-state warnings so far, from an ``MjData``'s ``warning.number`` array (a view kept by
    the backend: reading the attribute again costs more than the sum)."""
    a, b, c = _BAD_STATE_WARNINGS
    return int(warning_number[a] + warning_number[b] + warning_number[c])


class MujocoCpuBackend:
    """``num_envs`` CPU MuJoCo simulations of one robot (see
    :class:`~activeid.backends.base.PhysicsBackend`).

    Args:
        mjmodel: The compiled nominal scene; each env gets its own copy.
        num_envs: Number of envs N.
        device: Torch device of the tensors it returns (the simulation itself runs on the CPU).
        deterministic: Accepted for the backends' common options: CPU MuJoCo steps
            deterministically whatever its value.
    """

    #: Every constant ``mj_setConst`` derives that this engine reads (see the contract).
    derived_fields: tuple[str, ...] = (*DERIVED_FIELDS, *CPU_DERIVED_FIELDS)
    #: Masked writes go through the host (per-env ``MjModel`` arrays).
    traceable_writes: bool = False

    def __init__(
        self,
        mjmodel: mujoco.MjModel,
        num_envs: int,
        device: str | torch.device = "cpu",
        deterministic: bool = True,
    ) -> None:
        self.num_envs = num_envs
        self.device = torch.device(device)
        self.dtype = torch.float64
        self.nq, self.nv, self.nu = mjmodel.nq, mjmodel.nv, mjmodel.nu
        self.models = [copy.copy(mjmodel) for _ in range(num_envs)]
        self.datas = [mujoco.MjData(m) for m in self.models]
        # Per-env numpy views into MjData / MjModel memory (never reallocated), made once: every
        # attribute read builds a new view, which costs more than the copy at a few hundred envs.
        self._data_views = [
            (d.ctrl, d.qpos, d.qvel, d.actuator_force, d.warning.number) for d in self.datas
        ]
        self._field_views: dict[str, list[np.ndarray]] = {}
        self._qpos = np.zeros((num_envs, self.nq))
        self._qvel = np.zeros((num_envs, self.nv))
        self._force = np.zeros((num_envs, self.nu))
        #: Envs whose simulation diverged since their last reset (reported as NaN until then).
        self._diverged = np.zeros(num_envs, dtype=bool)
        self._gather()

    def _gather(self) -> None:
        for i, d in enumerate(self.datas):
            self._qpos[i] = d.qpos
            self._qvel[i] = d.qvel
            self._force[i] = d.actuator_force

    @property
    def qpos(self) -> torch.Tensor:
        """``(N, nq)`` generalized positions."""
        return torch.from_numpy(self._qpos.copy()).to(self.device)

    @property
    def qvel(self) -> torch.Tensor:
        """``(N, nv)`` generalized velocities."""
        return torch.from_numpy(self._qvel.copy()).to(self.device)

    @property
    def actuator_force(self) -> torch.Tensor:
        """``(N, nu)`` actuator torques of the last physics step."""
        return torch.from_numpy(self._force.copy()).to(self.device)

    @property
    def overflow(self) -> torch.Tensor:
        """``(N,)`` bool; CPU MuJoCo grows its buffers, so this is always False."""
        return torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)

    def reset(self, mask: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor) -> None:
        """Reset the masked rows to ``qpos``/``qvel`` (see the contract)."""
        rows = mask.nonzero().flatten().tolist()
        qpos_np, qvel_np = qpos.detach().cpu().numpy(), qvel.detach().cpu().numpy()
        for i in rows:
            m, d = self.models[i], self.datas[i]
            mujoco.mj_resetData(m, d)
            d.qpos[:] = qpos_np[i]
            d.qvel[:] = qvel_np[i]
            mujoco.mj_forward(m, d)
            self._qpos[i], self._qvel[i] = d.qpos, d.qvel
            # mj_forward's actuator_force is the PD pull towards ctrl = 0 that no step applied
            # (clipped: the true torque limit itself); the warp backend zeroes it too.
            self._force[i] = 0.0
            self._diverged[i] = False

    def step(self, ctrl: torch.Tensor, n_substeps: int) -> None:
        """Hold ``ctrl`` ``(N, nu)`` for ``n_substeps`` physics steps in every env."""
        ctrl_np = ctrl.detach().cpu().numpy()
        step = mujoco.mj_step
        models, datas, views, diverged = self.models, self.datas, self._data_views, self._diverged

        def step_rows(rows: range, _: int) -> None:
            for i in rows:
                m, d = models[i], datas[i]
                d_ctrl, d_qpos, d_qvel, d_force, warnings = views[i]
                d_ctrl[:] = ctrl_np[i]
                before = _bad_state_count(warnings)
                step(m, d, n_substeps)  # one call: fewer GIL hand-overs between the threads
                self._qpos[i], self._qvel[i], self._force[i] = d_qpos, d_qvel, d_force
                if diverged[i] or _bad_state_count(warnings) != before:
                    diverged[i] = True
                    self._qpos[i] = np.nan

        # A control step of one env is n_substeps mj_step calls (tens of microseconds each), so
        # a few envs already pay for a thread.
        run_in_chunks(step_rows, self.num_envs, min_per_thread=4)

    def write_fields(
        self,
        fields: Mapping[str, torch.Tensor],
        env_ids: torch.Tensor | None = None,
        recompute: bool = True,
        mask: torch.Tensor | None = None,
    ) -> None:
        """Write per-env model fields into the per-env ``MjModel`` copies (see the contract)."""
        if mask is not None:
            env_ids = mask.nonzero().flatten().cpu()
            fields = {name: value[env_ids.to(value.device)] for name, value in fields.items()}
        ids = range(self.num_envs) if env_ids is None else env_ids.tolist()
        # One conversion per field for the whole batch, and one call over the envs' models: per-env
        # tensor->numpy calls and per-env calls dominate otherwise (this runs at every step for the
        # torque limits).
        batch = {name: value.detach().cpu().numpy() for name, value in fields.items()}
        views = {name: self._model_field_views(name) for name in batch}
        if env_ids is not None:
            views = {name: [v[i] for i in ids] for name, v in views.items()}
        write_model_fields(views, batch)
        if recompute:
            self.recompute_constants(ids)

    def recompute_constants(self, env_ids: Sequence[int] | None = None) -> None:
        """``mj_setConst`` of the given envs (default all), in one thread per core."""
        ids = list(range(self.num_envs) if env_ids is None else env_ids)

        def recompute_rows(rows: range, _: int) -> None:
            for k in rows:
                mujoco.mj_setConst(self.models[ids[k]], self.datas[ids[k]])

        run_in_chunks(recompute_rows, len(ids))

    def _model_field_views(self, name: str) -> list[np.ndarray]:
        """Every env's ``MjModel`` array ``name`` (views, made on first use)."""
        views = self._field_views.get(name)
        if views is None:
            views = self._field_views[name] = [getattr(m, name) for m in self.models]
        return views

    def read_field(self, name: str) -> torch.Tensor:
        """``(N, *shape)`` a copy of one model field over all envs."""
        values = np.stack(self._model_field_views(name)).astype(np.float64, copy=False)
        return torch.from_numpy(values).to(self.device)

    def get_state(self) -> dict[str, torch.Tensor]:
        """Full integration state ``(N, nstate)`` (``mjSTATE_INTEGRATION``), the outputs the env
        reads (``actuator_force (N, nu)``, ``diverged (N,)``) and the model fields."""
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        size = mujoco.mj_stateSize(self.models[0], spec)
        state = np.zeros((self.num_envs, size))
        for i, (m, d) in enumerate(zip(self.models, self.datas, strict=True)):
            mujoco.mj_getState(m, d, state[i], spec)
        out = {
            "integration": torch.from_numpy(state),
            "actuator_force": torch.from_numpy(self._force.copy()),
            "diverged": torch.from_numpy(self._diverged.copy()),
        }
        names = dict.fromkeys((*RANDOMIZED_FIELDS, *self.derived_fields))
        out.update({f"model.{name}": self.read_field(name).cpu() for name in names})
        return out

    def set_state(self, state: Mapping[str, torch.Tensor]) -> None:
        """Restore a :meth:`get_state` snapshot."""
        fields = {k.removeprefix("model."): v for k, v in state.items() if k.startswith("model.")}
        # The derived constants are part of the snapshot: restore them as they were (bit for bit)
        # rather than recomputing them.
        self.write_fields(fields, recompute=False)
        integration = state["integration"].cpu().numpy()
        for i, (m, d) in enumerate(zip(self.models, self.datas, strict=True)):
            mujoco.mj_setState(m, d, integration[i], mujoco.mjtState.mjSTATE_INTEGRATION)
            mujoco.mj_forward(m, d)
            self._qpos[i], self._qvel[i], self._force[i] = d.qpos, d.qvel, d.actuator_force
        # Snapshots from before these entries existed keep mj_forward's force and no divergence.
        if "actuator_force" in state:
            self._force[:] = state["actuator_force"].cpu().numpy()
        if "diverged" in state:
            self._diverged[:] = state["diverged"].cpu().numpy()
            self._qpos[self._diverged] = np.nan
