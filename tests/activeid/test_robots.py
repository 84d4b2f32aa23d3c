"""Registry-wide robot tests, and user MJCF files that load or fail clearly.

Every registered robot's built model matches its measured facts and stands under its nominal PD.
The facts come from ``spec.reference`` (carried by the project's definitions), never from
``../shared``, so that the package stays self-contained.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from pathlib import Path

import mujoco
import numpy as np
import pytest

from activeid.robots import ROBOT_NAMES, get_robot
from activeid.robots.builder import CONTROL_DT, PHYSICS_DT, SUBSTEPS, RobotModelError
from activeid.robots.model import RobotModel, load_robot_model

STAND_SECONDS = 2.0


@pytest.fixture(scope="module", params=ROBOT_NAMES)
def robot(request: pytest.FixtureRequest) -> RobotModel:
    """The compiled nominal model of each registered robot."""
    return load_robot_model(get_robot(request.param))


def _trunk_id(robot: RobotModel) -> int:
    return int(robot.body_ids[0])


def test_robot_total_mass_matches_reference(robot: RobotModel) -> None:
    """The compiled robot's total mass equals the measured total mass (rel 1e-9)."""
    ref = robot.spec.reference["total_mass"]
    mass = robot.mjmodel.body_subtreemass[_trunk_id(robot)]
    assert mass == pytest.approx(ref, rel=1e-9)
    assert robot.nominal["body_mass"].sum().item() == pytest.approx(ref, rel=1e-9)


def test_robot_dof_count_matches_reference(robot: RobotModel) -> None:
    """The model has nq = 7 + J, nv = 6 + J and nu = J for the reference J joints."""
    m, nj = robot.mjmodel, robot.spec.reference["num_joints"]
    assert (m.nq, m.nv, m.nu) == (7 + nj, 6 + nj, nj)
    assert robot.num_joints == nj == len(robot.joint_names)


def test_robot_joint_ranges_equal_definition(robot: RobotModel) -> None:
    """Every hinge's compiled range equals the definition's, clipped to [-pi, pi] by the builder.

    The clip is the builder's documented choice (the domain of the randomization and the
    descriptions); it only touches ranges wider than a turn, e.g. ANYmal C's +-3 pi and Go2's
    3.49 rad thigh limit.
    """
    definition = robot.spec.definition
    expected = {b["joint"]["name"]: b["joint"]["range"] for b in definition["bodies"] if b["joint"]}
    assert set(expected) == set(robot.joint_names)
    for k, name in enumerate(robot.joint_names):
        clipped = np.clip(expected[name], -np.pi, np.pi)
        np.testing.assert_array_equal(robot.mjmodel.jnt_range[robot.joint_ids[k]], clipped)
        assert robot.mjmodel.jnt_limited[robot.joint_ids[k]]


def test_robot_home_pose_within_limits(robot: RobotModel) -> None:
    """The home pose lies within the joint ranges."""
    home = robot.nominal["home"].numpy()
    rng = robot.nominal["jnt_range"].numpy()
    assert np.all(home >= rng[:, 0]) and np.all(home <= rng[:, 1])


def test_robot_home_com_matches_reference(robot: RobotModel) -> None:
    """At the reference home pose the trunk's subtree COM equals the measured one (1e-6 m)."""
    spec, m = robot.spec, robot.mjmodel
    ref = spec.reference
    d = mujoco.MjData(m)
    d.qpos[0:3] = ref["home_base_pos"]
    d.qpos[3:7] = ref["home_base_quat"]
    for k, name in enumerate(robot.joint_names):
        d.qpos[robot.qpos_adr[k]] = spec.home[name]
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(
        d.subtree_com[_trunk_id(robot)], ref["home_com_world"], rtol=0, atol=1e-6
    )


def test_robot_stands_under_nominal_pd(robot: RobotModel) -> None:
    """Under nominal PD at the home pose the robot stands for 2 s without falling.

    It is dropped 1 cm above its standing height with ctrl = home; the trunk must stay above the
    termination height and below the termination tilt.
    """
    spec, m = robot.spec, robot.mjmodel
    assert m.opt.timestep == PHYSICS_DT and CONTROL_DT == pytest.approx(SUBSTEPS * PHYSICS_DT)
    standing = spec.reference["standing_base_height"]
    d = mujoco.MjData(m)
    d.qpos[:] = robot.nominal_qpos(standing + 0.01)
    d.ctrl[:] = robot.nominal["home"].numpy()  # PD position servos: ctrl is the joint target
    trunk = _trunk_id(robot)
    min_height, max_tilt = np.inf, 0.0
    for _ in range(round(STAND_SECONDS / CONTROL_DT)):
        for _ in range(SUBSTEPS):
            mujoco.mj_step(m, d)
        min_height = min(min_height, d.xpos[trunk, 2])
        max_tilt = max(max_tilt, float(np.arccos(np.clip(d.xmat[trunk, 8], -1.0, 1.0))))
    assert np.all(np.isfinite(d.qpos))
    assert min_height > spec.min_height_fraction * standing, f"{spec.name} fell: {min_height:.3f} m"
    assert max_tilt < spec.max_tilt, f"{spec.name} tilted {max_tilt:.2f} rad"


def test_get_robot_unknown_name_lists_known() -> None:
    """An unknown robot name raises KeyError naming every registered robot."""
    with pytest.raises(KeyError) as err:
        get_robot("nope")
    for name in ROBOT_NAMES:
        assert name in str(err.value)


# --- user MJCF robots ---------------------------------------------------------------------------

_LEG = """
      <body name="{side}_leg" pos="0 {y} 0">
        <joint name="{side}_hip" type="{jtype}" axis="0 1 0" range="{lo} 1"/>
        <geom name="{side}_thigh" type="capsule" fromto="0 0 0 0 0 -0.15" size="0.02" mass="0.3"/>
        <geom name="{side}_foot" type="sphere" pos="0 0 -0.15" size="0.025" mass="0.05"/>
      </body>"""


def _mjcf(
    *,
    free: bool = True,
    jtype: str = "hinge",
    forcerange: bool = True,
) -> str:
    """A two-legged test robot; the flags make it unsuitable in one way each."""
    lo = -1 if jtype == "hinge" else 0  # a ball joint's range is (0, max angle)
    legs = "".join(
        _LEG.format(side=s, y=y, jtype=jtype, lo=lo) for s, y in (("left", 0.1), ("right", -0.1))
    )
    fr = ' forcelimited="true" forcerange="-5 5"' if forcerange else ""
    actuators = (
        ""
        if jtype != "hinge"
        else (
            "<actuator>"
            f'<position name="left" joint="left_hip" kp="10"{fr}/>'
            f'<position name="right" joint="right_hip" kp="10"{fr}/>'
            "</actuator>"
        )
    )
    return f"""<mujoco model="biped">
  <compiler angle="radian"/>
  <worldbody>
    <body name="torso" pos="0 0 0.2">
      {'<freejoint name="root"/>' if free else ""}
      <geom name="torso_geom" type="box" size="0.1 0.12 0.03" mass="2"/>{legs}
    </body>
  </worldbody>
  {actuators}
</mujoco>
"""


def _write(tmp_path: Path, text: str, name: str = "robot.xml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_mjcf_robot_valid_file_builds(tmp_path: Path) -> None:
    """A free-base MJCF with hinge legs and force-limited actuators loads and builds."""
    path = _write(tmp_path, _mjcf())
    spec = get_robot(str(path), foot_geoms=("left_foot", "right_foot"))
    assert spec.trunk == "torso"
    assert spec.max_torque == {"left_hip": 5.0, "right_hip": 5.0}
    robot = load_robot_model(spec)
    m = robot.mjmodel
    assert (m.nq, m.nv, m.nu) == (9, 8, 2)
    assert robot.joint_names == ("left_hip", "right_hip")
    assert len(robot.foot_geoms) == 2
    np.testing.assert_allclose(m.actuator_forcerange, [[-5, 5], [-5, 5]])
    d = mujoco.MjData(m)
    mujoco.mj_step(m, d)
    assert np.all(np.isfinite(d.qpos))


def test_mjcf_robot_scenery_is_replaced_by_the_project_floor(tmp_path: Path) -> None:
    """A robot file with its own scene (a floor plane named like the project's, a light) loads:
    the file's ground and lights give way to the project's one floor and light; other world
    geoms (a wall, which a tendon might wrap around) stay."""
    scene = (
        '<geom name="floor" type="plane" size="5 5 0.1"/><light pos="0 0 4"/>'
        '<geom name="wall" type="box" pos="3 0 0.5" size="0.1 2 0.5"/>'
    )
    path = _write(tmp_path, _mjcf().replace("<worldbody>", "<worldbody>" + scene))
    m = load_robot_model(get_robot(str(path), foot_geoms=("left_foot", "right_foot"))).mjmodel
    world = [g for g in range(m.ngeom) if m.geom_bodyid[g] == 0]
    names = sorted(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in world)
    assert names == ["floor", "wall"]
    floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    assert m.geom_type[floor] == mujoco.mjtGeom.mjGEOM_PLANE and m.nlight == 1


def test_make_env_takes_one_robot_or_robot_specs(tmp_path: Path) -> None:
    """make_env takes one robot as it is (a name, not its letters) and MJCF robots as the
    RobotSpec of get_robot with their options; the recipe passes its mjcf.<name> options."""
    from omegaconf import OmegaConf

    from activeid.config import ConfigError, load_cfg, saved_cfg
    from activeid.factory import make_env
    from activeid.training import make_env_from_cfg

    assert make_env(robots="go2", num_envs=1).robot_names == ("go2",)
    path = _write(tmp_path, _mjcf(), "biped.xml")
    spec = get_robot(str(path), foot_geoms=("left_foot", "right_foot"))
    env = make_env(robots=["go2", spec], num_envs=2)
    assert env.robot_names == ("go2", "biped")
    assert len(env.blocks[1].model.foot_geoms) == 2
    config = Path(__file__).parents[2] / "recipes" / "configs" / "ppo_active_id.yaml"
    items = [f"robots=[go2,{path}]", "env.num_envs=2", "loss.num_minibatches=2"]
    cfg = load_cfg(config, [*items, "mjcf.biped.foot_geoms=[left_foot,right_foot]"])
    assert len(make_env_from_cfg(cfg).blocks[1].model.foot_geoms) == 2
    assert len(make_env_from_cfg(load_cfg(config, items)).blocks[1].model.foot_geoms) == 0
    # A checkpoint's configuration keeps them (resume, evaluate.py).
    saved = saved_cfg(OmegaConf.to_container(cfg, resolve=True))
    assert list(saved.mjcf.biped.foot_geoms) == ["left_foot", "right_foot"]
    with pytest.raises(ConfigError, match="no MJCF file bipd.xml"):
        load_cfg(config, [*items, "mjcf.bipd.kp=20"])
    with pytest.raises(ConfigError, match="trunk"):
        load_cfg(config, [*items, "mjcf.biped.trnk=torso"])


def test_mjcf_robot_missing_file_raises(tmp_path: Path) -> None:
    """A path that does not exist gives RobotModelError saying the file was not found."""
    with pytest.raises(RobotModelError, match="not found"):
        get_robot(str(tmp_path / "missing.xml"))


def test_mjcf_robot_xml_syntax_error_raises(tmp_path: Path) -> None:
    """Malformed XML gives RobotModelError saying the file could not be loaded."""
    path = _write(tmp_path, _mjcf().replace("</worldbody>", "</worldbdy>"))
    with pytest.raises(RobotModelError, match="could not load"):
        get_robot(str(path))


def test_mjcf_robot_without_free_joint_raises(tmp_path: Path) -> None:
    """A fixed-base model gives RobotModelError about the free joint."""
    path = _write(tmp_path, _mjcf(free=False))
    with pytest.raises(RobotModelError, match="free joint"):
        get_robot(str(path))


_TETRAHEDRON = '<asset><mesh name="tet" vertex="0 0 0  0.05 0 0  0 0.05 0  0 0 0.05"/></asset>'


@pytest.mark.parametrize(
    "change, message",
    [
        (
            lambda x: x.replace(
                '<geom name="left_foot" type="sphere"',
                '<geom name="left_foot" type="mesh" mesh="tet"',
            ),
            r"foot geoms \['left_foot'\] are meshes",
        ),
        (
            lambda x: x.replace("<geom ", '<geom contype="0" conaffinity="0" '),
            "no primitive collision geom is left",
        ),
        (
            lambda x: x.replace(
                "  </worldbody>",
                '    <body name="door" pos="1 0 0"><joint name="hinge" axis="0 0 1"/>'
                '<geom type="box" size="0.1 0.01 0.2" mass="1"/></body>\n  </worldbody>',
            ),
            r"hinge joint 'hinge' \(body 'door'\) is not part of the robot",
        ),
    ],
    ids=["mesh_foot", "no_collider", "hinge_outside_the_robot"],
)
def test_mjcf_robot_that_would_simulate_wrongly_raises(
    tmp_path: Path, change: Callable[[str], str], message: str
) -> None:
    """A mesh foot (mesh colliders are turned off: the foot would not touch the floor), no
    primitive collider at all (the robot would fall through the floor) or a hinged body outside
    the robot give a RobotModelError saying so, not a silently wrong robot or a KeyError."""
    text = change(_mjcf()).replace("  <worldbody>", f"  {_TETRAHEDRON}\n  <worldbody>")
    path = _write(tmp_path, text)
    spec = get_robot(str(path), foot_geoms=("left_foot", "right_foot"), max_torque=5.0)
    with pytest.raises(RobotModelError, match=message):
        load_robot_model(spec)


def test_mjcf_robot_home_pose_outside_a_joint_range_raises(tmp_path: Path) -> None:
    """A keyframe that puts a joint outside its range (episodes would start beyond the limit)
    gives a RobotModelError naming the joint and both numbers."""
    keyframe = '<keyframe><key qpos="0 0 0.2 1 0 0 0 2.5 0"/></keyframe>'
    text = _mjcf().replace("</mujoco>", f"{keyframe}\n</mujoco>")
    with pytest.raises(RobotModelError, match=r"'left_hip'.s home position 2.5 rad.*\[-1, 1\]"):
        get_robot(str(_write(tmp_path, text)))


def test_mjcf_robot_ball_joint_raises(tmp_path: Path) -> None:
    """A ball joint below the trunk gives RobotModelError naming the joint."""
    path = _write(tmp_path, _mjcf(jtype="ball"))
    spec = get_robot(str(path), max_torque=5.0)
    with pytest.raises(RobotModelError, match=r"'left_hip'.*ball"):
        load_robot_model(spec)


def test_mjcf_robot_joint_without_torque_limit_raises(tmp_path: Path) -> None:
    """A joint with no torque limit gives RobotModelError naming the joint and max_torque."""
    path = _write(tmp_path, _mjcf(forcerange=False))
    with pytest.raises(RobotModelError, match=r"'left_hip' has no torque limit.*max_torque"):
        get_robot(str(path))


def test_mjcf_robot_unknown_foot_geom_raises(tmp_path: Path) -> None:
    """An unknown foot geom name gives RobotModelError naming it and listing the named geoms."""
    path = _write(tmp_path, _mjcf())
    spec = get_robot(str(path), foot_geoms=("nope",))
    with pytest.raises(RobotModelError, match=r"foot geoms not found: \['nope'\].*left_foot"):
        load_robot_model(spec)


def test_mjcf_robot_keeps_degree_angles(tmp_path: Path) -> None:
    """A file in MuJoCo's default degrees builds with the same joint ranges MuJoCo compiles."""
    path = _write(
        tmp_path, _mjcf().replace('<compiler angle="radian"/>', "").replace("-1 1", "-60 60")
    )
    expected = mujoco.MjModel.from_xml_path(str(path)).jnt_range[1:]
    robot = load_robot_model(get_robot(str(path)))
    np.testing.assert_allclose(robot.mjmodel.jnt_range[robot.joint_ids], expected)


def test_mjcf_robot_joint_force_limit_does_not_cap_randomized_torque(tmp_path: Path) -> None:
    """A joint's own actuatorfrcrange does not clip a larger randomized actuator forcerange."""
    text = _mjcf(forcerange=False).replace(
        'range="-1 1"/>', 'range="-1 1" actuatorfrclimited="true" actuatorfrcrange="-5 5"/>'
    )
    robot = load_robot_model(get_robot(str(_write(tmp_path, text))))
    m = copy.copy(robot.mjmodel)
    m.actuator_forcerange[:] = [-20.0, 20.0]
    d = mujoco.MjData(m)
    d.ctrl[:] = 1.0
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.qfrc_actuator[robot.dof_adr], d.actuator_force)
