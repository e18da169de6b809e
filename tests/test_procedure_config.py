"""The procedure's typed config: one set of defaults, unknown keys refused, old recordings read."""

from __future__ import annotations

import numpy as np
import pytest

from capsule_actors.procedure.config import RETIRED_KEYS, ProcedureConfig, ScanOrder

SETUP = {"oct_from_base_guess": np.eye(4).ravel().tolist(), "fov_min_m": [-5e-3, -5e-3, 10e-3],
         "fov_max_m": [5e-3, 5e-3, 19.4e-3], "cornea_index": 1.376}


def test_defaults_are_the_ones_the_runs_use() -> None:
    cfg = ProcedureConfig.from_dict(SETUP)
    assert cfg.registration_poses == 12  # the wiring's full-run value (was 20 in the step)
    assert cfg.scan_order is ScanOrder.TSP
    assert cfg.cleaning_max_s is None and cfg.z_actuator_range_m is None


def test_the_wiring_config_converts() -> None:
    from capsule_actors.drivers.sim.scenario import load_scenario

    from capsule_actors.wiring import RunOptions, procedure_config

    for quick in (False, True):
        raw = procedure_config(load_scenario(None, seed=3), RunOptions(seed=3, quick=quick))
        cfg = ProcedureConfig.from_dict(raw)
        assert cfg.registration_poses == raw["registration_poses"]
        assert cfg.fov_min_m == tuple(raw["fov_min_m"])


@pytest.mark.parametrize(("key", "value", "says"), [
    ("registration_pose", 12, "registration_pose"),  # a typo is not silently ignored
    ("registration_poses", "12", "registration_poses"),
    ("scan_order", "spiral", "scan_order"),
    ("skip", ["teleport"], "teleport"),
])
def test_bad_keys_are_refused_naming_them(key: str, value: object, says: str) -> None:
    with pytest.raises(ValueError, match=says):
        ProcedureConfig.from_dict({**SETUP, key: value})


def test_a_setup_field_has_no_default() -> None:
    with pytest.raises(ValueError, match="cornea_index"):
        ProcedureConfig.from_dict({k: v for k, v in SETUP.items() if k != "cornea_index"})


def test_retired_keys_of_old_recordings_are_dropped() -> None:
    assert "available_steps" in RETIRED_KEYS
    cfg = ProcedureConfig.from_dict({**SETUP, "available_steps": ["registration"]})
    assert cfg == ProcedureConfig.from_dict(SETUP)


def _actor_with_joints():
    from capsule_actors.actors.procedure import Procedure

    from capsule_actors.messages import JointState

    p = Procedure(SETUP)
    p.ctx.js = JointState(stamp_ns=0, theta1_rad=0.0, theta2_rad=0.0, d3_m=0.0, theta4_rad=0.0)
    return p


def test_a_script_that_never_waits_fails_at_the_bound() -> None:
    from capsule_actors.actors.steps import MAX_IMMEDIATE_WAITS
    from capsule_actors.actors.steps.context import Wait

    def script(n: int):
        for _ in range(n):
            yield (Wait.JOINTS,)  # resolves at once: a joint state is in
        yield (Wait.MOTION, 99)  # needs a message
        return True, "", {}

    p = _actor_with_joints()
    p.script = script(MAX_IMMEDIATE_WAITS)
    p._advance(None)  # as many immediate waits as the bound allows: fine
    assert p.waiting == (Wait.MOTION, 99)
    p = _actor_with_joints()
    p.script = script(MAX_IMMEDIATE_WAITS + 1)
    with pytest.raises(AssertionError, match="never waits"):
        p._advance(None)
