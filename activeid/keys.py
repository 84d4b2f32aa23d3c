"""The TensorDict key contract shared by envs, modules, losses and recipes.

Every key that crosses a layer boundary is defined here once, with its shape. Modules and losses
take keys as configuration (``set_keys``) and default to these.

Symbols used in the shapes:

* ``N``: number of environments (the env's batch size).
* ``T``: time steps (rollouts and sequences, ``(N, T, ...)``).
* ``J``: the largest joint count over the robots of an env (joint-wise tensors are zero-padded to
  ``J`` and come with :data:`JOINT_MASK`).
* ``Dj``: joint description width (:data:`activeid.descriptions.JOINT_DESCRIPTION_DIM`).
* ``Dg``: general description width (:data:`activeid.descriptions.GENERAL_DESCRIPTION_DIM`).
* ``Sj``: joint state width (:data:`JOINT_STATE_DIM`).
* ``So``: general proprioception width (:data:`GENERAL_STATE_DIM`).

The entries that only change when an episode starts and are the same at every step of it
(:data:`JOINT_MASK`, the nominal descriptions, :data:`ROBOT_ID`: ``LeggedEnv.constant_keys``)
are handed out as the env's own buffers, not copies, so that a rollout can store them once.
Treat them as read-only: writing into them in place changes the env (clone before editing).
"""

from __future__ import annotations

OBS = "obs"
JOINT_STATE = (OBS, "joint_state")
"""``(N, J, Sj)`` float: per joint ``[q - q_nom, qd, previous action, applied torque]``, scaled
(see :mod:`activeid.envs.observations`; ``q_nom`` is the robot's nominal joint position, not the
sampled embodiment's); zero at padded joints."""
GENERAL_STATE = (OBS, "general_state")
"""``(N, So)`` float: trunk angular velocity (trunk frame) and projected gravity, scaled."""
JOINT_MASK = (OBS, "joint_mask")
"""``(N, J)`` bool: True where the joint exists for the env's robot."""
NOMINAL_JOINT_DESCRIPTION = (OBS, "joint_description")
"""``(N, J, Dj)`` float: normalized description of the *nominal* robot (policy and critic input)."""
NOMINAL_GENERAL_DESCRIPTION = (OBS, "general_description")
"""``(N, Dg)`` float: normalized general description of the *nominal* robot."""

TARGET = "target"
TRUE_JOINT_DESCRIPTION = (TARGET, "joint")
"""``(N, J, Dj)`` float: normalized description of the *true* (sampled) embodiment: identification
target, never a policy input."""
TRUE_GENERAL_DESCRIPTION = (TARGET, "general")
"""``(N, Dg)`` float: normalized general description of the true embodiment."""
TRUE_JOINT_PHYSICAL = (TARGET, "joint_physical")
"""``(N, J, Dj)`` float: the true joint description in physical (SI) units."""
TRUE_GENERAL_PHYSICAL = (TARGET, "general_physical")
"""``(N, Dg)`` float: the true general description in physical (SI) units."""

GROUND_TRUTH = "ground_truth"
GT_TOTAL_MASS = (GROUND_TRUTH, "total_mass")
"""``(N, 1)`` float: total mass (kg), computed by Pinocchio."""
GT_COM = (GROUND_TRUTH, "com")
"""``(N, 3)`` float: whole-body COM in the trunk frame at the nominal pose (m), Pinocchio."""
GT_INERTIA = (GROUND_TRUTH, "inertia")
"""``(N, 3, 3)`` float: composite inertia about the COM, trunk axes, nominal pose (kg m^2)."""

ROBOT_ID = "robot_id"
"""``(N,)`` int64: index of the env's robot in the env's robot list."""
ACTION = "action"
"""``(N, J)`` float in [-1, 1]: normalized joint targets; padded joints are ignored, values outside
[-1, 1] clipped, and non-finite values (NaN, inf) replaced by 0, so that a diverged policy cannot
make the simulation diverge (the recipe counts them: metric ``nonfinite_actions``)."""
REWARD = "reward"
"""``(N, 1)`` float: the env's own reward (0 or an alive term; r_id is computed outside)."""
DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"
IS_INIT = "is_init"
"""``(N, 1)`` bool: True on the first step of an episode (TorchRL ``InitTracker``)."""
STEP_COUNT = "step_count"
"""``(N, 1)`` int64: control steps since the episode started. TorchRL's ``StepCounter``, if
appended, counts under the same key (the same values: it resets where the env does), and its
``max_steps`` can truncate episodes earlier than the env's own length."""

INFO = "info"
NAN_RESETS = (INFO, "nan_resets")
"""``(N, 1)`` int64: 1 where the env's state became non-finite or exploded this step. The env is
then terminated (its observation is sanitized: finite, clipped) and the next reset re-samples it."""
OVERFLOW_RESETS = (INFO, "overflow_resets")
"""``(N, 1)`` int64: 1 where the simulator's contact or constraint buffers overflowed this step
(terminated and reset like :data:`NAN_RESETS`)."""

IDENTIFIER = "identifier"
PRED_JOINT = (IDENTIFIER, "joint")
"""``(N, [T,] J, Dj)`` float: the identifier's normalized per-joint prediction."""
PRED_GENERAL = (IDENTIFIER, "general")
"""``(N, [T,] Dg)`` float: the identifier's normalized general prediction."""
IDENTIFIER_HIDDEN = (IDENTIFIER, "hidden")
"""``(N, L, H)`` float: the identifier GRU's recurrent state (TorchRL ``GRUModule`` layout)."""
ID_REWARD = "reward_id"
"""``(N, [T,] 1)`` float: identification reward r_id."""

JOINT_STATE_DIM = 4
GENERAL_STATE_DIM = 6
