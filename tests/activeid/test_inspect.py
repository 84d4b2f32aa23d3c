"""``python -m activeid.inspect`` writes MJCF files that agree with their JSON beside them."""

from __future__ import annotations

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

pytest.importorskip("pinocchio")

from activeid.descriptions import GENERAL_SLICES, JOINT_SLICES  # noqa: E402
from activeid.inspect import embodiment_mjspec, main  # noqa: E402
from activeid.randomization import EmbodimentSampler  # noqa: E402
from activeid.robots import ROBOT_NAMES, get_robot  # noqa: E402
from activeid.robots.builder import compile_scene  # noqa: E402
from activeid.robots.model import load_robot_model  # noqa: E402

pytestmark = pytest.mark.pin

STEMS = ("nominal", "sample_000", "sample_001")


@pytest.fixture(scope="module")
def out_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The inspector's output for go2 with two samples."""
    out = tmp_path_factory.mktemp("inspect")
    assert main(["go2", "--samples", "2", "--seed", "3", "--out", str(out)]) == 0
    return out


def _load(out: Path, stem: str) -> tuple[mujoco.MjModel, mujoco.MjData, dict]:
    m = mujoco.MjModel.from_xml_path(str(out / f"{stem}.xml"))
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "nominal"))
    mujoco.mj_forward(m, d)
    return m, d, json.loads((out / f"{stem}.json").read_text())


def test_inspect_writes_mjcf_and_json_pairs(out_dir: Path) -> None:
    """One MJCF and one JSON per embodiment, with robot, seed and index recorded."""
    assert sorted(p.name for p in out_dir.iterdir()) == sorted(
        f"{s}.{ext}" for s in STEMS for ext in ("xml", "json")
    )
    for k, stem in enumerate(STEMS):
        record = json.loads((out_dir / f"{stem}.json").read_text())
        assert record["robot"] == "go2" and record["seed"] == 3
        assert record["index"] == (None if stem == "nominal" else k - 1)
        assert set(record["general"]) == set(GENERAL_SLICES)
        robot = load_robot_model(get_robot("go2"))
        assert list(record["joints"]) == list(robot.joint_names)
        assert all(set(v) == set(JOINT_SLICES) for v in record["joints"].values())
        assert isinstance(record["general"]["kp"], float)
        assert len(record["general"]["dimensions"]) == 3


@pytest.mark.parametrize("stem", STEMS)
def test_inspect_mjcf_matches_json_ground_truth(out_dir: Path, stem: str) -> None:
    """The MJCF's mass, keyframe COM and armature equal the JSON ground truth and descriptions.

    The COM is taken at the ``nominal`` keyframe (trunk at the origin).
    """
    m, d, record = _load(out_dir, stem)
    robot = load_robot_model(get_robot("go2"))
    trunk = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, robot.spec.trunk)
    truth = record["ground_truth"]
    assert m.body_subtreemass[trunk] == pytest.approx(truth["total_mass"], rel=1e-6)
    np.testing.assert_allclose(d.qpos[:7], [0, 0, 0, 1, 0, 0, 0])
    np.testing.assert_allclose(d.subtree_com[trunk], truth["com"], atol=1e-6)
    for name, joint in record["joints"].items():
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        assert m.dof_armature[m.jnt_dofadr[jid]] == pytest.approx(joint["rotor_inertia"], rel=1e-9)
        assert d.qpos[m.jnt_qposadr[jid]] == pytest.approx(joint["nominal_position"], abs=1e-12)
        np.testing.assert_allclose(m.jnt_range[jid], joint["range"], atol=1e-12)
    if stem != "nominal":
        assert truth["total_mass"] != pytest.approx(robot.spec.reference["total_mass"], rel=1e-3)


def test_inspect_mjcf_equals_compiled_embodiment(out_dir: Path) -> None:
    """The written file compiles bit-exactly to the model embodiment_mjspec builds."""
    robot = load_robot_model(get_robot("go2"))
    sample = EmbodimentSampler(robot).sample(2, torch.Generator().manual_seed(3))
    expected = compile_scene(embodiment_mjspec(robot, sample, 1))
    m, _, _ = _load(out_dir, "sample_001")
    for name in (
        "body_mass",
        "body_inertia",
        "body_ipos",
        "body_pos",
        "jnt_axis",
        "jnt_range",
        "dof_damping",
        "dof_frictionloss",
        "jnt_stiffness",
        "qpos_spring",
        "geom_size",
        "geom_pos",
        "actuator_gainprm",
        "actuator_biasprm",
        "actuator_forcerange",
        "key_qpos",
    ):
        np.testing.assert_array_equal(getattr(m, name), getattr(expected, name), err_msg=name)


def test_inspect_unknown_robot_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """An unknown robot name exits with status 2 and lists the registered robots."""
    with pytest.raises(SystemExit) as err:
        main(["nope", "--out", str(tmp_path)])
    assert err.value.code == 2
    message = capsys.readouterr().err
    assert all(name in message for name in ROBOT_NAMES)


def _hopper(path: Path, compiler: str, hip: str, trunk_extra: str = "") -> Path:
    """Write a one-legged MJCF robot with a foot geom ``foot``: ``compiler`` element, the hip's
    extra attributes, more elements on the trunk."""
    path.write_text(f"""<mujoco>{compiler}<worldbody>
      <body name="torso" pos="0 0 0.3"><freejoint/><geom type="box" size="0.1 0.1 0.05" mass="2"/>
        {trunk_extra}
        <body name="leg"><joint name="hip" axis="0 1 0" {hip} actuatorfrclimited="true"
            actuatorfrcrange="-5 5"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.2" size="0.02" mass="0.3"/>
          <geom name="foot" type="sphere" pos="0 0 -0.2" size="0.03" mass="0.1"/></body>
      </body></worldbody></mujoco>""")
    return path


def test_inspect_mjcf_robot_with_feet(tmp_path: Path) -> None:
    """An MJCF robot with ``--feet`` is inspected, and a bad foot name exits with status 2."""
    xml = _hopper(tmp_path / "hopper.xml", '<compiler angle="radian"/>', 'range="-1 1"')
    out = tmp_path / "out"
    assert main([str(xml), "--feet", "foot", "--samples", "1", "--out", str(out)]) == 0
    m = mujoco.MjModel.from_xml_path(str(out / "sample_000.xml"))
    record = json.loads((out / "sample_000.json").read_text())
    assert m.body_subtreemass[1] == pytest.approx(record["ground_truth"]["total_mass"], rel=1e-12)
    with pytest.raises(SystemExit) as err:
        main([str(xml), "--feet", "toe", "--out", str(out)])
    assert err.value.code == 2


def test_embodiment_mjspec_rejects_bad_index() -> None:
    """embodiment_mjspec raises IndexError for a row outside the sample batch."""
    robot = load_robot_model(get_robot("go2"))
    with pytest.raises(IndexError):
        embodiment_mjspec(robot, EmbodimentSampler(robot).nominal(1), 1)


def test_inspect_keeps_the_angles_of_a_degree_mode_file(tmp_path: Path) -> None:
    """A file in MJCF's default unit, degrees, with a joint ``ref`` and a site given by euler
    angles: the written file (in radians) has the model's ``qpos0`` and site orientation, not
    the degree values read as radians."""
    site = '<site name="imu" pos="0.05 0 0" euler="0 90 0"/>'
    xml = _hopper(tmp_path / "degrees.xml", "", 'range="-60 60" ref="20"', site)
    out = tmp_path / "out"
    assert main([str(xml), "--feet", "foot", "--samples", "1", "--out", str(out)]) == 0
    written = mujoco.MjModel.from_xml_path(str(out / "sample_000.xml"))
    nominal = load_robot_model(get_robot(str(xml), foot_geoms=("foot",))).mjmodel
    assert nominal.qpos0[7] == pytest.approx(np.deg2rad(20.0))
    np.testing.assert_allclose(written.qpos0, nominal.qpos0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(written.site_quat, nominal.site_quat, rtol=0, atol=1e-12)
