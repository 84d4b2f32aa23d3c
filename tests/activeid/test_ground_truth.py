"""Ground truth (Pinocchio) against MuJoCo, state conversions, and descriptions.

The oracle: a sample is written into a copy of the nominal ``MjModel`` (``write_model_fields`` +
``mj_setConst``), the robot is put at its nominal pose with the trunk at the origin, and
``mj_forward`` gives the total mass, whole-body COM, composite inertia and body frames that
Pinocchio must reproduce.
"""

from __future__ import annotations

import copy
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDictBase

from activeid.descriptions import (
    GENERAL_NORMALIZER,
    GENERAL_SLICES,
    JOINT_DESCRIPTION_DIM,
    JOINT_FIELDS,
    JOINT_NORMALIZER,
    JOINT_SLICES,
    Descriptions,
    StartHeight,
    describe,
)
from activeid.randomization import EmbodimentSample, EmbodimentSampler, write_model_fields
from activeid.robots import ROBOT_NAMES, get_robot
from activeid.robots.builder import FLOOR_NAME
from activeid.robots.model import RobotModel, load_robot_model

pin = pytest.importorskip("pinocchio")

from activeid.ground_truth import (  # noqa: E402
    GroundTruth,
    matrix_to_xyzw,
    mujoco_to_pinocchio_qpos,
    mujoco_to_pinocchio_qvel,
    quat_to_matrix,
)

pytestmark = pytest.mark.pin

NUM_SAMPLES = 8
REL_TOL = 1e-6


@pytest.fixture(scope="module", params=ROBOT_NAMES)
def robot(request: pytest.FixtureRequest) -> RobotModel:
    """The compiled nominal model of each registered robot."""
    return load_robot_model(get_robot(request.param))


@pytest.fixture(scope="module")
def samples(robot: RobotModel) -> EmbodimentSample:
    """Random embodiments of the robot."""
    return EmbodimentSampler(robot).sample(NUM_SAMPLES, torch.Generator().manual_seed(11))


@pytest.fixture(scope="module")
def ground_truth(robot: RobotModel) -> GroundTruth:
    """The robot's Pinocchio ground truth."""
    return GroundTruth(robot)


def _mujoco_at_nominal_pose(
    robot: RobotModel, sample: EmbodimentSample, row: int
) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """One embodiment applied to MuJoCo, at its nominal pose with the trunk at the origin."""
    m = copy.copy(robot.mjmodel)
    fields = sample.model_fields(robot)
    write_model_fields({k: getattr(m, k) for k in fields}, {k: v[row] for k, v in fields.items()})
    d = mujoco.MjData(m)
    mujoco.mj_setConst(m, d)
    d.qpos[:] = robot.nominal_qpos(0.0)
    d.qpos[robot.qpos_adr] = sample.nominal_position[row].numpy()
    mujoco.mj_forward(m, d)
    return m, d


def _crb_matrix(crb: np.ndarray) -> np.ndarray:
    """MuJoCo's ``cinert``/``crb`` (xx, yy, zz, xy, xz, yz, ...) -> the 3x3 rotational inertia."""
    return np.array([[crb[0], crb[3], crb[4]], [crb[3], crb[1], crb[5]], [crb[4], crb[5], crb[2]]])


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(np.asarray(a) - np.asarray(b)).max() / max(np.abs(b).max(), 1e-300))


def test_ground_truth_matches_mujoco_mass_com_inertia(
    robot: RobotModel, samples: EmbodimentSample, ground_truth: GroundTruth
) -> None:
    """Pinocchio's total mass, COM and composite inertia equal MuJoCo's to 1e-6 relative.

    MuJoCo's are ``body_subtreemass``, ``subtree_com`` and ``crb`` of the trunk.
    """
    _assert_totals_match_mujoco(robot, samples, ground_truth.compute(samples))


def _assert_totals_match_mujoco(
    robot: RobotModel, samples: EmbodimentSample, truth: TensorDictBase
) -> None:
    trunk = int(robot.body_ids[0])
    errors = np.zeros(3)
    for i in range(samples.batch_size[0]):
        m, d = _mujoco_at_nominal_pose(robot, samples, i)
        # crb of the trunk is the whole robot's inertia about the trunk's subtree COM.
        inertia = _crb_matrix(d.crb[trunk])
        errors = np.maximum(
            errors,
            [
                _rel(truth["total_mass"][i, 0].item(), m.body_subtreemass[trunk]),
                _rel(truth["com"][i].numpy(), d.subtree_com[trunk]),
                _rel(truth["inertia"][i].numpy(), inertia),
            ],
        )
    assert np.all(errors < REL_TOL), f"relative errors (mass, com, inertia): {errors}"


def test_ground_truth_body_placements_match_mujoco(
    robot: RobotModel, samples: EmbodimentSample, ground_truth: GroundTruth
) -> None:
    """Every body frame of the ground truth equals MuJoCo's ``xpos``/``xmat`` at the nominal pose.

    The trunk is at the origin, so the trunk frame is the world frame.
    """
    _assert_body_frames_match_mujoco(robot, samples, ground_truth.compute(samples))


def _assert_body_frames_match_mujoco(
    robot: RobotModel, samples: EmbodimentSample, truth: TensorDictBase
) -> None:
    for i in range(samples.batch_size[0]):
        _, d = _mujoco_at_nominal_pose(robot, samples, i)
        np.testing.assert_allclose(truth["body_pos"][i].numpy(), d.xpos[robot.body_ids], atol=1e-12)
        np.testing.assert_allclose(
            truth["body_rot"][i].numpy(), d.xmat[robot.body_ids].reshape(-1, 3, 3), atol=1e-12
        )


def test_ground_truth_nominal_matches_reference_totals(
    robot: RobotModel, ground_truth: GroundTruth
) -> None:
    """For the nominal robot the ground-truth total mass equals the measured one."""
    truth = ground_truth.compute(EmbodimentSampler(robot).nominal(1))
    assert truth["total_mass"].item() == pytest.approx(robot.spec.reference["total_mass"], rel=1e-9)


def test_pinocchio_state_conversion_matches_mujoco_com_velocity(
    robot: RobotModel, samples: EmbodimentSample, ground_truth: GroundTruth
) -> None:
    """Converted random free-base states give MuJoCo's COM position and velocity in Pinocchio.

    The state has a tilted trunk and random joints and velocities; Pinocchio's ``com``/``vcom``
    (world frame) must equal MuJoCo's ``subtree_com``/``subtree_linvel`` of the trunk, and the
    trunk's body-frame spatial velocity must equal MuJoCo's ``cvel`` rotated into the trunk.
    """
    rng = np.random.default_rng(5)
    trunk = int(robot.body_ids[0])
    for i in range(3):
        ground_truth.compute(samples[i : i + 1])  # leaves the Pinocchio model at embodiment i
        m, d = _mujoco_at_nominal_pose(robot, samples, i)
        quat = rng.normal(size=4)
        d.qpos[0:3] = rng.normal(size=3)
        d.qpos[3:7] = quat / np.linalg.norm(quat)
        d.qpos[robot.qpos_adr] += rng.uniform(-0.3, 0.3, robot.num_joints)
        d.qvel[:] = rng.normal(size=m.nv)
        mujoco.mj_forward(m, d)
        mujoco.mj_subtreeVel(m, d)
        q = mujoco_to_pinocchio_qpos(d.qpos)
        v = mujoco_to_pinocchio_qvel(d.qpos, d.qvel)
        assert np.linalg.norm(q[3:7]) == pytest.approx(1.0)
        data = ground_truth.model.createData()
        com = pin.centerOfMass(ground_truth.model, data, q, v)
        np.testing.assert_allclose(com, d.subtree_com[trunk], atol=1e-10)
        np.testing.assert_allclose(data.vcom[0], d.subtree_linvel[trunk], atol=1e-10)
        # The trunk's spatial velocity in its own frame is MuJoCo's cvel rotated into the body
        # frame (cvel is (angular, linear) at the subtree COM of the world, in world axes).
        pin.forwardKinematics(ground_truth.model, data, q, v)
        body_vel = data.v[1]
        rot = d.xmat[trunk].reshape(3, 3)
        np.testing.assert_allclose(body_vel.angular, rot.T @ d.cvel[trunk, :3], atol=1e-10)
        lin_world = d.cvel[trunk, 3:] + np.cross(
            d.cvel[trunk, :3], d.xpos[trunk] - d.subtree_com[0]
        )
        np.testing.assert_allclose(body_vel.linear, rot.T @ lin_world, atol=1e-10)


_WELDED_MJCF = """<mujoco model="welded">
  <compiler angle="radian"/>
  <worldbody>
    <body name="torso" pos="0 0 0.3">
      <freejoint name="root"/>
      <geom name="torso_geom" type="box" size="0.1 0.12 0.03" mass="2"/>
      <body name="sensor_mount" pos="0.05 0 0.04" quat="0.9239 0 0.3827 0">
        <geom name="mount_geom" type="box" size="0.02 0.03 0.01" pos="0.01 0 0" mass="0.2"/>
        <geom name="mount_lens" type="ellipsoid" size="0.02 0.01 0.015" pos="0 0 0.01"
              quat="0.9659 0 0 0.2588" mass="0.05"/>
      </body>
      <body name="left_leg" pos="0 0.1 0">
        <joint name="left_hip" axis="0 1 0" range="-1 1"/>
        <geom name="left_thigh" type="capsule" fromto="0 0 0 0 0 -0.15" size="0.02" mass="0.3"/>
        <body name="left_shin" pos="0 0 -0.15" quat="0.9659 0.2588 0 0">
          <geom name="left_shin_geom" type="capsule" fromto="0 0 0 0 0 -0.1" size="0.015"
                mass="0.1"/>
          <body name="left_lower" pos="0 0 -0.1">
            <joint name="left_knee" axis="1 0 0" pos="0 0 0.01" range="-1 1"/>
            <geom name="left_foot" type="sphere" pos="0 0.01 -0.05" size="0.02" mass="0.05"/>
          </body>
        </body>
      </body>
      <body name="right_leg" pos="0 -0.1 0">
        <joint name="right_hip" axis="0 1 0" range="-1 1"/>
        <geom name="right_thigh" type="capsule" fromto="0 0 0 0 0 -0.2" size="0.02" mass="0.3"/>
        <geom name="right_motor" type="cylinder" size="0.03 0.015" quat="0.7071 0.7071 0 0"
              mass="0.1"/>
        <geom name="right_foot" type="sphere" pos="0 0 -0.2" size="0.025" mass="0.05"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="left_hip" joint="left_hip" ctrlrange="-5 5" ctrllimited="true"/>
    <motor name="left_knee" joint="left_knee" ctrlrange="-5 5" ctrllimited="true"/>
    <motor name="right_hip" joint="right_hip" ctrlrange="-5 5" ctrllimited="true"/>
  </actuator>
</mujoco>
"""


@pytest.mark.parametrize("ref", [0.0, 0.4], ids=["no_ref", "hinge_ref"])
def test_ground_truth_with_welded_bodies_matches_mujoco(tmp_path: Path, ref: float) -> None:
    """An MJCF robot with joint-less (welded) bodies, on the trunk and between two hinges, and
    colliders of all five primitive types: its total mass, COM, composite inertia, body frames
    and descriptions (anchors, axes, COMs, geometric bounds) still equal MuJoCo's; also with a
    hinge whose ``ref`` (its position in the file's pose) is not 0."""
    path = tmp_path / "welded.xml"
    path.write_text(
        _WELDED_MJCF.replace(
            '<joint name="left_knee" axis="1 0 0"',
            f'<joint name="left_knee" ref="{ref}" axis="1 0 0"',
        )
    )
    robot = load_robot_model(
        get_robot(str(path), foot_geoms=("left_foot", "right_foot"), max_torque=5.0)
    )
    ground_truth = GroundTruth(robot)
    assert len(ground_truth.welded_bodies) == 2
    samples = EmbodimentSampler(robot).sample(NUM_SAMPLES, torch.Generator().manual_seed(3))
    truth = ground_truth.compute(samples)
    _assert_totals_match_mujoco(robot, samples, truth)
    _assert_body_frames_match_mujoco(robot, samples, truth)
    kinds = set(robot.nominal["geom_type"][torch.as_tensor(robot.geom_is_collider)].tolist())
    primitives = ("SPHERE", "CAPSULE", "ELLIPSOID", "CYLINDER", "BOX")
    assert kinds == {int(getattr(mujoco.mjtGeom, f"mjGEOM_{t}")) for t in primitives}
    _assert_descriptions_match_mujoco(robot, samples, describe(robot, samples, truth))


def test_quat_to_matrix_matches_mujoco() -> None:
    """quat_to_matrix (w x y z) agrees with ``mju_quat2Mat`` for random unit quaternions, on
    arrays and (batched) on tensors."""
    rng = np.random.default_rng(0)
    quats = rng.normal(size=(10, 4))
    quats /= np.linalg.norm(quats, axis=-1, keepdims=True)
    batch = quat_to_matrix(torch.from_numpy(quats))
    assert isinstance(batch, torch.Tensor) and batch.dtype == torch.float64
    for q, from_tensor in zip(quats, batch, strict=True):
        expected = np.zeros(9)
        mujoco.mju_quat2Mat(expected, q)
        np.testing.assert_allclose(quat_to_matrix(q), expected.reshape(3, 3), atol=1e-15)
        np.testing.assert_allclose(from_tensor.numpy(), expected.reshape(3, 3), atol=1e-15)


def test_matrix_to_xyzw_matches_mujoco_for_every_pivot() -> None:
    """matrix_to_xyzw gives MuJoCo's ``mju_mat2Quat`` (reordered to x y z w, up to sign) for
    random rotations and for half turns about each axis and the diagonal, where each of the
    four pivots is the only well-conditioned one."""
    rng = np.random.default_rng(0)
    quats = list(rng.normal(size=(64, 4)))
    quats += [np.array(q, dtype=float) for q in np.eye(4)] + [np.array([0.0, 1, 1, 1])]
    quats = [q / np.linalg.norm(q) for q in quats]
    rot = np.stack([quat_to_matrix(q) for q in quats])
    got = matrix_to_xyzw(torch.from_numpy(rot)).numpy()
    for q_wxyz, r, q in zip(quats, rot, got, strict=True):
        expected = np.zeros(4)
        mujoco.mju_mat2Quat(expected, r.reshape(9))
        expected = expected[[1, 2, 3, 0]] * np.sign(np.dot(expected, q_wxyz))
        np.testing.assert_allclose(q * np.sign(np.dot(q, expected)), expected, atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(q), 1.0, atol=1e-14)


# --- descriptions ---------------------------------------------------------------------------------


def _support_half_extents(m: mujoco.MjModel, d: mujoco.MjData, g: int) -> np.ndarray:
    """Exact half extents along the world axes of primitive geom ``g`` (MuJoCo's pose)."""
    rot, size, t = d.geom_xmat[g].reshape(3, 3), m.geom_size[g], m.geom_type[g]
    axis = rot[:, 2]
    if t == mujoco.mjtGeom.mjGEOM_SPHERE:
        return np.full(3, size[0])
    if t == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return np.abs(axis) * size[1] + size[0]
    if t == mujoco.mjtGeom.mjGEOM_CYLINDER:
        return np.abs(axis) * size[1] + size[0] * np.sqrt(np.clip(1 - axis**2, 0, None))
    if t == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        return np.sqrt((rot**2) @ size**2)
    return np.abs(rot) @ size


def test_describe_nominal_consistent_with_reference(
    robot: RobotModel, ground_truth: GroundTruth
) -> None:
    """The nominal description matches the measured standing height, mass and gains.

    The spawn height equals the reference standing height (abs 0.02 m, the same geometric
    quantity) and the bounding box reaches down to it.
    """
    sample = EmbodimentSampler(robot).nominal(1)
    desc = describe(robot, sample, ground_truth.compute(sample))
    standing = robot.spec.reference["standing_base_height"]
    assert desc.spawn_height.item() == pytest.approx(standing, abs=0.02)
    assert desc.bbox_min[0, 2].item() == pytest.approx(-desc.spawn_height.item())
    general = desc.general[0]
    dims = general[GENERAL_SLICES["dimensions"]]
    assert bool((dims > 0).all()) and dims[2].item() >= standing
    assert general[GENERAL_SLICES["total_mass"]].item() == pytest.approx(
        robot.spec.reference["total_mass"]
    )
    assert general[GENERAL_SLICES["kp"]].item() == robot.spec.kp
    assert general[GENERAL_SLICES["kd"]].item() == robot.spec.kd
    assert general[GENERAL_SLICES["trunk_mass"]].item() == robot.nominal["body_mass"][0].item()
    assert desc.joint.shape == (1, robot.num_joints, JOINT_DESCRIPTION_DIM)
    torch.testing.assert_close(
        desc.joint[0, :, JOINT_SLICES["nominal_position"]][:, 0], robot.nominal["home"]
    )


def test_describe_matches_mujoco_geometry(
    robot: RobotModel, samples: EmbodimentSample, ground_truth: GroundTruth
) -> None:
    """Random embodiments' descriptions equal MuJoCo's anchors, axes, COMs and geometric bounds.

    Joint anchors, unit axes and link COMs equal ``xanchor``, ``xaxis`` and ``xipos``; spawn height
    and dimensions equal the exact bounds of the collision geoms and joint anchors.
    """
    _assert_descriptions_match_mujoco(
        robot, samples, describe(robot, samples, ground_truth.compute(samples))
    )


def _assert_start_height_matches_mujoco(
    robot: RobotModel, samples: EmbodimentSample, ground_truth: GroundTruth, amplitude: float
) -> list[int]:
    """StartHeight of the nominal pose is the described spawn height; of joints moved by up to
    ``amplitude`` rad from it, the height at which MuJoCo puts the nearest collision geom on the
    floor. Returns each sample's nearest geom (MuJoCo id) at its start pose."""
    from activeid.pool import embodiment_targets

    e = embodiment_targets(robot, samples, ground_truth, start_geometry=True)
    height = StartHeight(robot)
    n, nj = samples.nominal_position.shape
    torch.testing.assert_close(height(e, torch.zeros(n, nj)), e["spawn_height"], rtol=0, atol=1e-12)
    delta = amplitude * (2 * torch.rand(n, nj, generator=torch.Generator().manual_seed(2)) - 1)
    start = height(e, delta)
    colliders = robot.geom_ids[robot.geom_is_collider].tolist()
    nearest = []
    for i in range(n):
        m, d = _mujoco_at_nominal_pose(robot, samples, i)
        d.qpos[2] = float(start[i])
        d.qpos[robot.qpos_adr] += delta[i].numpy()
        mujoco.mj_forward(m, d)
        floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, FLOOR_NAME)
        gaps = [mujoco.mj_geomDistance(m, d, floor, g, 1.0, None) for g in colliders]
        assert abs(min(gaps)) < 1e-9, (i, min(gaps))
        nearest.append(colliders[int(np.argmin(gaps))])
    return nearest


def test_start_height_is_the_start_poses_spawn_height(
    robot: RobotModel, samples: EmbodimentSample, ground_truth: GroundTruth
) -> None:
    """StartHeight agrees with MuJoCo for each robot's start poses up to 0.3 rad from the nominal
    pose (see :func:`_assert_start_height_matches_mujoco`)."""
    _assert_start_height_matches_mujoco(robot, samples, ground_truth, 0.3)


def test_start_height_with_welded_bodies_and_a_low_trunk_geom_matches_mujoco(
    tmp_path: Path,
) -> None:
    """StartHeight agrees with MuJoCo for the welded-bodies robot (joint-less bodies on the trunk
    and between hinges, a hinge with a ``ref``) with a belly sphere on the trunk just above the
    feet: for some start poses the legs swing up and the trunk's geom is the nearest one, which
    moves with the trunk, not with any joint."""
    belly = '<geom name="belly" type="sphere" pos="0 0 -0.27" size="0.02" mass="0.1"/>'
    path = tmp_path / "belly.xml"
    path.write_text(
        _WELDED_MJCF.replace(
            '<joint name="left_knee" axis="1 0 0"',
            '<joint name="left_knee" ref="0.4" axis="1 0 0"',
        ).replace('<freejoint name="root"/>', f'<freejoint name="root"/>\n      {belly}')
    )
    robot = load_robot_model(
        get_robot(str(path), foot_geoms=("left_foot", "right_foot"), max_torque=5.0)
    )
    samples = EmbodimentSampler(robot).sample(NUM_SAMPLES, torch.Generator().manual_seed(3))
    nearest = _assert_start_height_matches_mujoco(robot, samples, GroundTruth(robot), 1.0)
    belly_id = mujoco.mj_name2id(robot.mjmodel, mujoco.mjtObj.mjOBJ_GEOM, "belly")
    assert belly_id in nearest and len(set(nearest)) > 1, nearest


def _child_joint_counts(m: mujoco.MjModel, joint_ids: np.ndarray) -> np.ndarray:
    """Per joint of ``joint_ids``, from the MjModel's tree alone: how many hinge joints have the
    joint's body as their nearest hinge-jointed ancestor body (reached up through joint-less,
    welded bodies; the trunk's free joint is no hinge)."""
    hinges = [k for k in range(m.njnt) if m.jnt_type[k] == mujoco.mjtJoint.mjJNT_HINGE]
    hinge_bodies = {int(m.jnt_bodyid[k]) for k in hinges}

    def jointed_ancestor(body: int) -> int:
        parent = int(m.body_parentid[body])
        while parent != 0 and parent not in hinge_bodies:
            parent = int(m.body_parentid[parent])
        return parent

    owners = [jointed_ancestor(int(m.jnt_bodyid[k])) for k in hinges]
    return np.array([owners.count(int(m.jnt_bodyid[j])) for j in joint_ids], dtype=np.float64)


def _assert_descriptions_match_mujoco(
    robot: RobotModel, samples: EmbodimentSample, desc: Descriptions
) -> None:
    """Every sample's joint and general descriptions equal what MuJoCo computes for it: anchors,
    axes, COMs, masses, inertias, joint parameters, child-joint counts (from the model's tree),
    trunk fields, spawn height and dimensions."""
    colliders = robot.geom_ids[robot.geom_is_collider]
    children = _child_joint_counts(robot.mjmodel, robot.joint_ids)
    assert children.any() and not children.all()  # some joints have children, leaves have none
    for i in range(samples.batch_size[0]):
        m, d = _mujoco_at_nominal_pose(robot, samples, i)
        joint = desc.joint[i].numpy()
        axis = joint[:, JOINT_SLICES["axis"]]
        np.testing.assert_allclose(np.linalg.norm(axis, axis=-1), 1.0, atol=1e-12)
        np.testing.assert_allclose(
            joint[:, JOINT_SLICES["position"]], d.xanchor[robot.joint_ids], atol=1e-12
        )
        np.testing.assert_allclose(axis, d.xaxis[robot.joint_ids], atol=1e-12)
        link = robot.body_ids[robot.joint_body]
        np.testing.assert_allclose(joint[:, JOINT_SLICES["com"]], d.xipos[link], atol=1e-12)
        np.testing.assert_allclose(
            joint[:, JOINT_SLICES["mass"]][:, 0], m.body_mass[link], rtol=1e-15
        )
        # The per-joint parameters are the ones the simulator runs with (on the joint's own link
        # and dof), and the trunk's the trunk body's.
        dof, jid = robot.dof_adr, robot.joint_ids
        for name, value in (
            ("inertia", m.body_inertia[link]),
            ("damping", m.dof_damping[dof]),
            ("rotor_inertia", m.dof_armature[dof]),
            ("stiction", m.dof_frictionloss[dof]),
            ("stiffness", m.jnt_stiffness[jid]),
            ("range", m.jnt_range[jid]),
            ("num_children", children),
        ):
            np.testing.assert_allclose(
                joint[:, JOINT_SLICES[name]].reshape(value.shape), value, rtol=1e-12, err_msg=name
            )
        trunk = robot.body_ids[0]
        general = desc.general[i].numpy()
        for name, value in (
            ("trunk_mass", m.body_mass[trunk : trunk + 1]),
            ("trunk_inertia", m.body_inertia[trunk]),
            ("trunk_com", m.body_ipos[trunk]),
        ):
            np.testing.assert_allclose(
                general[GENERAL_SLICES[name]], value, rtol=1e-12, err_msg=name
            )
        ext = np.stack([_support_half_extents(m, d, g) for g in colliders])
        lo = np.vstack([d.geom_xpos[colliders] - ext, d.xanchor[robot.joint_ids]]).min(0)
        hi = np.vstack([d.geom_xpos[colliders] + ext, d.xanchor[robot.joint_ids]]).max(0)
        assert desc.spawn_height[i].item() == pytest.approx(
            -(d.geom_xpos[colliders, 2] - ext[:, 2]).min(), abs=1e-12
        )
        np.testing.assert_allclose(
            desc.general[i, GENERAL_SLICES["dimensions"]].numpy(), hi - lo, atol=1e-12
        )
        np.testing.assert_allclose(desc.bbox_min[i].numpy(), lo, atol=1e-12)


def test_every_normalized_field_uses_its_scale() -> None:
    """Over the four robots' default randomization, every description field reaches |z| >= 0.4
    (a field whose scale is far too wide would barely count in the identification MSE) and none
    exceeds 5."""
    reach: dict[str, float] = {}
    for name in ROBOT_NAMES:
        robot = load_robot_model(get_robot(name))
        sample = EmbodimentSampler(robot).sample(256, torch.Generator().manual_seed(0))
        desc = describe(robot, sample, GroundTruth(robot).compute(sample))
        for normalizer, values, slices in (
            (JOINT_NORMALIZER, desc.joint, JOINT_SLICES),
            (GENERAL_NORMALIZER, desc.general, GENERAL_SLICES),
        ):
            z = normalizer.normalize(values).abs()
            z = z.flatten(0, -2).amax(0)  # per column
            for field, columns in slices.items():
                reach[field] = max(reach.get(field, 0.0), float(z[columns].min()))
    low = {field: round(value, 2) for field, value in reach.items() if not 0.4 <= value < 5}
    assert not low, low


def test_normalizer_round_trip(
    robot: RobotModel, samples: EmbodimentSample, ground_truth: GroundTruth
) -> None:
    """JOINT/GENERAL normalizers invert each other on physical and on normalized values.

    The log10 columns (link masses and inertias) included.
    """
    desc = describe(robot, samples, ground_truth.compute(samples))
    for normalizer, physical in (
        (JOINT_NORMALIZER, desc.joint),
        (GENERAL_NORMALIZER, desc.general),
    ):
        torch.testing.assert_close(
            normalizer.denormalize(normalizer.normalize(physical)), physical, rtol=1e-12, atol=1e-12
        )
        z = (
            torch.rand(
                physical.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64
            )
            * 4
            - 2
        )
        torch.testing.assert_close(
            normalizer.normalize(normalizer.denormalize(z)), z, rtol=1e-12, atol=1e-12
        )
    log_columns = [name for name, *_, unit in JOINT_FIELDS if unit.startswith("log10")]
    assert log_columns == ["mass", "inertia"]
    # Normalized values of the default randomization stay roughly within [-1, 1] (a few fields
    # reach a little beyond by design).
    assert JOINT_NORMALIZER.normalize(desc.joint).abs().max() < 5
    assert GENERAL_NORMALIZER.normalize(desc.general).abs().max() < 5
