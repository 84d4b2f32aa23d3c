"""Embodiment randomization: ranges, reproducibility, application and coverage.

Samples lie within the documented ranges, sampling is reproducible, applying a sample equals
rebuilding the robot with those parameters, and every randomized parameter reaches the dynamics.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import mujoco
import numpy as np
import pytest
import torch

from activeid import randomization
from activeid.inspect import embodiment_mjspec
from activeid.randomization import (
    EmbodimentSample,
    EmbodimentSampler,
    RandomizationCfg,
    write_model_fields,
)
from activeid.robots import ROBOT_NAMES, get_robot
from activeid.robots.builder import compile_scene
from activeid.robots.model import RobotModel, load_robot_model

NUM_SAMPLES = 512
EPS = 1e-12


@pytest.fixture(scope="module", params=ROBOT_NAMES)
def robot(request: pytest.FixtureRequest) -> RobotModel:
    """The compiled nominal model of each registered robot."""
    return load_robot_model(get_robot(request.param))


@pytest.fixture(scope="module")
def samples(robot: RobotModel) -> EmbodimentSample:
    """A batch of default-range samples of the robot."""
    return EmbodimentSampler(robot).sample(NUM_SAMPLES, torch.Generator().manual_seed(0))


def _apply(robot: RobotModel, sample: EmbodimentSample, row: int = 0) -> mujoco.MjModel:
    """The nominal model with one sample written in and its constants recomputed."""
    m = copy.copy(robot.mjmodel)
    fields = sample.model_fields(robot)
    write_model_fields({k: getattr(m, k) for k in fields}, {k: v[row] for k, v in fields.items()})
    mujoco.mj_setConst(m, mujoco.MjData(m))
    return m


def _rollout(
    m: mujoco.MjModel, robot: RobotModel, target: np.ndarray, height: float, steps: int
) -> np.ndarray:
    """``(steps, nq + nv)`` states of the robot dropped at ``height`` with joints at home.

    The PD targets are ``target`` plus a small per-joint sine.
    """
    d = mujoco.MjData(m)
    d.qpos[:] = robot.nominal_qpos(height)
    phase = np.arange(robot.num_joints)
    out = np.empty((steps, m.nq + m.nv))
    for t in range(steps):
        d.ctrl[:] = target + 0.2 * np.sin(0.3 * t + phase)
        mujoco.mj_step(m, d)
        out[t, : m.nq], out[t, m.nq :] = d.qpos, d.qvel
    return out


def _in(x: torch.Tensor, lo: float | torch.Tensor, hi: float | torch.Tensor) -> bool:
    return bool(((x >= lo - EPS) & (x <= hi + EPS)).all())


# --- ranges -----------------------------------------------------------------------------------


def test_sample_size_and_link_scales_within_ranges(
    robot: RobotModel, samples: EmbodimentSample
) -> None:
    """Size scale, link lengths, masses, COMs, geoms and gains follow their documented factors."""
    cfg, nom, s = RandomizationCfg(), robot.nominal, samples.size_scale
    assert _in(s, *cfg.size_scale)
    s1, s3 = s[:, None], s[:, None] ** 3

    torch.testing.assert_close(samples.body_pos[:, 0], nom["body_pos"][0].expand(NUM_SAMPLES, 3))
    pos, npos = samples.body_pos[:, 1:], nom["body_pos"][1:] * s[:, None, None]
    factor = (pos * npos).sum(-1) / (npos * npos).sum(-1).clamp_min(1e-300)
    moving = npos.norm(dim=-1) > 0
    assert _in(factor[moving], *cfg.link_length_scale)
    torch.testing.assert_close(pos, npos * factor[..., None], rtol=1e-12, atol=1e-15)

    mass = samples.body_mass / (nom["body_mass"] * s3)
    assert _in(mass[:, 0], *cfg.trunk_mass_scale)
    assert _in(mass[:, 1:], *cfg.link_mass_scale)

    offset = (samples.body_ipos / s[:, None, None] - nom["body_ipos"]).abs()
    assert _in(offset[:, 0], 0.0, cfg.trunk_com_offset)
    assert _in(offset[:, 1:], 0.0, cfg.link_com_offset)

    torch.testing.assert_close(samples.geom_size, nom["geom_size"] * s[:, None, None])
    torch.testing.assert_close(samples.geom_pos, nom["geom_pos"] * s[:, None, None])
    torch.testing.assert_close(samples.geom_rbound, nom["geom_rbound"] * s1)

    assert _in(samples.kp / (nom["kp"] * s**3), *cfg.kp_scale)
    assert _in(samples.kd / (nom["kd"] * s**3), *cfg.kd_scale)
    assert _in(samples.action_scale / nom["action_scale"], *cfg.action_scale_scale)


def test_sample_inertias_positive_and_physical(
    robot: RobotModel, samples: EmbodimentSample
) -> None:
    """Principal inertias are positive, physical and within their scaled upper range.

    The triangle inequality must hold exactly as MuJoCo's compiler checks it (no tolerance).
    """
    cfg, nom, s = RandomizationCfg(), robot.nominal, samples.size_scale
    inertia = samples.body_inertia
    assert bool((inertia > 0).all())
    a, b, c = inertia.unbind(-1)
    assert bool(((a + b >= c) & (a + c >= b) & (b + c >= a)).all())
    mass_factor = samples.body_mass / (nom["body_mass"] * s[:, None] ** 3)
    upper = nom["body_inertia"] * (s[:, None] ** 5 * mass_factor)[..., None] * cfg.inertia_scale[1]
    assert bool((inertia <= upper * (1 + 1e-12)).all())


def test_sample_joint_parameters_within_ranges(
    robot: RobotModel, samples: EmbodimentSample
) -> None:
    """Axes, nominal positions, ranges and actuation/friction parameters lie in their ranges."""
    cfg, nom, s = RandomizationCfg(), robot.nominal, samples.size_scale
    axis = samples.jnt_axis
    torch.testing.assert_close(axis.norm(dim=-1), torch.ones_like(axis[..., 0]))
    nominal_axis = nom["jnt_axis"] / nom["jnt_axis"].norm(dim=-1, keepdim=True)
    tilt = torch.arccos((axis * nominal_axis).sum(-1).clamp(-1, 1))
    assert _in(tilt, 0.0, cfg.axis_tilt + 1e-7)

    margin = cfg.range_margin
    lo_nom = nom["jnt_range"][:, 0].clamp(-math.pi, math.pi)
    hi_nom = nom["jnt_range"][:, 1].clamp(-math.pi, math.pi)
    q = samples.nominal_position
    assert _in(q, lo_nom + margin, hi_nom - margin)
    home = torch.minimum(torch.maximum(nom["home"], lo_nom + margin), hi_nom - margin)
    assert _in(q - home, -cfg.nominal_offset, cfg.nominal_offset)  # clamping is 1-Lipschitz

    lo, hi = samples.jnt_range.unbind(-1)
    assert _in(lo, -math.pi, math.pi) and _in(hi, -math.pi, math.pi)
    assert bool((lo <= q - margin + EPS).all() and (hi >= q + margin - EPS).all())
    assert bool((lo <= lo_nom + cfg.range_offset + EPS).all())
    assert bool((hi >= hi_nom - cfg.range_offset - EPS).all())

    tau = nom["max_torque"]
    assert _in(samples.max_torque / (tau * s[:, None] ** 3), *cfg.max_torque_scale)
    assert _in(samples.max_velocity / nom["max_velocity"], *cfg.max_velocity_scale)
    assert _in(samples.damping / tau, *cfg.damping_per_torque)
    assert _in(samples.stiction / tau, *cfg.stiction_per_torque)
    assert _in(samples.stiffness / tau, *cfg.stiffness_per_torque)
    assert _in(samples.rotor_inertia, *cfg.rotor_inertia)
    assert float(samples.rotor_inertia.max()) > 0.9 * cfg.rotor_inertia[1]  # the range is used


def _fills(x: torch.Tensor, lo: float, hi: float) -> bool:
    """The values reach both ends of ``[lo, hi]`` (within a tenth of its width)."""
    width = hi - lo
    return float(x.min()) < lo + 0.1 * width and float(x.max()) > hi - 0.1 * width


def _corr(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(torch.corrcoef(torch.stack([a.flatten(), b.flatten()]))[0, 1])


#: Ranges unlike the defaults and unlike each other (the defaults share (0.6, 1.4) between kp, kd,
#: action scale and max torque, so a factor drawn from another's range would not show), and an
#: actuation size exponent other than 3 (the one of the masses).
DISTINCT_CFG = RandomizationCfg(
    size_scale=(0.75, 1.25),
    link_length_scale=(0.8, 1.1),
    link_mass_scale=(0.6, 1.2),
    trunk_mass_scale=(0.9, 1.8),
    inertia_scale=(0.7, 1.3),
    link_com_offset=0.015,
    trunk_com_offset=0.05,
    axis_tilt=0.12,
    nominal_offset=0.25,
    range_offset=0.35,
    range_margin=0.12,
    max_torque_scale=(0.5, 1.35),
    max_velocity_scale=(0.7, 1.6),
    damping_per_torque=(0.0, 0.04),
    stiction_per_torque=(0.0, 0.02),
    stiffness_per_torque=(0.0, 0.08),
    rotor_inertia=(0.0, 0.012),
    kp_scale=(0.7, 1.5),
    kd_scale=(0.4, 0.9),
    action_scale_scale=(1.1, 1.7),
    size_exponent_actuation=2.0,
)


def test_sampled_factors_fill_their_ranges_and_are_drawn_independently(
    robot: RobotModel,
) -> None:
    """Under :data:`DISTINCT_CFG`, each factor lies in and uses its whole own range (a range taken
    from another setting, or a narrowed one, would not), gains and torque limits scale with
    ``s ** size_exponent_actuation``, and factors of different links, joints and parameters are
    drawn independently (|correlation| < 0.2 over 512 samples, whose noise is ~0.045).

    Link inertias: the principal second moments of mass (``S_i = (I_j + I_k - I_i) / 2``) are
    scaled by size and mass and by a factor per axis, so the ratio of two axes' factors spans
    ``[lo / hi, hi / lo]`` (one factor for all three axes would keep each link's shape). Axis
    tilts are uniform in angle on ``[0, axis_tilt]`` (about an axis perpendicular to the
    joint's). Nominal positions and both joint-range ends move both ways."""
    cfg, nom, default = DISTINCT_CFG, robot.nominal, RandomizationCfg()
    # The premise: ranges apart from the defaults and from each other (those of magnitudes share
    # their low end 0, so their high ends differ too), the exponent apart from the default.
    cfg_ranges = [
        (getattr(cfg, f.name), getattr(default, f.name))
        for f in dataclasses.fields(RandomizationCfg)
        if isinstance(getattr(default, f.name), tuple)
    ]
    assert all(own != nominal for own, nominal in cfg_ranges)
    assert len({hi for (_, hi), _ in cfg_ranges}) == len(cfg_ranges)
    assert cfg.size_exponent_actuation != default.size_exponent_actuation
    samples = EmbodimentSampler(robot, cfg).sample(NUM_SAMPLES, torch.Generator().manual_seed(0))
    s = samples.size_scale
    act = s**cfg.size_exponent_actuation

    def second_moments(inertia: torch.Tensor) -> torch.Tensor:
        return (inertia.sum(-1, keepdim=True) - 2 * inertia) / 2

    s3 = s[:, None] ** 3
    mass = samples.body_mass / (nom["body_mass"] * s3)
    npos = nom["body_pos"] * s[:, None, None]
    moving = [b for b in range(1, robot.num_bodies) if float(npos[0, b].norm()) > 0]
    length = (samples.body_pos * npos).sum(-1) / (npos * npos).sum(-1).clamp_min(1e-300)
    offset = samples.body_ipos / s[:, None, None] - nom["body_ipos"]
    tau = nom["max_torque"]
    nominal_axis = nom["jnt_axis"] / nom["jnt_axis"].norm(dim=-1, keepdim=True)
    tilt = torch.arccos((samples.jnt_axis * nominal_axis).sum(-1).clamp(-1, 1))
    nominal_moments = second_moments(nom["body_inertia"])
    solid = (nominal_moments > 1e-9 * nom["body_inertia"].amax(-1, keepdim=True)).all(-1)
    inertia = second_moments(samples.body_inertia)[:, solid] / (
        nominal_moments[solid] * (s[:, None] ** 5 * mass[:, solid])[..., None]
    )
    ranges = {
        "size_scale": (s, cfg.size_scale),
        "trunk_mass_scale": (mass[:, 0], cfg.trunk_mass_scale),
        "link_mass_scale": (mass[:, 1:], cfg.link_mass_scale),
        "link_length_scale": (length[:, moving], cfg.link_length_scale),
        "trunk_com_offset": (offset[:, 0], (-cfg.trunk_com_offset, cfg.trunk_com_offset)),
        "link_com_offset": (offset[:, 1:], (-cfg.link_com_offset, cfg.link_com_offset)),
        "axis_tilt": (tilt, (0.0, cfg.axis_tilt)),
        "kp_scale": (samples.kp / (nom["kp"] * act), cfg.kp_scale),
        "kd_scale": (samples.kd / (nom["kd"] * act), cfg.kd_scale),
        "action_scale_scale": (samples.action_scale / nom["action_scale"], cfg.action_scale_scale),
        "max_torque_scale": (samples.max_torque / (tau * act[:, None]), cfg.max_torque_scale),
        "max_velocity_scale": (samples.max_velocity / nom["max_velocity"], cfg.max_velocity_scale),
        "damping_per_torque": (samples.damping / tau, cfg.damping_per_torque),
        "stiction_per_torque": (samples.stiction / tau, cfg.stiction_per_torque),
        "stiffness_per_torque": (samples.stiffness / tau, cfg.stiffness_per_torque),
        "rotor_inertia": (samples.rotor_inertia, cfg.rotor_inertia),
        "inertia_scale": (inertia, cfg.inertia_scale),
    }
    for name, (values, (lo, hi)) in ranges.items():
        tol = 1e-9 * (hi - lo)
        assert _in(values, lo - tol, hi + tol), name
        assert _fills(values, lo, hi), name
    lo, hi = cfg.inertia_scale
    assert _in(inertia, lo * (1 - 1e-9), hi * (1 + 1e-9))
    ratio = (inertia / inertia.roll(1, dims=-1)).flatten()
    assert float(ratio.min()) < 1.05 * lo / hi and float(ratio.max()) > 0.95 * hi / lo
    assert float(tilt.max()) <= cfg.axis_tilt + 1e-9 and float(tilt.max()) > 0.95 * cfg.axis_tilt
    assert abs(float(tilt.mean()) - cfg.axis_tilt / 2) < 0.005
    moved = samples.nominal_position - nom["home"]
    assert float(moved.min()) < -0.5 * cfg.nominal_offset
    assert float(moved.max()) > 0.5 * cfg.nominal_offset
    # Joint ranges move both ways from the nominal ones (where the margin does not hold them).
    for end in (0, 1):
        shift = samples.jnt_range[..., end] - nom["jnt_range"][:, end].clamp(-math.pi, math.pi)
        assert float(shift.min()) < -0.5 * cfg.range_offset, end
        assert float(shift.max()) > 0.5 * cfg.range_offset, end
    pairs = {
        "link lengths of two links": (length[:, moving[0]], length[:, moving[-1]]),
        "masses of two links": (mass[:, 1], mass[:, -1]),
        "damping and stiction": (samples.damping / tau, samples.stiction / tau),
        "stiction and stiffness": (samples.stiction / tau, samples.stiffness / tau),
        "max torque and velocity": (
            samples.max_torque / (tau * act[:, None]),
            samples.max_velocity,
        ),
        "kp and kd": (samples.kp / act, samples.kd / act),
    }
    for name, (a, b) in pairs.items():
        assert abs(_corr(a, b)) < 0.2, name


# --- determinism and configuration --------------------------------------------------------------


def _fields(sample: EmbodimentSample) -> dict[str, torch.Tensor]:
    return {f: getattr(sample, f) for f in EmbodimentSample.__annotations__}


def test_sampler_same_seed_identical_different_seed_differs(robot: RobotModel) -> None:
    """The same seed gives bitwise-identical samples; another seed changes every field."""
    sampler = EmbodimentSampler(robot)
    a = _fields(sampler.sample(16, torch.Generator().manual_seed(7)))
    b = _fields(sampler.sample(16, torch.Generator().manual_seed(7)))
    c = _fields(sampler.sample(16, torch.Generator().manual_seed(8)))
    for name in a:
        assert torch.equal(a[name], b[name]), name
        assert not torch.equal(a[name], c[name]), name


def test_sampler_disabled_gives_nominal(robot: RobotModel) -> None:
    """With ``enabled=False`` every sample and its model fields are the nominal robot's."""
    sampler = EmbodimentSampler(robot, RandomizationCfg(enabled=False))
    sample = sampler.sample(3, torch.Generator().manual_seed(0))
    nominal = sampler.nominal(3)
    for name, value in _fields(sample).items():
        assert torch.equal(value, getattr(nominal, name)), name
    torch.testing.assert_close(sample.body_mass[1], robot.nominal["body_mass"])
    torch.testing.assert_close(sample.nominal_position[2], robot.nominal["home"])
    m = robot.mjmodel
    for name, value in sample.model_fields(robot).items():
        expected = torch.as_tensor(getattr(m, name), dtype=torch.float64)
        if name == "qpos_spring":  # the spring reference is the nominal position by design
            expected = expected.clone()
            expected[robot.qpos_adr] = robot.nominal["home"]
        torch.testing.assert_close(value[0], expected, rtol=0, atol=0, msg=name)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"link_mass_scale": (1.3, 0.7)},
        {"size_scale": (1.0,)},
        {"axis_tilt": -0.1},
        {"link_com_offset": -1},
        {"trunk_com_offset": float("nan")},
        {"nominal_offset": True},
        {"size_scale": (-1.0, -0.5)},
        {"kp_scale": (0.0, 1.0)},
        {"rotor_inertia": (-0.1, -0.05)},
        {"damping_per_torque": (0.0, float("inf"))},
    ],
    ids=[
        "low_above_high",
        "not_a_pair",
        "negative",
        "negative_int",
        "nan",
        "bool",
        "negative_factor",
        "zero_factor",
        "negative_magnitude_range",
        "infinite_bound",
    ],
)
def test_randomization_cfg_bad_range_raises(kwargs: dict) -> None:
    """A reversed, malformed or non-finite range, a factor range that reaches 0 or below, a
    negative magnitude (range or scalar, int or float) raises ValueError naming it: such robots
    would only end every episode at its first step."""
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        RandomizationCfg(**kwargs)


def test_every_randomization_field_is_documented_with_its_default() -> None:
    """The module docstring, where a user reads what each ``randomization.*`` key does, names
    every field, and the range it shows for a field is that field's default."""
    doc = randomization.__doc__
    for f in dataclasses.fields(RandomizationCfg):
        if f.name == "enabled":
            continue
        assert f"``{f.name}``" in doc, f.name
        default = f.default  # a range (low, high), or a scalar bound
        shown = (
            f"U({default[0]:g}, {default[1]:g})" if isinstance(default, tuple) else f"{default:g}"
        )
        # The bracketed name follows its range within the same bullet.
        bullet = next(b for b in doc.split("\n* ") if f"``{f.name}``" in b)
        assert shown in bullet, (f.name, shown)


# --- applying a sample ---------------------------------------------------------------------------


def test_model_fields_map_sample_onto_mujoco_rows(
    robot: RobotModel, samples: EmbodimentSample
) -> None:
    """model_fields puts each sample field in its MuJoCo rows and keeps the other rows nominal.

    PD gains go to gainprm/biasprm and torque limits to forcerange.
    """
    f = samples.model_fields(robot)
    m, n = robot.mjmodel, NUM_SAMPLES
    b, j, g = robot.body_ids, robot.joint_ids, robot.geom_ids
    pairs = [
        ("body_mass", b, samples.body_mass),
        ("body_pos", b, samples.body_pos),
        ("body_inertia", b, samples.body_inertia),
        ("body_ipos", b, samples.body_ipos),
        ("jnt_axis", j, samples.jnt_axis),
        ("jnt_range", j, samples.jnt_range),
        ("jnt_stiffness", j, samples.stiffness),
        ("qpos_spring", robot.qpos_adr, samples.nominal_position),
        ("dof_damping", robot.dof_adr, samples.damping),
        ("dof_armature", robot.dof_adr, samples.rotor_inertia),
        ("dof_frictionloss", robot.dof_adr, samples.stiction),
        ("geom_size", g, samples.geom_size),
        ("geom_pos", g, samples.geom_pos),
    ]
    for name, rows, value in pairs:
        assert torch.equal(f[name][:, rows], value), name
        assert f[name].shape == (n, *getattr(m, name).shape), name
    assert torch.equal(f["actuator_gainprm"][:, :, 0], samples.kp[:, None].expand(n, m.nu))
    assert torch.equal(f["actuator_biasprm"][:, :, 1], -samples.kp[:, None].expand(n, m.nu))
    assert torch.equal(f["actuator_biasprm"][:, :, 2], -samples.kd[:, None].expand(n, m.nu))
    assert torch.equal(
        f["actuator_forcerange"], torch.stack([-samples.max_torque, samples.max_torque], -1)
    )
    # Rows outside the robot (world body, free joint, floor) keep their nominal values.
    assert torch.equal(f["body_mass"][:, 0], torch.zeros(n, dtype=torch.float64))
    floor = [k for k in range(m.ngeom) if k not in set(g.tolist())]
    assert torch.equal(
        f["geom_size"][:, floor], torch.as_tensor(m.geom_size[floor]).expand(n, -1, -1)
    )
    assert torch.equal(f["dof_damping"][:, :6], torch.as_tensor(m.dof_damping[:6]).expand(n, -1))


def test_write_model_fields_into_several_models_equals_one_by_one(robot: RobotModel) -> None:
    """A batch written into a sequence of models at once (the CPU backend's path) gives each
    model the fields that writing its own row gives; a row count that does not match the number
    of models raises."""
    sample = EmbodimentSampler(robot).sample(3, torch.Generator().manual_seed(1))
    fields = sample.model_fields(robot)
    batch = [copy.copy(robot.mjmodel) for _ in range(3)]
    write_model_fields({k: [getattr(m, k) for m in batch] for k in fields}, fields)
    for row, m in enumerate(batch):
        alone = copy.copy(robot.mjmodel)
        write_model_fields(
            {k: getattr(alone, k) for k in fields}, {k: v[row] for k, v in fields.items()}
        )
        for k in fields:
            assert np.array_equal(getattr(m, k), getattr(alone, k)), (row, k)
    with pytest.raises(ValueError, match="3 rows of values for 2 models"):
        write_model_fields(
            {"body_mass": [m.body_mass for m in batch[:2]]}, {"body_mass": fields["body_mass"]}
        )


def test_write_model_fields_into_per_world_tensors_by_rows_or_mask(robot: RobotModel) -> None:
    """Per-world torch arrays (MuJoCo-Warp's path): all worlds, the listed rows, or the masked
    worlds of full-batch values, each cast to the array's dtype; the CPU models' numpy arrays
    of the same rows hold the same values."""
    sample = EmbodimentSampler(robot).sample(4, torch.Generator().manual_seed(2))
    fields = sample.model_fields(robot)
    nominal = {k: torch.from_numpy(getattr(robot.mjmodel, k)).float() for k in fields}
    worlds = {k: v.expand(4, *v.shape).clone() for k, v in nominal.items()}
    cpu = [copy.copy(robot.mjmodel) for _ in range(4)]
    write_model_fields({k: [getattr(m, k) for m in cpu] for k in fields}, fields)
    expected = {k: torch.from_numpy(np.stack([getattr(m, k) for m in cpu])).float() for k in fields}
    masked = {k: v.clone() for k, v in worlds.items()}
    write_model_fields(masked, fields, mask=torch.tensor([True, False, False, True]))
    listed = {k: v.clone() for k, v in worlds.items()}
    write_model_fields(listed, {k: v[[2]] for k, v in fields.items()}, rows=torch.tensor([2]))
    write_model_fields(worlds, fields)
    for k in fields:
        assert masked[k].dtype == torch.float32
        torch.testing.assert_close(worlds[k], expected[k], msg=k)
        torch.testing.assert_close(masked[k][[0, 3]], expected[k][[0, 3]], msg=k)
        torch.testing.assert_close(masked[k][[1, 2]], nominal[k].expand(2, *nominal[k].shape))
        torch.testing.assert_close(listed[k][2], expected[k][2], msg=k)
        torch.testing.assert_close(listed[k][[0, 1, 3]], nominal[k].expand(3, *nominal[k].shape))


def test_apply_sample_equals_mjspec_rebuild(robot: RobotModel, samples: EmbodimentSample) -> None:
    """Writing a sample + ``mj_setConst`` equals rebuilding the scene with MjSpec from it.

    Model fields agree to 1e-12 and a 50-step trajectory to 1e-9.
    """
    row = 1
    applied = _apply(robot, samples, row)
    rebuilt = compile_scene(embodiment_mjspec(robot, samples, row))
    derived = (
        "body_subtreemass",
        "dof_invweight0",
        "body_invweight0",
        "dof_M0",
        "actuator_acc0",
        "qpos_spring",
        "geom_rbound",
        "geom_aabb",
        "body_quat",
        "body_iquat",
        "geom_quat",
    )
    for name in (*samples.model_fields(robot), *derived):
        np.testing.assert_allclose(
            getattr(applied, name), getattr(rebuilt, name), rtol=1e-12, atol=1e-14, err_msg=name
        )
    target = samples.nominal_position[row].numpy()
    height = robot.spec.reference["standing_base_height"] * samples.size_scale[row].item() + 0.05
    a = _rollout(applied, robot, target, height, 50)
    b = _rollout(rebuilt, robot, target, height, 50)
    assert np.all(np.isfinite(a))
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)


# Fields that do not enter the MuJoCo model, with where they act instead.
_NOT_MODEL_FIELDS = {
    # Bookkeeping: the size scale acts through the lengths, masses and gains it scaled.
    "size_scale",
    # Broadphase bounds, rescaled with the geoms; they change which contacts are tested, not the
    # contact forces.
    "geom_rbound",
    "geom_aabb",
    # Used by the env (torque-speed limit through forcerange, and target = q_nom + sigma a); the
    # env tests cover them.
    "max_velocity",
    "action_scale",
}


def _perturbations(robot: RobotModel, base: EmbodimentSample, other: EmbodimentSample) -> dict:
    """Field -> a perturbed value for every model-affecting field of ``EmbodimentSample``."""
    home = base.nominal_position
    pos = base.body_pos.clone()
    pos[:, 1:] *= 1.1  # the trunk's own offset is the free joint's business
    return {
        "body_pos": pos,
        "body_mass": base.body_mass * 1.3,
        "body_inertia": base.body_inertia * 1.5,
        "body_ipos": base.body_ipos + 0.01,
        "jnt_axis": other.jnt_axis,
        "jnt_range": torch.stack([home - 0.02, home + 0.02], dim=-1),
        "nominal_position": home + 0.2,  # acts through the spring (stiffness > 0 in ``base``)
        "max_torque": base.max_torque * 0.2,
        "damping": base.damping + 0.05 * base.max_torque,
        "rotor_inertia": base.rotor_inertia + 0.01,
        "stiction": base.stiction + 0.03 * base.max_torque,
        "stiffness": base.stiffness + 0.1 * base.max_torque,
        "kp": base.kp * 1.3,
        "kd": base.kd * 1.5,
        "geom_size": base.geom_size * 1.2,
        "geom_pos": base.geom_pos + torch.tensor([0.0, 0.0, -0.01], dtype=torch.float64),
    }


def test_every_randomized_parameter_changes_dynamics(robot: RobotModel) -> None:
    """Perturbing any one model-affecting sample field changes a short drop-and-track rollout.

    So no randomized parameter is silently dropped on the way to MuJoCo.
    """
    sampler = EmbodimentSampler(robot)
    base = sampler.nominal(1)
    base.stiffness = 0.05 * base.max_torque  # so that the spring reference (nominal position) acts
    other = sampler.sample(1, torch.Generator().manual_seed(1))
    perturbed = _perturbations(robot, base, other)
    assert set(perturbed) | _NOT_MODEL_FIELDS == set(EmbodimentSample.__annotations__)

    target = robot.nominal["home"].numpy()
    height = robot.spec.reference["standing_base_height"] + 0.03
    reference = _rollout(_apply(robot, base), robot, target, height, 40)
    for name, value in perturbed.items():
        sample = base.clone()
        setattr(sample, name, value)
        traj = _rollout(_apply(robot, sample), robot, target, height, 40)
        assert np.all(np.isfinite(traj)), name
        assert np.abs(traj - reference).max() > 1e-6, f"{name} does not change the dynamics"


@pytest.mark.parametrize("name", ["size_scale", "max_velocity", "action_scale"])
def test_non_model_fields_leave_model_fields_unchanged(robot: RobotModel, name: str) -> None:
    """Size scale, max velocity and action scale do not change the MuJoCo model fields.

    The size scale is bookkeeping; the other two are applied by the env (the env tests cover them).
    """
    base = EmbodimentSampler(robot).nominal(1)
    sample = base.clone()
    setattr(sample, name, getattr(base, name) * 1.3)
    a, b = base.model_fields(robot), sample.model_fields(robot)
    for field in a:
        assert torch.equal(a[field], b[field]), field
