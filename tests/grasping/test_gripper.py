"""The Velvet Fingers planning model: kinematics, contacts, URDF (loaded in pybullet)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from velvet.grasping.gripper import (FINGER_NAMES, VelvetFingersModel, box_corners, collision_boxes,
                                     contact_set, contacts_gripper, link_frames, samples_gripper,
                                     surface_samples, urdf_text)

#: pybullet keeps parts of the URDF's joint frames in single precision (relative 1.2e-7): on
#: 0.1 m links that is ~1e-8 m; 1e-6 m / 1e-6 still catches any wrong offset, axis or sign.
FRAME_TOLERANCE_M = 1e-6
ROTATION_TOLERANCE = 1e-6

MODEL = VelvetFingersModel()


def test_vf2_dimensions_give_the_documented_openings():
    # NOTES.md: max tip-to-tip opening ~0.30 m, closed gap ~3 mm.
    assert MODEL.max_opening_m() == pytest.approx(2 * (0.016 + 0.135), abs=1e-12)
    assert MODEL.closed_gap_m() == pytest.approx(0.003, abs=1e-12)


def test_link_frames_follow_the_symmetric_opening():
    for alpha in (0.0, 0.4, math.pi / 2):
        frames = link_frames(MODEL, alpha)
        for sign in (1, -1):
            name = FINGER_NAMES[sign]
            T = frames[f"{name}_proximal"]
            np.testing.assert_allclose(T[:3, 3], [sign * 0.016, MODEL.joint_y_m, 0.0], atol=1e-15)
            # Finger axis (local +x) points sideways at alpha = 0 and along the approach when closed.
            np.testing.assert_allclose(T[:3, 0], [sign * math.cos(alpha), math.sin(alpha), 0.0], atol=1e-12)
            tip = frames[f"{name}_distal"] @ np.array([MODEL.distal_length_m, 0, 0, 1])
            expected_tip = T[:3, 3] + MODEL.finger_length_m * T[:3, 0]
            np.testing.assert_allclose(tip[:3], expected_tip, atol=1e-12)
        # Mirror symmetry about the y-z plane.
        plus, minus = frames["finger_plus_distal"], frames["finger_minus_distal"]
        np.testing.assert_allclose(plus[:3, 3] * [-1, 1, 1], minus[:3, 3], atol=1e-12)


def test_contacts_sit_on_the_belts_with_inward_normals():
    alpha = np.array([0.3, 1.2])
    frames = [link_frames(MODEL, a) for a in alpha]
    for flavour in ("pinch", "envelope"):
        contacts = contact_set(MODEL, flavour)
        points, normals = contacts_gripper(MODEL, contacts, alpha)
        np.testing.assert_allclose(np.linalg.norm(normals, axis=-1), 1.0, atol=1e-12)
        for m, a in enumerate(alpha):
            for c, sign in enumerate(contacts.finger_sign):
                if sign == 0:  # palm contact between the finger roots, facing the approach
                    np.testing.assert_allclose(points[m, c], [0, MODEL.joint_y_m, 0])
                    np.testing.assert_allclose(normals[m, c], [0, 1, 0])
                    continue
                T = frames[m][f"{FINGER_NAMES[sign]}_proximal"]
                local = np.linalg.solve(T, np.append(points[m, c], 1.0))[:3]
                assert local[1] == pytest.approx(MODEL.belt_inset_m, abs=1e-12)  # on the belt surface
                np.testing.assert_allclose(T[:3, 1], normals[m, c], atol=1e-12)  # facing the other finger
                # Inward: towards the gripper's mid-plane x = 0 (the other finger's side) or the approach.
                assert normals[m, c] @ np.array([-sign, 0, 0]) >= -1e-12
    pinch = contact_set(MODEL, "pinch")
    assert pinch.on_distal.all() and len(pinch) == 4
    envelope = contact_set(MODEL, "envelope")
    assert not envelope.on_distal.any() and len(envelope) == 5


def test_legality_samples_lie_on_the_collision_boxes():
    alpha = np.array([0.7])
    frames = link_frames(MODEL, 0.7)
    boxes = collision_boxes(MODEL)
    for samples in (surface_samples(MODEL, spacing_m=0.01), box_corners(MODEL)):
        points = samples_gripper(MODEL, samples, alpha)[0]
        on_some_face = np.zeros(len(points), bool)
        for box in boxes:
            T = frames[box.link]
            local = (points - T[:3, 3]) @ T[:3, :3] - np.array(box.center_link)
            excess = np.abs(local) - np.array(box.half_extents)
            on_some_face |= (excess.max(axis=1) < 1e-9) & (np.abs(excess).min(axis=1) < 1e-9)
        assert on_some_face.all()


def test_urdf_loads_in_pybullet_and_matches_forward_kinematics(tmp_path):
    pybullet = pytest.importorskip("pybullet")
    path = tmp_path / "velvet_fingers.urdf"
    path.write_text(urdf_text(MODEL))
    client = pybullet.connect(pybullet.DIRECT)
    try:
        body = pybullet.loadURDF(str(path), useFixedBase=True, physicsClientId=client)
        joints = {pybullet.getJointInfo(body, j, physicsClientId=client)[1].decode():
                  j for j in range(pybullet.getNumJoints(body, physicsClientId=client))}
        links = {pybullet.getJointInfo(body, j, physicsClientId=client)[12].decode(): j for j in joints.values()}
        assert len(joints) == 8  # per finger: proximal, distal, two belts
        types = {name: pybullet.getJointInfo(body, j, physicsClientId=client)[2] for name, j in joints.items()}
        assert types["finger_plus_proximal_belt_joint"] == pybullet.JOINT_PRISMATIC
        assert types["finger_minus_distal_joint"] == pybullet.JOINT_REVOLUTE
        for alpha, distal, belt in ((0.0, 0.0, 0.0), (0.6, 0.0, 0.005), (1.4, 0.5, -0.01)):
            for name, j in joints.items():
                value = alpha if name.endswith("proximal_joint") else distal if name.endswith("distal_joint") else belt
                pybullet.resetJointState(body, j, value, physicsClientId=client)
            expected = link_frames(MODEL, alpha, distal_rad=distal, belt_m=belt)
            for link, index in links.items():
                state = pybullet.getLinkState(body, index, computeForwardKinematics=True, physicsClientId=client)
                position, quat_xyzw = np.array(state[4]), state[5]
                R = np.array(pybullet.getMatrixFromQuaternion(quat_xyzw)).reshape(3, 3)
                np.testing.assert_allclose(position, expected[link][:3, 3], atol=FRAME_TOLERANCE_M)
                np.testing.assert_allclose(R, expected[link][:3, :3], atol=ROTATION_TOLERANCE)
    finally:
        pybullet.disconnect(client)
