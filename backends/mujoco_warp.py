"""MuJoCo-Warp backend: ``num_envs`` worlds of one robot on one ``mujoco_warp`` Model and Data.

:class:`MujocoWarpBackend` implements :class:`~activeid.backends.base.PhysicsBackend` on
`MuJoCo Warp <https://github.com/google-deepmind/mujoco_warp>`_ (pinned 4.0.0). It owns:

* one ``mujoco_warp.Model`` built with ``put_model(mjm, batch_sizes=...)`` in which the fields of
  :data:`~activeid.backends.base.RANDOMIZED_FIELDS` (and the derived constants that
  ``set_const`` writes, see :data:`DERIVED_FIELDS`) have a leading per-world dimension ``N``; every
  other model field stays shared (leading dimension 1, read as ``worldid % 1``);
* one ``mujoco_warp.Data`` with ``nworld = N`` and fixed contact/constraint buffers;
* zero-copy torch views (``wp.to_torch``) of the state (``qpos``, ``qvel``, ``ctrl``,
  ``actuator_force``, the overflow bitmask) and of the per-world model fields, created once;
* on CUDA, CUDA graphs of the ``n_substeps`` step loop, of the masked ``reset_data`` and of
  ``set_const``, each captured once on first use and replayed afterwards. Called while torch is
  capturing (``torch.cuda.graph``), the launches join torch's graph instead (a warp "external"
  capture), so policy, glue and physics can form one graph. The CUDA paths are written to the
  warp/mujoco_warp APIs but have only been run on warp's CPU device so far (see the ``gpu`` tests).

Devices: the code runs on warp's CPU device (tests, eagerly) and on CUDA (training, graphs). All
warp work on CUDA is issued on torch's *current* stream, so torch ops before and after a call are
ordered with it without any host synchronization. Kernels compile on first use (tens of seconds on
CPU for a new model/option set) and are cached in ``~/.cache/warp`` (``WARP_CACHE_PATH`` or
``wp.config.kernel_cache_dir`` moves it).

Overflow: mujoco_warp never aborts; it ORs per-world bits of :class:`mujoco_warp.OverflowType`
into ``Data.overflow`` (kept until ``reset_data`` clears the row).
:attr:`MujocoWarpBackend.overflow` reports only *buffer* overflows (:data:`BUFFER_OVERFLOW`):
constraint rows dropped (``nefc > njmax``), contacts dropped (the contact pool ``naconmax`` is
shared by all worlds, so mujoco_warp flags *every* world when it overflows), CCD/EPA/height-field
buffers. The solver reaching its
iteration cap (``ITERATIONS``/``LS_ITERATIONS``) is routine with few Newton iterations and is not
an overflow; the raw bits are in :attr:`MujocoWarpBackend.overflow_bits`.

Out of scope: rendering, sensors, contacts beyond the overflow flag, sleeping/islands, and model
changes that alter topology (number of bodies, joints, geoms or actuators).
"""

from __future__ import annotations

import dataclasses
import gc
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import mujoco
import mujoco_warp as mjw
import numpy as np
import torch
import warp as wp
from mujoco_warp._src import types as _mjw_types
from mujoco_warp._src import warp_util as _mjw_warp_util
from mujoco_warp._src.io import _default_njmax

from activeid.backends.base import RANDOMIZED_FIELDS
from activeid.randomization import DERIVED_FIELDS, write_model_fields
from activeid.tensors import masked_write

if TYPE_CHECKING:
    from activeid.backends.base import PhysicsBackend

#: Model fields written by ``mujoco_warp.set_const`` (besides ``geom_aabb``/``geom_rbound``) are
#: :data:`activeid.randomization.DERIVED_FIELDS`. They must be per-world too, otherwise
#: ``set_const`` computes them for world 0 only and every world uses world 0's constraint weights
#: (``*_invweight0`` set the contact/limit softness).

#: Derived fields that exist only when the model has tendons / equality constraints.
_TENDON_DERIVED: tuple[str, ...] = ("tendon_invweight0", "tendon_length0")
_EQ_DERIVED: tuple[str, ...] = ("eq_data",)

#: ``Data`` fields carried from one step to the next (MuJoCo's ``mjSTATE_INTEGRATION`` minus
#: what our scenes never have: mocap, equality, user data, plugins, history). ``qacc_warmstart``
#: seeds the Newton solver, so it is needed for a bit-exact continuation.
STATE_FIELDS: tuple[str, ...] = (
    "time",
    "qpos",
    "qvel",
    "act",
    "qacc_warmstart",
    "ctrl",
    "qfrc_applied",
    "xfrc_applied",
)

#: Outputs of the last step that :meth:`MujocoWarpBackend.get_state` saves too (the env reads them).
_OUTPUT_STATE: tuple[str, ...] = ("actuator_force", "overflow_bits")

#: Overflow bits that mean a buffer was too small (results of the world are then wrong).
BUFFER_OVERFLOW: int = int(
    mjw.OverflowType.ALL & ~(mjw.OverflowType.ITERATIONS | mjw.OverflowType.LS_ITERATIONS)
)

_FIXED = int(mjw.SetConstGroup.FIXED)
_QPOS0 = int(mjw.SetConstGroup.KIN0 | mjw.SetConstGroup.INERT0)

#: ``set_const`` groups a written field invalidates (fields absent here need none). FIXED:
#: ``body_subtreemass`` and the geom bounds (``geom_aabb``/``geom_rbound`` from ``geom_size``).
#: KIN0|INERT0: everything computed at ``qpos0`` (``dof/body_invweight0``, ``actuator_acc0``), which
#: depends on kinematics (body and joint placement) and on the mass matrix.
SET_CONST_GROUPS: dict[str, int] = {
    "body_mass": _FIXED | _QPOS0,
    "geom_size": _FIXED,
    "body_pos": _QPOS0,
    "body_quat": _QPOS0,
    "body_ipos": _QPOS0,
    "body_iquat": _QPOS0,
    "body_inertia": _QPOS0,
    "jnt_axis": _QPOS0,
    "jnt_pos": _QPOS0,
    "dof_armature": _QPOS0,
    "qpos0": _QPOS0,
}


def _torch_device(device: str | torch.device) -> torch.device:
    dev = torch.device(device)
    if dev.type == "cuda" and dev.index is None:
        dev = torch.device("cuda", torch.cuda.current_device())
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"MujocoWarpBackend runs on 'cpu' or 'cuda' devices, got {dev}")
    return dev


class MujocoWarpBackend:
    """``num_envs`` MuJoCo-Warp worlds of one robot with per-world model fields.

    Args:
        mjmodel: The compiled scene (``compile_scene(build_scene(robot))``). Its values are the
            initial values of every world; it is not modified.
        num_envs: Number of worlds ``N``.
        device: Torch device of all tensors (``"cuda"``, ``"cuda:1"`` or ``"cpu"``).
        nconmax: Contacts allocated *per world* (``naconmax = N * nconmax`` contacts are pooled:
            one world may use more than ``nconmax`` as long as the pool holds). ``None``: the
            mujoco_warp heuristic (48 for a flat-ground robot, far above the ~10 a falling Go2 or
            ~20 a falling G1 makes).
        njmax: Constraint rows per world (a hard per-world cap). With pyramidal cones and
            ``condim=3`` a contact takes 4 rows, plus one per active joint limit and one per dof
            with ``frictionloss > 0``. ``None``: ``max(mujoco_warp default, 6 nv)`` rounded up to
            16 (112 for Go2, 224 for G1; measured maxima in falls: 48 and 102).
        graph: On CUDA, capture step / reset / set_const into CUDA graphs (needs warp's mempool;
            falls back to eager launches with a warning). Ignored on CPU.
        batched_fields: Model fields to allocate per world (must be batchable in mujoco_warp: a
            ``*`` leading dimension). :data:`DERIVED_FIELDS` are added automatically, and
            ``geom_aabb``/``geom_rbound`` whenever ``geom_size`` is listed.
        warn_overflow: Let mujoco_warp print overflow warnings from its kernels (off by default:
            it would print the routine solver-iteration cap every step).
        naconmax: Total contact pool of all worlds; overrides ``nconmax`` when given.
        deterministic: Ask for run-to-run bitwise repeatable stepping (mujoco_warp's
            ``opt.deterministic`` with every ``DeterminismType`` bit: contact sort, canonical
            constraint rows, order-invariant reductions); slower. mujoco_warp 4.0.0 implements
            the reductions only (the contact sort and the constraint-row order are stubs), so
            on CUDA only motion without constraint rows (no contact, joint limit or joint
            friction) repeats bit for bit.

    Attributes:
        num_envs: ``N``.
        device: Torch device of every tensor.
        dtype: ``torch.float32`` (mujoco_warp is single precision).
        nq, nv, nu: Model sizes.
        physics_dt: Physics time step (s).
        njmax: Constraint rows per world.
        naconmax: Contact pool of all worlds.
        model: The ``mujoco_warp.Model`` (advanced use; never replace its arrays after a graph
            was captured: graphs keep the old pointers).
        data: The ``mujoco_warp.Data`` (same caveat).

    Raises:
        ValueError: A field of ``batched_fields`` is not batchable in mujoco_warp, or a bad device.
        NotImplementedError: The model uses a feature mujoco_warp lacks (raised by ``put_model``).
    """

    #: The constants ``set_const`` derives per world (see the contract): the invweights,
    #: subtree masses and ``actuator_acc0``, and the geom bounds it recomputes from the sizes.
    derived_fields: tuple[str, ...] = (*DERIVED_FIELDS, "geom_rbound", "geom_aabb")
    #: Masked writes are ``torch.where`` into zero-copy views of the per-world fields.
    traceable_writes: bool = True

    def __init__(
        self,
        mjmodel: mujoco.MjModel,
        num_envs: int,
        device: str | torch.device = "cuda",
        nconmax: int | None = None,
        njmax: int | None = None,
        graph: bool = True,
        batched_fields: Sequence[str] = RANDOMIZED_FIELDS,
        warn_overflow: bool = False,
        naconmax: int | None = None,
        deterministic: bool = False,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs = int(num_envs)
        self.device = _torch_device(device)
        self.dtype = torch.float32
        self.nq, self.nv, self.nu = int(mjmodel.nq), int(mjmodel.nv), int(mjmodel.nu)
        self.physics_dt = float(mjmodel.opt.timestep)

        wp.init()
        self._wp_device = wp.get_device(
            "cpu" if self.device.type == "cpu" else f"cuda:{self.device.index}"
        )
        self._is_cuda = self._wp_device.is_cuda

        names = self._batched_names(mjmodel, batched_fields)
        if njmax is None:
            # mujoco_warp's guess (64 for nv <= ~40 on flat ground) is too small for humanoids.
            njmax = -(-max(_default_njmax(mjmodel), 6 * mjmodel.nv) // 16) * 16
        with wp.ScopedDevice(self._wp_device):
            try:
                self.model = mjw.put_model(mjmodel, batch_sizes={n: self.num_envs for n in names})
            except ValueError as err:
                raise ValueError(
                    f"{err} Fields batchable in mujoco_warp {mjw.__version__}: "
                    f"{', '.join(_batchable_fields())}"
                ) from err
            self.data = mjw.make_data(
                mjmodel, nworld=self.num_envs, nconmax=nconmax, njmax=njmax, naconmax=naconmax
            )
        self.njmax = int(self.data.njmax)
        self.naconmax = int(self.data.naconmax)
        # Kernels specialize on this bitmask: set it once, before anything compiles.
        self.model.opt.warn_overflow = int(mjw.OverflowType.ALL) if warn_overflow else 0
        self.model.opt.deterministic = bool(deterministic)

        self._graph_enabled = False
        if self._is_cuda:
            if not wp.is_conditional_graph_supported():
                # The Newton loop uses a conditional while-node; without it, run fixed iterations.
                self.model.opt.graph_conditional = False
            if graph and not wp.is_mempool_enabled(self._wp_device):
                warnings.warn(
                    "warp's CUDA mempool is off: MujocoWarpBackend runs without CUDA graphs "
                    "(much slower); enable it with wp.set_mempool_enabled(device, True)",
                    stacklevel=2,
                )
            self._graph_enabled = bool(graph) and wp.is_mempool_enabled(self._wp_device)
            self._capture_stream = wp.Stream(self._wp_device)
        self._graphs: dict[Any, wp.Graph | None] = {}
        self._external_graphs: list[wp.Graph] = []
        self._wp_streams: dict[int, wp.Stream] = {}

        d = self.data
        self._qpos = wp.to_torch(d.qpos)  # (N, nq)
        self._qvel = wp.to_torch(d.qvel)  # (N, nv)
        self._ctrl = wp.to_torch(d.ctrl)  # (N, nu)
        self._actuator_force = wp.to_torch(d.actuator_force)  # (N, nu)
        self._overflow_bits = wp.to_torch(d.overflow)  # (N,) int32
        self._nefc = wp.to_torch(d.nefc)  # (N,) int32
        self._reset_mask_wp = wp.zeros(self.num_envs, dtype=bool, device=self._wp_device)
        self._reset_mask = wp.to_torch(self._reset_mask_wp)  # (N,) bool
        self._fields: dict[str, torch.Tensor] = {}
        for name in names:
            view = wp.to_torch(getattr(self.model, name))
            shape = tuple(np.shape(getattr(mjmodel, name)))
            self._fields[name] = view.view(self.num_envs, *shape)  # (N, *mjmodel shape), shared
        for name in ("qpos", "qvel", "ctrl", "actuator_force"):
            t = getattr(self, f"_{name}")
            assert t.device == self.device and t.dtype == self.dtype, (name, t.device, t.dtype)
        self._mjmodel_shape = {
            name: tuple(np.shape(getattr(mjmodel, name)))
            for name in _batchable_fields()
            if hasattr(mjmodel, name)
        }
        if self._is_cuda:
            wp.synchronize_device(self._wp_device)

    # ------------------------------------------------------------------ construction helpers

    @staticmethod
    def _batched_names(mjmodel: mujoco.MjModel, batched_fields: Sequence[str]) -> tuple[str, ...]:
        names = list(dict.fromkeys(batched_fields))
        if "geom_size" in names:
            names += ["geom_aabb", "geom_rbound"]
        names += list(DERIVED_FIELDS)
        if mjmodel.ntendon:
            names += list(_TENDON_DERIVED)
        if mjmodel.neq:
            names += list(_EQ_DERIVED)
        return tuple(dict.fromkeys(names))

    # ------------------------------------------------------------------ warp launch plumbing

    def _stream(self) -> wp.Stream:
        """The warp wrapper of torch's current CUDA stream (cached per stream handle)."""
        ts = torch.cuda.current_stream(self.device)
        ws = self._wp_streams.get(ts.cuda_stream)
        if ws is None:
            ws = self._wp_streams[ts.cuda_stream] = wp.stream_from_torch(ts)
        return ws

    def _run(self, key: Any, fn: Callable[[], None]) -> None:
        """Run ``fn`` (warp launches only): eagerly on CPU, as a replayed CUDA graph on CUDA.

        The graph is captured on first use of ``key`` on a private stream and replayed on torch's
        current stream. If capture fails, ``fn`` runs eagerly from then on (with a warning). If
        torch is capturing a CUDA graph on the current stream, the launches join that capture.
        """
        with wp.ScopedDevice(self._wp_device):
            if not self._is_cuda:
                fn()
                return
            stream = self._stream()
            if torch.cuda.is_current_stream_capturing():
                # Inside the caller's torch.cuda.graph: record the launches into *that* graph
                # (registered with warp as an external capture, so its allocations and the
                # solver's conditional while-node work) instead of replaying our own graph.
                gc_enabled = gc.isenabled()
                gc.disable()
                try:
                    with wp.ScopedStream(stream, sync_enter=False):
                        wp.capture_begin(stream=stream, external=True, force_module_load=False)
                        try:
                            fn()
                        finally:
                            # Keep the Graph: it owns what was allocated during the capture.
                            self._external_graphs.append(wp.capture_end(stream=stream))
                finally:
                    if gc_enabled:
                        gc.enable()
                return
            if not self._graph_enabled:
                with wp.ScopedStream(stream, sync_enter=False):
                    fn()
                return
            if key not in self._graphs:
                self._graphs[key] = self._capture(fn, stream)
            g = self._graphs[key]
            if g is None:
                with wp.ScopedStream(stream, sync_enter=False):
                    fn()
            else:
                wp.capture_launch(g, stream=stream)

    def _capture(self, fn: Callable[[], None], stream: wp.Stream) -> wp.Graph | None:
        # Work queued on torch's stream must precede the capture-time module loads and uploads.
        self._capture_stream.wait_stream(stream)
        gc_enabled = gc.isenabled()
        gc.disable()  # a stale Graph destructor recorded into a live capture corrupts it (mjlab)
        try:
            with wp.ScopedStream(self._capture_stream, sync_enter=False):
                with wp.ScopedCapture(stream=self._capture_stream) as cap:
                    fn()
            return cap.graph
        except Exception as err:  # noqa: BLE001 - fall back to eager rather than fail training
            warnings.warn(f"CUDA graph capture failed ({err}); running eagerly", stacklevel=3)
            return None
        finally:
            if gc_enabled:
                gc.enable()
            stream.wait_stream(self._capture_stream)

    # ------------------------------------------------------------------ state

    @property
    def qpos(self) -> torch.Tensor:
        """``(N, nq)`` generalized positions (free joint: xyz, quaternion wxyz). A live view."""
        return self._qpos

    @property
    def qvel(self) -> torch.Tensor:
        """``(N, nv)`` generalized velocities (free joint: linear world, angular local). A view."""
        return self._qvel

    @property
    def ctrl(self) -> torch.Tensor:
        """``(N, nu)`` controls held during the last :meth:`step`. A live view."""
        return self._ctrl

    @property
    def actuator_force(self) -> torch.Tensor:
        """``(N, nu)`` actuator torques of the last physics step (N m). A live view."""
        return self._actuator_force

    @property
    def overflow_bits(self) -> torch.Tensor:
        """``(N,)`` int32 raw ``mujoco_warp.OverflowType`` bits since each row's last reset."""
        return self._overflow_bits

    @property
    def overflow(self) -> torch.Tensor:
        """``(N,)`` bool: buffer overflow (:data:`BUFFER_OVERFLOW`) since the row's last reset.

        Computed on device (no host synchronization).
        """
        return (self._overflow_bits & BUFFER_OVERFLOW) != 0

    @property
    def nefc(self) -> torch.Tensor:
        """``(N,)`` int32 constraint rows of the last step (size ``njmax`` from its maximum)."""
        return self._nefc

    def reset(self, mask: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor) -> None:
        """Reset the rows where ``mask`` is True; other rows are untouched.

        Masked rows get mujoco_warp's ``reset_data`` (time, warm start, ``ctrl``, ``act``,
        applied forces, contacts and the overflow bits cleared) and then the given state;
        ``actuator_force`` is zeroed. No host synchronization.

        Args:
            mask: ``(N,)`` bool rows to reset.
            qpos: ``(N, nq)`` full-batch positions (only masked rows are read).
            qvel: ``(N, nv)`` full-batch velocities (only masked rows are read).
        """
        mask = mask.to(device=self.device, dtype=torch.bool)
        self._reset_mask.copy_(mask)
        self._run("reset", lambda: mjw.reset_data(self.model, self.data, reset=self._reset_mask_wp))
        rows = mask[:, None]
        qpos = qpos.to(device=self.device, dtype=self.dtype)
        qvel = qvel.to(device=self.device, dtype=self.dtype)
        masked_write(self._qpos, rows, qpos)
        masked_write(self._qvel, rows, qvel)
        self._actuator_force.masked_fill_(rows, 0.0)

    def step(self, ctrl: torch.Tensor, n_substeps: int) -> None:
        """Hold ``ctrl`` and advance every world by ``n_substeps`` physics steps.

        On CUDA the ``n_substeps`` loop is one CUDA graph, captured at the first call with that
        ``n_substeps`` and replayed afterwards (no host synchronization).

        Args:
            ctrl: ``(N, nu)`` controls (cast to float32).
            n_substeps: Physics steps per call.
        """
        self._ctrl.copy_(ctrl)
        n = int(n_substeps)

        def substeps() -> None:
            for _ in range(n):
                mjw.step(self.model, self.data)

        self._run(("step", n), substeps)

    def get_state(self) -> dict[str, torch.Tensor]:
        """A snapshot (copies) of everything the next :meth:`step` depends on, for checkpoints.

        Keys: the integration state named as in ``mujoco_warp.Data`` (:data:`STATE_FIELDS`:
        ``time (N,)``, ``qpos``, ``qvel``, ``act``, ``qacc_warmstart``, ``ctrl``, ``qfrc_applied``,
        ``xfrc_applied (N, nbody, 6)``), the outputs the env reads (``actuator_force``,
        ``overflow_bits``), and every per-world model field under its MuJoCo name
        (:attr:`batched_fields`, derived constants included). Everything else in ``Data`` is
        recomputed from these at the start of a step.

        Returns:
            Name -> ``(N, ...)`` tensor on :attr:`device`.
        """
        state = {name: wp.to_torch(getattr(self.data, name)).clone() for name in STATE_FIELDS}
        state["actuator_force"] = self._actuator_force.clone()
        state["overflow_bits"] = self._overflow_bits.clone()
        state.update({name: view.clone() for name, view in self._fields.items()})
        return state

    def set_state(self, state: Mapping[str, torch.Tensor]) -> None:
        """Restore a :meth:`get_state` snapshot (same robot and ``num_envs``).

        Args:
            state: As returned by :meth:`get_state`; missing keys keep their current values.

        Raises:
            KeyError: An unknown key.
            ValueError: A tensor with the wrong shape.
        """
        for name, value in state.items():
            if name in self._fields:
                dst = self._fields[name]
            elif name in STATE_FIELDS:
                dst = wp.to_torch(getattr(self.data, name))
            elif name in _OUTPUT_STATE:
                dst = getattr(self, f"_{name}")
            else:
                raise KeyError(
                    f"unknown state key {name!r}; known: "
                    f"{', '.join((*STATE_FIELDS, *_OUTPUT_STATE, *self._fields))}"
                )
            if tuple(value.shape) != tuple(dst.shape):
                raise ValueError(
                    f"state {name!r}: expected shape {tuple(dst.shape)}, got {tuple(value.shape)}"
                )
            dst.copy_(value)

    # ------------------------------------------------------------------ model fields

    @property
    def batched_fields(self) -> tuple[str, ...]:
        """Names of the per-world model fields (writable with :meth:`write_fields`)."""
        return tuple(self._fields)

    def field_view(self, name: str) -> torch.Tensor:
        """``(N, *mjmodel_shape)`` float32 live view of a per-world model field.

        In-place writes go straight to the simulator; call :meth:`recompute` after fields listed
        in :data:`SET_CONST_GROUPS`.

        Raises:
            KeyError: The field is not per-world (the message lists those that are).
        """
        if name not in self._fields:
            raise KeyError(
                f"model field {name!r} is not allocated per world; per-world fields: "
                f"{', '.join(self._fields)} (add it to batched_fields)"
            )
        return self._fields[name]

    def write_fields(
        self,
        fields: Mapping[str, torch.Tensor],
        env_ids: torch.Tensor | None = None,
        recompute: bool = True,
        mask: torch.Tensor | None = None,
    ) -> None:
        """Write per-world model fields, then recompute the derived constants they invalidate.

        With ``recompute``, ``mujoco_warp.set_const`` runs once, over *all* worlds, with the union
        of the groups of the written fields (:data:`SET_CONST_GROUPS`); it is skipped when no field
        needs it (actuator gains, limits, damping, friction, springs). It overwrites
        ``geom_aabb``/``geom_rbound`` of every world from ``geom_size`` when ``body_mass`` or
        ``geom_size`` is written, and recomputes ``body_subtreemass``, ``*_invweight0`` and
        ``actuator_acc0``.

        Args:
            fields: MuJoCo field name -> ``(k, *field_shape)`` values for the ``k`` worlds in
                ``env_ids`` (``(N, *field_shape)`` when ``env_ids`` is None), any float dtype.
            env_ids: ``(k,)`` int64 world indices, or None for all worlds.
            recompute: Run ``set_const`` (see above).
            mask: ``(N,)`` bool, instead of ``env_ids``: ``fields`` are full-batch and only the
                masked worlds change (``torch.where``, no host synchronization).

        Raises:
            KeyError: A field is not per-world.
            ValueError: A value has the wrong shape.
        """
        k = self.num_envs if env_ids is None else env_ids.shape[0]
        groups, views = 0, {}
        for name, value in fields.items():
            views[name] = dst = self.field_view(name)
            expected = (k, *dst.shape[1:])
            if tuple(value.shape) != expected:
                raise ValueError(
                    f"field {name!r}: expected shape {expected}, got {tuple(value.shape)}"
                )
            groups |= SET_CONST_GROUPS.get(name, 0)
        rows = None if env_ids is None else env_ids.to(self.device)
        write_model_fields(views, fields, rows=rows, mask=mask)
        if recompute and groups:
            self.recompute(groups)

    def recompute(self, groups: int = int(mjw.SetConstGroup.ALL)) -> None:
        """Run ``mujoco_warp.set_const`` over all worlds (a CUDA graph per ``groups`` on CUDA).

        Args:
            groups: ``mujoco_warp.SetConstGroup`` bitmask.
        """
        groups = int(groups)
        self._run(
            ("set_const", groups), lambda: mjw.set_const(self.model, self.data, groups=groups)
        )

    def read_field(self, name: str) -> torch.Tensor:
        """``(N, *field_shape)`` float32 copy of a model field (shared fields are expanded).

        Args:
            name: A per-world field or any batchable (``*``-leading) mujoco_warp Model field.

        Raises:
            KeyError: ``name`` is not a batchable mujoco_warp Model field.
        """
        if name in self._fields:
            return self._fields[name].clone()
        if name not in self._mjmodel_shape:
            raise KeyError(f"{name!r} is not a per-world-capable mujoco_warp Model field")
        shared = wp.to_torch(getattr(self.model, name))
        shape = self._mjmodel_shape[name]
        return shared.reshape(1, *shape).expand(self.num_envs, *shape).clone()


def _batchable_fields() -> tuple[str, ...]:
    """Names of the mujoco_warp Model array fields with a batchable (``*``) leading dimension."""
    return tuple(
        f.name
        for f in dataclasses.fields(_mjw_types.Model)
        if _mjw_warp_util.is_array_spec(f.type) and getattr(f.type, "shape", ())[:1] == ("*",)
    )


if TYPE_CHECKING:  # static conformance with the contract (mjlab ``interface.py`` pattern)
    _conforms: type[PhysicsBackend] = MujocoWarpBackend
