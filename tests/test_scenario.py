"""Scenario loading, validation, round trip, seeded streams and default geometry."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from capsule_actors.drivers.sim.eye import EyeModel
from capsule_actors.drivers.sim.faults import parse_inject
from capsule_actors.drivers.sim.scenario import (
    MEDIUM_INDEX,
    PA_PER_MMHG,
    load_scenario,
    scenario_from_dict,
)

from capsule_actors.errors import ScenarioError
from capsule_actors.geometry import Ellipsoid, apply_transform, invert_transform
from capsule_actors.kinematics import JointLimits, KinematicParams, forward_kinematics

DATA = Path(__file__).resolve().parents[1] / "capsule_actors" / "data"


def test_default_is_the_paper_phantom_in_si() -> None:
    s = load_scenario(None)
    assert s.eye.kind == "phantom"
    assert s.eye.capsule_equatorial_diameter_m == 8.0e-3
    assert s.eye.capsule_thickness_m == 5.5e-3
    assert s.eye.cornea_index == 1.45
    assert s.eye.medium == "air" and s.eye.medium_index == 1.0
    assert s.noise.ascan_precision_m == pytest.approx(5.6e-6)
    assert s.noise.oct_axial_pixel_m == pytest.approx(9.18e-6)
    assert s.noise.robot_resolution_m == pytest.approx(1e-6)
    assert s.intraocular_oct.ascan_rate_hz == pytest.approx(20.0)
    assert s.switch.latency_s == pytest.approx(5e-3)
    assert s.robot.inner_loop_rate_hz == 1000.0
    assert s.robot.inner_loop_bandwidth_hz == 18.0
    assert s.iop.target_pa == pytest.approx(15.0 * PA_PER_MMHG)
    assert s.motion.amplitude_m == 0.0
    assert s.faults == ()


def test_pig_builtin_differs_where_the_paper_says() -> None:
    s = load_scenario(DATA / "pig.toml")
    assert s.eye.kind == "pig"
    assert s.eye.cornea_index == 1.38
    assert s.eye.capsule_equatorial_diameter_m > 9e-3
    assert s.eye.medium in ("gel", "bss")
    assert s.eye.residual_lens_thickness_m > 0
    assert s.motion.amplitude_m > 0
    assert any(abs(a) > 0 for a in s.eye.eye_rotation_rad)


def test_missing_keys_come_from_the_builtin_of_the_same_kind() -> None:
    s = scenario_from_dict({"eye": {"kind": "pig"}})
    assert s.eye.cornea_index == 1.38
    s2 = scenario_from_dict({"seed": 7, "eye": {"medium": "gel"}})
    assert s2.eye.kind == "phantom" and s2.seed == 7
    assert s2.eye.medium_index == MEDIUM_INDEX["gel"]


@pytest.mark.parametrize("path", [None, DATA / "pig.toml"])
def test_to_dict_round_trips(path: Path | None) -> None:
    s = load_scenario(path).with_faults(parse_inject("second_tissue@3:2,offset_mm=-0.25"),
                                        parse_inject("motor_stall@1:0.5,joint=theta1"))
    assert scenario_from_dict(s.to_dict()) == s
    import tomllib

    assert scenario_from_dict(tomllib.loads(s.to_toml())) == s


def test_medium_index_custom_round_trips() -> None:
    s = scenario_from_dict({"eye": {"medium_index": 1.36}})
    assert s.eye.medium == "custom" and s.eye.medium_index == 1.36
    d = s.to_dict()
    assert "medium" not in d["eye"] and d["eye"]["medium_index"] == 1.36
    assert scenario_from_dict(d) == s


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"eye": {"pupil_diameter_mm": 0.0}},
         "eye.pupil_diameter_mm: 0.0 is out of range (0.5..12)"),
        ({"eye": {"pupil_size": 3.0}}, "eye.pupil_size: unknown key"),
        ({"colour": 3}, "colour: unknown key"),
        ({"eye": {"medium": "air", "medium_index": 1.0}}, "exactly one of eye.medium"),
        ({"eye": {"medium": "oil"}}, "eye.medium: 'oil' is not one of"),
        ({"eye": {"kind": "cow"}}, "eye.kind: 'cow' is not one of phantom, pig"),
        ({"seed": -1}, "seed: -1 is out of range"),
        ({"seed": 1.5}, "seed: expected an integer"),
        ({"noise": {"fiber_offset_mm": "deep"}}, "noise.fiber_offset_mm: expected a number"),
        ({"robot": {"stage_mm": [1.0, 2.0]}}, "robot.stage_mm: expected a list of 3 numbers"),
        ({"robot": {"stage_mm": [1.0, 2.0, 99.0]}}, "robot.stage_mm[2]: 99.0 is out of range"),
        ({"intraocular_oct": {"lines_averaged": 0}}, "intraocular_oct.lines_averaged: 0 is out"),
        ({"intraocular_oct": {"n_samples": 100.5}}, "intraocular_oct.n_samples: expected an int"),
        ({"iop": {"noise_mmhg": math.nan}}, "iop.noise_mmhg: nan is out of range"),
        ({"eye": "phantom"}, "eye: expected a table"),
        ({"faults": [{"kind": "meteor", "at_s": 1.0}]}, "faults[0].kind: unknown fault kind"),
        ({"faults": [{"kind": "ascan_nan", "at_s": 1.0, "fraction": 2.0}]},
         "faults[0].fraction: 2.0 is out of range (0..1)"),
        ({"faults": [{"kind": "ascan_nan"}]}, "faults[0].at_s: missing"),
        ({"faults": [{"kind": "ascan_nan", "at_s": 1.0, "gain": 2}]},
         "faults[0].gain: unknown key for fault ascan_nan"),
        ({"eye": {"pupil_diameter_mm": 11.5}}, "eye.pupil_diameter_mm: 11.5 must be smaller"),
        ({"eye": {"capsule_equator_depth_mm": 3.0}}, "eye.capsule_equator_depth_mm"),
        ({"robot": {"inner_loop_bandwidth_hz": 150.0}}, "robot.inner_loop_bandwidth_hz"),
        ({"transpupillary_oct": {"z_actuator_mm": 45.0}}, "transpupillary_oct.z_actuator_mm"),
        ({"transpupillary_oct": {"lateral_step_um": 1.0}}, "transpupillary_oct.lateral_step_um"),
        ({"switch": {"echo_timeout_ms": 2.0}}, "switch.echo_timeout_ms"),
        ({"motion": {"direction": [0.0, 0.0, 0.0]}}, "motion.direction"),
        ({"eye": {"residual_lens_thickness_um": 1500.0}}, "eye.residual_lens_thickness_um"),
        ({"eye": {"limbus_diameter_mm": 14.0}}, "eye.limbus_diameter_mm"),
        ({"eye": {"capsulorhexis_diameter_mm": 9.0}}, "eye.capsulorhexis_diameter_mm"),
    ],
)
def test_bad_values_name_the_key(table: dict, message: str) -> None:
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(table)
    text = str(info.value)
    assert message in text
    assert "\n" not in text


def test_file_errors_are_one_line_scenario_errors(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_scenario(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("seed = \n", encoding="utf-8")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(bad)
    wrong = tmp_path / "wrong.toml"
    wrong.write_text("[eye]\npupil_diameter_mm = 0.0\n", encoding="utf-8")
    with pytest.raises(ScenarioError) as info:
        load_scenario(wrong)
    assert str(info.value) == (f"{wrong}: eye.pupil_diameter_mm: 0.0 is out of range (0.5..12)")


def test_seed_override_and_added_faults() -> None:
    spec = parse_inject("ascan_dropout@2.5:0.5")
    s = load_scenario(None, seed=99, faults=(spec,))
    assert s.seed == 99 and s.faults == (spec,)
    assert load_scenario(None).with_seed(99).with_faults(spec) == s
    with pytest.raises(ScenarioError):
        s.with_seed(-3)


def test_named_streams_are_independent_and_reproducible() -> None:
    s = load_scenario(None)
    a1 = s.rng("intraocular_oct").normal(size=4)
    a2 = s.rng("intraocular_oct").normal(size=4)
    b = s.rng("robot.encoder").normal(size=4)
    np.testing.assert_array_equal(a1, a2)
    assert not np.array_equal(a1, b)
    other = s.with_seed(s.seed + 1).rng("intraocular_oct").normal(size=4)
    assert not np.array_equal(a1, other)
    # The true kinematics are a seeded perturbation of the nominal set.
    t1, t2 = s.true_kinematics(), s.true_kinematics()
    np.testing.assert_array_equal(t1.as_vector(), t2.as_vector())
    err = t1.as_vector() - KinematicParams.nominal().as_vector()
    assert 0 < np.max(np.abs(err)) < 10 * max(s.robot.kinematic_error_length_m,
                                              s.robot.kinematic_error_angle_rad)


# ------------------------------------------------------------ default geometry


def _cornea_depths(s, r_m: float) -> tuple[float, float]:
    e = s.eye
    outer = e.cornea_outer_radius_m - math.sqrt(e.cornea_outer_radius_m**2 - r_m**2)
    inner = e.cornea_thickness_m + e.cornea_inner_radius_m - math.sqrt(
        e.cornea_inner_radius_m**2 - r_m**2)
    return outer, inner


def _workspace(s):
    """Tool axes over a 1-degree grid of (theta1, theta2) with the TRUE robot, in the eye frame.

    Returns the grid, the RCM (eye frame), the far-wall hit points and a mask of poses
    whose shaft passes through the pupil (with the tool radius as clearance) and
    enters the capsule through the capsulorhexis.
    """
    e = s.eye
    oct_from_base = s.robot.true_oct_from_base()
    eye_from_oct = invert_transform(e.true_oct_from_eye())
    t1 = np.deg2rad(np.arange(-85.0, 0.5, 1.0))
    t2 = np.deg2rad(np.arange(-45.0, 45.5, 1.0))
    g1, g2 = np.meshgrid(t1, t2, indexing="ij")
    q = np.stack([g1, g2, np.full_like(g1, 5e-3), np.zeros_like(g1)], axis=-1)
    tool = forward_kinematics(q, s.true_kinematics(), s.robot.stage_m)
    tip = apply_transform(eye_from_oct @ oct_from_base, tool[..., :3, 3])
    axis = tool[..., :3, 2] @ (eye_from_oct @ oct_from_base)[:3, :3].T
    rcm = apply_transform(eye_from_oct @ oct_from_base, np.asarray(s.robot.stage_m))
    clear_m = e.pupil_diameter_m / 2.0 - s.robot.tool_diameter_m / 2.0
    ok = np.ones(g1.shape, dtype=bool)
    for z in (e.iris_front_depth_m, e.iris_back_depth_m):
        t = (z - tip[..., 2]) / axis[..., 2]
        p = tip + t[..., None] * axis
        ok &= np.hypot(p[..., 0], p[..., 1]) < clear_m
    if e.capsule_shape == "lens":  # the true bag, eye frame (docs/scenario.md)
        capsule = EyeModel.from_scenario(s).parameters.lens_capsule_local()
    else:
        capsule = Ellipsoid(np.array([0.0, 0.0, e.capsule_equator_depth_m]),
                            np.array(e.capsule_radii_m))
    t_near, t_far = capsule.ray_intersect(tip.reshape(-1, 3), axis.reshape(-1, 3))
    t_near, t_far = t_near.reshape(g1.shape), t_far.reshape(g1.shape)
    entry = tip + t_near[..., None] * axis
    ok &= np.isfinite(t_far) & (np.hypot(entry[..., 0], entry[..., 1])
                                < e.capsulorhexis_diameter_m / 2.0)
    hit = tip + np.where(ok, t_far, np.nan)[..., None] * axis
    return g1, g2, rcm, hit, ok


@pytest.mark.parametrize("path", [None, DATA / "pig.toml"])
def test_default_rcm_sits_in_the_cornea(path: Path | None) -> None:
    s = load_scenario(path)
    _g1, _g2, rcm, _hit, _ok = _workspace(s)
    r = math.hypot(rcm[0], rcm[1])
    outer, inner = _cornea_depths(s, r)
    assert outer < rcm[2] < inner  # inside the cornea: the incision
    assert 0.5 * s.eye.pupil_diameter_m < r < 0.5 * s.eye.limbus_diameter_m


@pytest.mark.parametrize("path", [None, DATA / "pig.toml"])
def test_default_arm_reaches_posterior_capsule_and_equator(path: Path | None) -> None:
    s = load_scenario(path)
    e = s.eye
    g1, g2, _rcm, hit, ok = _workspace(s)
    deg1, deg2 = np.rad2deg(g1), np.rad2deg(g2)
    limits = JointLimits()
    assert np.all(limits.lower[:2] <= np.array([g1.min(), g2.min()]))
    z = hit[..., 2]
    posterior = ok & (z > e.capsule_equator_depth_m + 0.5e-3)
    equator = ok & (np.abs(z - e.capsule_equator_depth_m) <= 0.5e-3)
    # Paper Sec. VI-C: the cleaning section -60 < theta1 < -40, 0 < theta2 < 20 looks
    # at the posterior capsule through the pupil, and so does the typical pose (-50, 10).
    section = (deg1 >= -60) & (deg1 <= -40) & (deg2 >= 0) & (deg2 <= 20)
    assert posterior[section].mean() > 0.95
    i, j = np.argwhere((deg1 == -50) & (deg2 == 10))[0]
    assert posterior[i, j]
    # Every posterior/equatorial pose needs theta1 within about [-80, -30] deg.
    seen = posterior | equator
    assert deg1[seen].min() >= -80 and deg1[seen].max() <= -30
    # The far half of the equator is seen with |theta2| <= 25 deg over +-45 deg of azimuth.
    az = np.rad2deg(np.arctan2(hit[..., 1], hit[..., 0]))
    narrow = equator & (np.abs(deg2) <= 25)
    assert narrow.any()
    assert az[narrow].min() < -45 and az[narrow].max() > 45
    # Distances RCM -> capsule are a few mm beyond the d3 travel's start: reachable.
    d = np.linalg.norm(hit[seen] - _rcm, axis=-1)
    assert np.all(d < limits.upper[2])
    # The pupillary posterior capsule (r < 2.5 mm) is seen over most of its area.
    pts = hit[posterior][:, :2]
    grid = np.stack(np.meshgrid(np.linspace(-2.5e-3, 2.5e-3, 21),
                                np.linspace(-2.5e-3, 2.5e-3, 21)), axis=-1).reshape(-1, 2)
    grid = grid[np.hypot(grid[:, 0], grid[:, 1]) <= 2.5e-3]
    nearest = np.min(np.linalg.norm(grid[:, None, :] - pts[None, :, :], axis=-1), axis=1)
    assert np.mean(nearest < 0.3e-3) > 0.5


def test_phantom_posterior_pole_within_the_oct_depth_in_air() -> None:
    s = load_scenario(None)
    e, t = s.eye, s.transpupillary_oct
    pole_m = e.capsule_equator_depth_m + e.capsule_thickness_m / 2.0
    optical_m = e.cornea_thickness_m * e.cornea_index + (pole_m - e.cornea_thickness_m) * 1.0
    apex_z = e.eye_position_m[2]
    assert t.z_actuator_m < apex_z  # the cornea apex is inside the window
    assert apex_z + optical_m < t.z_actuator_m + t.depth_range_m


def test_iris_hides_the_equator_and_clears_the_capsule() -> None:
    for s in (load_scenario(None), load_scenario(DATA / "pig.toml")):
        e = s.eye
        r_eq = e.capsule_equatorial_diameter_m / 2.0
        assert e.pupil_diameter_m / 2.0 < r_eq < e.limbus_diameter_m / 2.0
        # The capsule's radius at the iris back face stays inside the pupil.
        if e.capsule_shape == "lens":
            lens = EyeModel.from_scenario(s).parameters.lens_capsule_local()
            rho, z = lens.meridian()
            front = z < 0  # anterior face, pole first when reversed
            depth = e.capsule_equator_depth_m - e.iris_back_depth_m
            order = np.argsort(-z[front])  # depth in front of the equator, ascending
            r_at_iris = float(np.interp(depth, -z[front][order], rho[front][order]))
        else:
            dz = (e.capsule_equator_depth_m - e.iris_back_depth_m) / (e.capsule_thickness_m / 2)
            r_at_iris = r_eq * math.sqrt(max(0.0, 1.0 - dz * dz))
        assert r_at_iris < e.pupil_diameter_m / 2.0


def test_every_key_and_fault_kind_is_documented() -> None:
    from capsule_actors.drivers.sim.faults import FAULT_KINDS
    from capsule_actors.drivers.sim.scenario import _SECTIONS

    doc = (DATA.parents[1] / "docs" / "scenario.md").read_text(encoding="utf-8")
    missing = [f"{section}.{key.name}" for section, (_cls, keys) in _SECTIONS.items()
               for key in keys if f"`{key.name}`" not in doc]
    missing += [kind for kind in FAULT_KINDS if f"`{kind}`" not in doc]
    missing += [f"{kind.name}.{p.name}" for kind in FAULT_KINDS.values() for p in kind.params
                if f"`{p.name}`" not in doc]
    assert missing == []
    for section in _SECTIONS:
        assert f"## [{section}]" in doc


def test_every_valid_scenario_builds_the_optics_eye() -> None:
    """Scenario cross-checks cover the eye model's own validation (no traceback later)."""
    from capsule_actors.drivers.sim.eye import EyeModel

    for table in ({}, {"eye": {"kind": "pig"}},
                  {"eye": {"residual_lens_thickness_um": 1300.0, "medium": "bss"}},
                  {"eye": {"pupil_diameter_mm": 10.9, "capsulorhexis_diameter_mm": 7.9}}):
        EyeModel.from_scenario(scenario_from_dict(table))
