"""grasp_outcome: a hand-placed pinch on the 14 cm ball holds, bad grasps fail with a reason, determinism."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from velvet.datasets.synth.objects import make_object
from velvet.execution.config import GraspTestConfig
from velvet.execution.grasp_test import PHASES, grasp_outcome
from velvet.execution.objects import ObjectModelError
from velvet.grasping.gripper import VelvetFingersModel
from velvet.mesh import Mesh

MODEL = VelvetFingersModel()
CONFIG = GraspTestConfig()
#: Approach from above: gripper +y (approach) = world -z, +x (closing) = world x.
R_FROM_ABOVE = np.column_stack([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
#: Pinch on the ball: half-open, the fingertips 2 cm above the ball's centre (the fingers clear the
#: ball by ~5 mm there; lower, the straight fingers would cut into it).
PINCH_ALPHA = 0.9
PINCH_TIP_HEIGHT_M = 0.09


@pytest.fixture(scope="module")
def ball() -> Mesh:
    mesh, _ = make_object("ball")  # 14 cm across, resting on its lowest point at z = 0
    return mesh


def _from_above(tip_height_m: float, alpha: float, *, x_m: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R_FROM_ABOVE
    reach = MODEL.joint_y_m + MODEL.finger_length_m * math.sin(alpha)  # palm centre to fingertips
    T[:3, 3] = [x_m, 0.0, tip_height_m + reach]
    return T


def test_a_hand_placed_pinch_on_the_ball_holds_through_lift_hold_and_shake(ball):
    outcome = grasp_outcome(ball, _from_above(PINCH_TIP_HEIGHT_M, PINCH_ALPHA), PINCH_ALPHA, config=CONFIG, name="ball")
    assert outcome.success, outcome.reason
    assert outcome.reason is None and outcome.failed_phase is None
    assert outcome.close.contact and not outcome.close.fully_closed
    assert outcome.slip_m < CONFIG.max_slip_m and outcome.slip_rad < CONFIG.max_slip_rad
    fingers = {link.split("_")[1] for link in outcome.contacts_end.links}
    assert fingers == {"plus", "minus"}  # held between both fingers
    assert set(outcome.phase_times_s) == set(PHASES)
    expected = CONFIG.hold_s + 3 * CONFIG.shake_cycles / CONFIG.shake_frequency_hz
    assert outcome.phase_times_s["hold"] + outcome.phase_times_s["shake"] == pytest.approx(expected, abs=0.02)
    assert outcome.object_mass_kg == pytest.approx(CONFIG.objects.density_kgpm3 * ball.volume())
    json.dumps(outcome.to_dict())  # storable as a grasp outcome


def test_fingers_closing_on_air_beside_the_object_fail(ball):
    T = _from_above(PINCH_TIP_HEIGHT_M, PINCH_ALPHA, x_m=0.25)  # 25 cm to the side of the ball
    outcome = grasp_outcome(ball, T, PINCH_ALPHA, config=CONFIG, name="ball")
    assert not outcome.success
    assert outcome.failed_phase == "close" and "closed on nothing" in outcome.reason
    assert outcome.contacts_end.points == 0


def test_a_grasp_starting_inside_the_object_is_refused(ball):
    outcome = grasp_outcome(ball, _from_above(0.03, PINCH_ALPHA), PINCH_ALPHA, config=CONFIG, name="ball")
    assert not outcome.success and outcome.failed_phase == "setup"
    assert outcome.start_clearance_m < -CONFIG.penetration_tolerance_m
    assert "deep in the object" in outcome.reason


def test_the_outcome_is_deterministic_for_a_seed(ball):
    config = GraspTestConfig(pose_noise_m=0.005, pose_noise_rad=0.05, shake_cycles=1)
    T = _from_above(PINCH_TIP_HEIGHT_M, PINCH_ALPHA)
    runs = [grasp_outcome(ball, T, PINCH_ALPHA, config=config, seed=seed, name="ball").to_dict() for seed in (7, 7, 8)]
    for run in runs:
        run.pop("wall_time_s")
    assert runs[0] == runs[1]
    assert runs[0]["slip_m"] != runs[2]["slip_m"]  # another seed perturbs the grasp differently


def test_an_object_that_cannot_be_simulated_is_named():
    box, _ = make_object("box_flat")
    open_box = Mesh(box.vertices, box.faces[2:])
    with pytest.raises(ObjectModelError, match="'crate'"):
        grasp_outcome(open_box, np.eye(4), 0.5, name="crate")


def test_bad_grasp_parameters_are_refused(ball):
    from velvet.errors import ConfigError

    with pytest.raises(ConfigError, match="alpha_rad 2.0"):
        grasp_outcome(ball, _from_above(PINCH_TIP_HEIGHT_M, PINCH_ALPHA), 2.0, name="ball")
    with pytest.raises(ConfigError, match="rigid"):
        grasp_outcome(ball, 2.0 * np.eye(4), PINCH_ALPHA, name="ball")


def test_a_recorded_test_writes_a_rerun_file_and_gives_the_same_outcome(ball, tmp_path):
    from velvet.viz import RerunRecorder

    T = _from_above(PINCH_TIP_HEIGHT_M, PINCH_ALPHA, x_m=0.25)  # the short one: closes on air
    plain = grasp_outcome(ball, T, PINCH_ALPHA, config=CONFIG, name="ball").to_dict()
    path = tmp_path / "grasp.rrd"
    recorder = RerunRecorder(save_path=path)
    try:
        recorded = grasp_outcome(ball, T, PINCH_ALPHA, config=CONFIG, name="ball", recorder=recorder).to_dict()
    finally:
        recorder.close()
    assert path.stat().st_size > 10_000  # meshes, boxes, poses and signals
    for outcome in (plain, recorded):
        outcome.pop("wall_time_s")
    assert plain == recorded
