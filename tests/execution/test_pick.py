"""The Fig. 4 pipeline in simulation: a seeded pick is deterministic, `velvet clear` clears a small table, bad input.

The database is real (SQLite in a tmp dir): two synthetic objects' meshes, pinch grasps planned by the
planner at a small count, feature models trained from rendered views; everything runs the real modules
(recognition on the wrist camera's rendered frames, IK, OMPL, pybullet).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial import cKDTree

from velvet.cli import main
from velvet.datasets.synth.objects import make_object
from velvet.db import GraspRecord, ModelDatabase
from velvet.execution.objects import ObjectModelError
from velvet.execution.pick import (POSE_GRID, ClearConfig, PickConfig, PickError, load_table_objects, may_pick,
                                   open_session, perturb_pose, snap_pose)
from velvet.execution.scene import CellConfig, SceneError, TableObject, build_cell, seeded_table
from velvet.geometry import from_rotvec, invert, rotation_angle
from velvet.mesh import Mesh
from velvet.recognition import FORMAT_VERSION, MODEL_KIND, RecognitionError, TrainingConfig, render_mesh_views, \
    train_feature_model

#: Pinch grasps planned per test object: enough that one of the ranked is feasible from the look pose.
GRASPS = 4
#: Rendered training views per object (the recognition tests' 10 see every side once).
TRAINING_VIEWS = 10
#: Out of the look camera's view (x < -0.45 m is not in the image from the look pose for these objects'
#: heights) and away from the bin side.
HIDDEN_XY = (-0.48, -0.30)


@pytest.fixture(scope="module")
def database(tmp_path_factory):
    from velvet.grasping.planner import plan_grasps

    path = tmp_path_factory.mktemp("pick") / "objects.db"
    with ModelDatabase.open(path, create=True) as db:
        for name in ("box_flat", "box_tall"):
            mesh, texture = make_object(name)
            db.add_object(name, mesh, provenance={"source": "tests", "synth_model": name})
            result = plan_grasps(mesh, "pinch", rng=np.random.default_rng(0), count=GRASPS, name=name)
            assert result.grasps, result.reasons
            db.add_grasps(name, [g.to_record() for g in result.grasps], planner_config={"source": "tests"},
                          mesh_sha256=db.get_object(name).mesh_sha256)
            config = TrainingConfig(mesh_views=TRAINING_VIEWS)
            model = train_feature_model(name, mesh, render_mesh_views(mesh, texture, config=config), config=config)
            db.add_feature_model(name, kind=MODEL_KIND, data=model.to_bytes(), config={}, format_version=FORMAT_VERSION)
        # the same box without grasps, and one with grasps but no feature model
        mesh, _ = make_object("box_flat")
        db.add_object("no_grasps", mesh, provenance={"source": "tests"})
        db.add_object("no_model", mesh, provenance={"source": "tests"})
        grasp = db.grasps("box_flat")[0]
        db.add_grasps("no_model", [GraspRecord("pinch", grasp.T_object_gripper, grasp.alpha_rad, grasp.energy)],
                      planner_config={"source": "tests"}, mesh_sha256=db.get_object("no_model").mesh_sha256)
    return path


def _pose(mesh: Mesh, x: float, y: float, yaw: float) -> np.ndarray:
    return from_rotvec(np.array([0.0, 0.0, yaw]), np.array([x, y, 0.70 - mesh.vertices[:, 2].min()]))


def _flat_box_session(database, x: float, y: float):
    """(a session on a table with just the flat box at (x, y), the box's mesh); close ``session.cell``."""
    with ModelDatabase.open(database, readonly=True) as db:
        objects = load_table_objects(db, ["box_flat"])
        session = open_session(db, ["box_flat"], [_pose(objects[0].mesh, x, y, 0.0)], rng=np.random.default_rng(0),
                               table_objects=objects)
    return session, objects[0].mesh


def _run(database, seed: int) -> dict:
    config = PickConfig()
    with ModelDatabase.open(database, readonly=True) as db:
        objects = load_table_objects(db, ["box_flat", "box_tall"])
        # the tall box at a seeded pose (in view), the flat one out of the camera's view
        seeded = seeded_table([("box_tall", objects[1].mesh)], rng=np.random.default_rng(1),
                              config=CellConfig(region_y_m=(-0.2, 0.2)))
        poses = [_pose(objects[0].mesh, *HIDDEN_XY, 0.0), seeded[0]]
        session = open_session(db, ["box_flat", "box_tall"], poses, config=config, rng=np.random.default_rng(seed),
                               table_objects=objects)
    with session.cell:
        result = session.clear(config=ClearConfig(pick=config, max_looks=2))
        final_q = session.arm.joint_positions()
    report = result.report()
    for pick in report["picks"]:
        del pick["wall_s"], pick["timings_s"]
    return {"report": {k: v for k, v in report.items() if k not in ("timings_s", "wall_s", "realtime_factor")},
            "q": final_q}


def test_a_seeded_pick_is_deterministic_and_a_recognition_miss_is_reported(database):
    # The tall box in view is picked (its pinches hold; the flat box's, pinched at its top edges, hold only
    # now and then: until 2026-12-24 this test picked the flat box, at a seed that happened to retrieve it).
    first, second = _run(database, 2), _run(database, 2)
    assert first["report"] == second["report"]
    np.testing.assert_array_equal(first["q"], second["q"])
    report = first["report"]
    assert report["retrieved"] == ["box_tall"]
    # the hidden box was never seen: reported, and the run went on with what was found
    assert report["never_detected"] == ["box_flat"] and report["remaining"] == ["box_flat"]
    assert report["attempts"] >= 1 and report["successes"] == 1
    pick = report["picks"][-1]
    assert pick["attempt"]["success"] and pick["attempt"]["detection_position_error_m"] < 0.01


#: `velvet clear` in a fresh interpreter (the CLI's own entry point).
CLI = "import sys; from velvet.cli import main; sys.exit(main(sys.argv[1:]))"


def _without_wall_times(report: dict) -> dict:
    out = {k: v for k, v in report.items() if k not in ("timings_s", "wall_s", "realtime_factor", "db")}
    out["picks"] = [{k: v for k, v in pick.items() if k not in ("timings_s", "wall_s")} for pick in report["picks"]]
    return out


def test_velvet_clear_clears_a_small_table_the_same_in_two_processes(database, tmp_path):
    # Two fresh processes with different hash seeds (string hashing, set order) run the same seeded clear
    # side by side. Seed 3 is the table whose outcome flipped between 0 and 1 objects retrieved from one
    # process to the next while the pipeline used recognition's poses as they came: Open3D's ICP returns
    # last-bit different poses from call to call (pick.snap_pose's docstring has the figures).
    runs = []
    for hash_seed in ("0", "1"):
        report = tmp_path / f"clear_{hash_seed}.json"
        env = dict(os.environ, PYTHONHASHSEED=hash_seed)
        process = subprocess.Popen([sys.executable, "-c", CLI, "clear", "--db", str(database), "--objects",
                                    "box_flat,box_tall", "--seed", "3", "--max-looks", "2", "--report", str(report)],
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        runs.append((process, report))
    outcomes = []
    for process, report_path in runs:
        out, err = process.communicate(timeout=600)
        assert process.returncode in (0, 1), err
        outcomes.append((process.returncode, out, json.loads(report_path.read_text())))
    (status, out, report), (status_2, _, report_2) = outcomes
    assert _without_wall_times(report) == _without_wall_times(report_2)
    assert status == status_2
    # every object is accounted for, and the exit status says whether the table was cleared
    accounted = report["retrieved"] + report["remaining"] + report["knocked_off"]
    assert sorted(accounted) == ["box_flat", "box_tall"]
    assert status == (0 if not report["remaining"] and not report["knocked_off"] else 1), out
    assert report["successes"] == len(report["retrieved"])
    assert report["attempts"] >= max(1, report["successes"] + report["drops"])
    assert report["stop_reason"] in ("clear", "gave_up", "max_looks")
    for pick in report["picks"]:
        assert set(pick["timings_s"]) == {"perception", "ranking", "ik", "planning", "execution"}
        for rejection in pick["rejected"]:
            assert rejection["reason"] and rejection["message"]
    assert report["sim_time_s"] > 0
    assert f"{report['successes']} of 2 placed" in out
    # what the camera rendered, and how far the look pose stepped back for the 22 cm box
    assert report["camera_appearance"] == {"box_flat": "synthetic generator texture",
                                           "box_tall": "synthetic generator texture"}
    assert report["look_pose"]["step_back_m"] > 0 and report["look_pose"]["nearest_depth_m"] >= 0.55
    # the convex decompositions are kept beside the database for the next run
    assert len(list((database.parent / f"{database.name}.convex").glob("convex_*.npz"))) == 2


def test_poses_that_differ_in_their_last_bits_snap_to_one():
    rng = np.random.default_rng(0)
    for _ in range(200):
        T = from_rotvec(rng.normal(size=3) * 2.0, rng.normal(size=3))
        nudged = T.copy()
        nudged[:3] += rng.normal(size=(3, 4)) * 1e-16
        snapped = snap_pose(T)
        np.testing.assert_array_equal(snapped, snap_pose(nudged))
        assert np.abs(snapped - T).max() < 3 * POSE_GRID
        R = snapped[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-15)
        assert np.linalg.det(R) > 0
    # a yaw of a half turn (near which a rotation angle would amplify the noise) snaps the same
    half = from_rotvec(np.array([0.0, 0.0, math.pi]))
    nudged = half.copy()
    nudged[0, 1] += 2e-19
    np.testing.assert_array_equal(snap_pose(half), snap_pose(nudged))


def _measured_fraction(session, label: int) -> tuple[float, float]:
    """(fraction of the object's pixels with a depth measurement, nearest measured depth) from the arm's pose."""
    frame = session.cell.camera().capture(rng=np.random.default_rng(0))
    pixels = frame.label == label
    measured = frame.depth_m[pixels] > 0
    return float(measured.mean()), float(frame.depth_m[pixels][measured].min()) if measured.any() else math.inf


def test_the_look_pose_steps_back_until_a_tall_object_is_beyond_the_minimum_range(database):
    from velvet.execution.kinematics import solve_ik
    from velvet.geometry import look_at

    config = PickConfig()
    with ModelDatabase.open(database, readonly=True) as db:
        objects = load_table_objects(db, ["box_tall"])
        mesh = objects[0].mesh
        # the tall box (22 cm) at the placement region's edge nearest to the camera
        near = CellConfig().region_x_m[0]
        session = open_session(db, ["box_tall"], [_pose(mesh, near, 0.0, 0.0)], config=config,
                               rng=np.random.default_rng(0), table_objects=objects)
    with session.cell:
        look = session.look_pose
        assert look.step_back_m > 0 and look.nearest_depth_m >= look.min_depth_m == 0.5 + config.look_depth_margin_m
        np.testing.assert_allclose(session.arm.T_world_base @ _fk(session), session.T_look, atol=1e-3)
        stepped, nearest_stepped = _measured_fraction(session, 1)
        # from the configured nearest pose the box's top is nearer than the Xtion's 0.5 m: no depth there
        top = session.world.table_top_z_m
        T_near = look_at(np.array(config.look_eye_m) + [0, 0, top], np.array(config.look_target_m) + [0, 0, top])
        ik = solve_ik(session.arm, T_near @ invert(session.cell.config.camera.camera_pose()),
                      rng=np.random.default_rng(0))
        assert ik.success, ik.message
        session.arm.set_joints(ik.q)
        unstepped, _ = _measured_fraction(session, 1)
    assert stepped > 0.9 and nearest_stepped >= 0.5, (stepped, nearest_stepped)
    assert unstepped < stepped - 0.2, (unstepped, stepped)


def _fk(session):
    from velvet.execution.kinematics import fk_gripper

    return fk_gripper(session.arm.config, session.arm.joint_positions())


def test_a_look_pose_that_cannot_step_back_far_enough_is_refused():
    from velvet.datasets.synth.generate import xtion_camera
    from velvet.execution.pick import choose_look_pose

    eye, target = np.array([-0.35, 0.0, 1.3]), np.array([0.0, 0.0, 0.7])
    volume = dict(volume_min_m=np.array([-0.2, -0.3, 0.7]), volume_max_m=np.array([0.2, 0.3, 0.95]))
    chosen = choose_look_pose(eye, target, camera=xtion_camera(), min_depth_m=0.55, step_m=0.01, max_step_back_m=0.5,
                              **volume)
    assert 0 < chosen.step_back_m <= 0.5 and chosen.nearest_depth_m >= 0.55
    # one step less leaves part of the volume nearer than the range
    back = (eye - target) / np.linalg.norm(eye - target)
    fewer = choose_look_pose(eye + (chosen.step_back_m - 0.01) * back, target, camera=xtion_camera(), min_depth_m=0.0,
                             step_m=0.01, max_step_back_m=0.0, **volume)
    assert fewer.nearest_depth_m < 0.55 <= chosen.nearest_depth_m
    with pytest.raises(PickError, match="no look pose within 0.05 m.*look_eye_m"):
        choose_look_pose(eye, target, camera=xtion_camera(), min_depth_m=0.55, step_m=0.01, max_step_back_m=0.05,
                         **volume)


def test_an_unreachable_object_is_reported_infeasible_for_every_candidate(database):
    session, mesh = _flat_box_session(database, 0.0, 0.0)
    with session.cell:
        # a detection 1.1 m from the arm's base: beyond its reach
        far = _pose(mesh, 0.55, 0.0, 0.0)
        result = session.pick("box_flat", far)
        assert result.attempt is None
        assert len(result.rejected) == GRASPS
        assert all(r.reason in ("no_ik", "pregrasp_no_ik") for r in result.rejected), result.rejected
        assert [r.rank for r in result.rejected] == list(range(GRASPS))


def test_an_empty_table_is_nothing_to_do(database, tmp_path, capsys):
    report_path = tmp_path / "empty.json"
    assert main(["clear", "--db", str(database), "--objects", "", "--report", str(report_path)]) == 0
    assert "nothing to do" in capsys.readouterr().out
    report = json.loads(report_path.read_text())
    assert report["nothing_to_do"] and report["attempts"] == 0 and report["looks"] == 1


def test_objects_without_grasps_or_feature_models_say_how_to_make_them(database, capsys):
    with ModelDatabase.open(database, readonly=True) as db:
        with pytest.raises(PickError, match=r"velvet plan --db .* --object no_grasps"):
            open_session(db, ["no_grasps"], [np.eye(4)], rng=np.random.default_rng(0))
        with pytest.raises(RecognitionError, match=r"velvet train"):
            open_session(db, ["no_model"], [np.eye(4)], rng=np.random.default_rng(0))
    assert main(["pick", "--db", str(database), "--object", "no_grasps"]) == 2
    assert "velvet plan" in capsys.readouterr().err


def test_a_mesh_that_cannot_be_simulated_is_named():
    mesh, _ = make_object("box_flat")
    open_mesh = Mesh(mesh.vertices, mesh.faces[:-4])  # four triangles short of closed
    with build_cell() as cell, pytest.raises(ObjectModelError, match="'holey_box'"):
        cell.add(TableObject("holey_box", open_mesh), np.eye(4))


def test_seeded_tables_do_not_overlap_and_refuse_what_does_not_fit():
    config = CellConfig()
    meshes = [(name, make_object(name)[0]) for name in ("box_flat", "box_tall", "ball")]
    poses = seeded_table(meshes, rng=np.random.default_rng(7), config=config)
    assert len(poses) == 3
    footprints = [(T @ np.c_[m.vertices, np.ones(len(m.vertices))].T).T[:, :3] for (_, m), T in zip(meshes, poses)]
    for points in footprints:
        assert abs(points[:, 2].min() - config.world.table_height_m) < 1e-9  # standing on the table
    for i in range(3):
        for j in range(i + 1, 3):
            # every vertex lies in its object's bounding circle, and the circles keep the clearance
            gap = cKDTree(footprints[j][:, :2]).query(footprints[i][:, :2])[0].min()
            assert gap >= config.clearance_m - 1e-9
    again = seeded_table(meshes, rng=np.random.default_rng(7), config=config)
    np.testing.assert_array_equal(np.array(poses), np.array(again))
    with pytest.raises(SceneError, match="do not fit"):  # a region of one point holds one object
        seeded_table(meshes, rng=np.random.default_rng(0), config=CellConfig(region_x_m=(0.0, 0.0),
                                                                             region_y_m=(0.0, 0.0)))


def test_pose_noise_moves_and_turns_by_exactly_the_amount():
    rng = np.random.default_rng(0)
    T = from_rotvec(np.array([0.3, -0.2, 1.0]), np.array([0.1, 0.2, 0.9]))
    for _ in range(5):
        moved = perturb_pose(T, distance_m=0.01, angle_rad=math.radians(5.0), rng=rng)
        delta = invert(T) @ moved
        assert abs(np.linalg.norm(delta[:3, 3]) - 0.01) < 1e-12
        assert abs(rotation_angle(delta[:3, :3]) - math.radians(5.0)) < 1e-9


def test_the_wrist_camera_renders_the_full_resolution_scan_mesh_when_the_database_points_to_it(tmp_path, caplog):
    import hashlib

    from velvet.execution.scene import camera_appearance

    full, _ = make_object("ball")
    colors = np.random.default_rng(0).integers(0, 255, (len(full.vertices), 3))
    full = Mesh(full.vertices, full.faces, colors)
    box, _ = make_object("box_flat")  # stands in for the decimated mesh the simulation collides with
    stored = Mesh(box.vertices, box.faces, np.full((len(box.vertices), 3), 200))
    full_path = tmp_path / "scanned.full.ply"
    full_path.write_bytes(full.to_ply_bytes())
    metrics = {"mesh": {"full_resolution": {"faces": len(full.faces), "path": str(full_path),
                                            "sha256": hashlib.sha256(full_path.read_bytes()).hexdigest()}}}
    with ModelDatabase.open(tmp_path / "scan.db", create=True) as db:
        # the recording the scan was fused from is gone: no view texture, the vertex colours instead (and a warning)
        T_object_camera = np.eye(4)
        T_object_camera[2, 3] = 0.6
        db.store_scan("scanned", stored, dataset=str(tmp_path / "moved_recording"), config={}, metrics=metrics,
                      provenance={}, view_poses={0: T_object_camera})
        db.add_object("plain", stored, provenance={})
        mesh, texture, what = camera_appearance(db, "scanned")
        assert mesh is not None and len(mesh.faces) == len(full.faces) and "full-resolution" in what
        assert len(texture.face_uv) == len(mesh.faces) and "vertex colours" in what
        assert "moved_recording" in caplog.text and "cannot be read" in caplog.text
        # an object that was not scanned: its stored mesh's vertex colours
        mesh, texture, what = camera_appearance(db, "plain")
        assert mesh is None and len(texture.face_uv) == len(stored.faces) and what.startswith("stored mesh")
        # a full-resolution file that changed since the scan is not used (and the user is told)
        full_path.write_bytes(Mesh(full.vertices * 2.0, full.faces, colors).to_ply_bytes())
        mesh, _, what = camera_appearance(db, "scanned")
        assert mesh is None and what.startswith("stored mesh")
        assert "SHA-256 differs" in caplog.text


def test_the_carry_drops_beside_the_table_and_keeps_the_grippers_tilt(database):
    # A side grasp's gripper (approach along world +x, tilted 90 deg from the top-down drop pose) over the
    # table: the carry's swing of the base joint ends beside the table with the same tilt.
    from velvet.execution.kinematics import fk_gripper, solve_ik

    session, _ = _flat_box_session(database, *HIDDEN_XY)
    with session.cell:
        # columns: the closing axis (gripper x) along world z, the approach (gripper y) along world +x
        R_side = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R_side, [0.10, 0.05, 0.70 + 0.30]
        ik = solve_ik(session.arm, T, rng=np.random.default_rng(0), config=session.config.ik)
        assert ik.success, ik.message
        swing = session._drop_swing(ik.q)
        assert swing is not None
        q = ik.q.copy()
        q[0] += swing
        T_drop = session.arm.T_world_base @ fk_gripper(session.arm.config, q)
        half = 0.5 * np.array(session.world.config.table_size_m[:2])
        beyond = np.abs(T_drop[:2, 3]) - half
        assert beyond.max() >= session.config.drop_margin_m - 1e-9, T_drop[:3, 3]
        # a turn about the vertical base axis: the approach axis keeps its angle to gravity
        assert T_drop[2, 1] == pytest.approx(T[2, 1], abs=1e-6)
        assert T_drop[2, 3] == pytest.approx(T[2, 3], abs=1e-3)


def test_an_object_without_a_feasible_grasp_is_tried_again_only_after_the_table_changed():
    args = {"failures": {"drum": 1}, "max_attempts": 3}
    # no feasible grasp with 2 attempts executed on the table: not again until a third one has been
    assert not may_pick("drum", blocked_at={"drum": 2}, executed=2, **args)
    assert may_pick("drum", blocked_at={"drum": 2}, executed=3, **args)
    assert may_pick("keg", blocked_at={"drum": 2}, executed=2, **args)
    # and never beyond the attempts per object
    assert not may_pick("drum", blocked_at={}, executed=9, failures={"drum": 3}, max_attempts=3)


def test_a_lift_that_would_leave_the_arms_reach_is_drawn_in_towards_the_base(database):
    # A top-down gripper whose wrist is 2 cm inside the far reach shell, 0.4 m above the shoulder: straight up
    # by lift_m the wrist would be beyond reach; the lift tilted towards the base stays within it.
    from dataclasses import replace

    from velvet.execution.kinematics import fk_gripper, solve_ik, wrist_reach_bounds, wrist_reach_m

    session, _ = _flat_box_session(database, *HIDDEN_XY)
    with session.cell:
        arm, c = session.arm, session.config
        far = wrist_reach_bounds(arm.config)[1]
        base = arm.T_world_base[:3, 3]
        T = np.eye(4)
        T[:3, :3] = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # approach (y) down
        T[:3, 3] = [base[0] + 0.3, base[1], 0.0]
        # the wrist (the flange's origin less flange_m along its z) 0.4 m above the shoulder, then outwards
        # until it is 2 cm inside the shell
        T_base_flange = invert(arm.T_world_base) @ T @ invert(arm.config.T_flange_gripper)
        wrist_z = T_base_flange[2, 3] - arm.config.flange_m * T_base_flange[2, 2]
        T[2, 3] += 0.4 - (wrist_z - arm.config.shoulder_height_m)
        T[0, 3] += np.sqrt((far - 0.02) ** 2 - 0.4 ** 2) - np.sqrt(wrist_reach_m(arm, T) ** 2 - 0.4 ** 2)
        assert wrist_reach_m(arm, T) == pytest.approx(far - 0.02, abs=1e-6)
        T_up = T.copy()
        T_up[2, 3] += c.lift_m
        assert wrist_reach_m(arm, T_up) > far + 0.015
        ik = solve_ik(arm, T, rng=np.random.default_rng(0), config=c.ik)
        assert ik.success, ik.message
        arm.set_joints(ik.q)
        checker = session._checker(obstacles=[])
        lift = session._lift(checker)
        assert lift.success, lift.message
        T_end = arm.T_world_base @ fk_gripper(arm.config, lift.path[-1])
        assert T_end[2, 3] - T[2, 3] == pytest.approx(c.lift_m, abs=c.lift_tolerance_m)
        drawn_in = np.hypot(*(T[:2, 3] - base[:2])) - np.hypot(*(T_end[:2, 3] - base[:2]))
        assert drawn_in > c.lift_m * np.tan(np.radians(min(c.lift_tilts_deg))) - c.lift_tolerance_m
        session.config = replace(c, lift_tilts_deg=())
        assert not session._lift(checker).success


def test_upright_symmetries_turn_grasps_about_the_vertical_axis_only():
    from velvet.datasets.synth.objects import object_symmetries
    from velvet.execution.pick import upright_symmetry_transforms

    # the drum: 12 turns about z (its half turn about x would put a grasp under the table)
    drum = upright_symmetry_transforms(object_symmetries("drum"), turns=12)
    assert len(drum) == 12
    angles = sorted(math.degrees(math.atan2(T[1, 0], T[0, 0])) % 360 for T in drum)
    np.testing.assert_allclose(angles, np.arange(0, 360, 30), atol=1e-9)
    assert all(np.allclose(T[:3, 2], [0, 0, 1]) and np.allclose(T[:3, 3], 0) for T in drum)
    # a box: the identity and its half turn about z; the ball: one vertical axis of its three
    box = upright_symmetry_transforms(object_symmetries("box_flat"), turns=12)
    assert len(box) == 2
    mesh, _ = make_object("box_flat")
    turned = mesh.vertices @ box[1][:3, :3].T + box[1][:3, 3]
    assert cKDTree(mesh.vertices).query(turned)[0].max() < 1e-9  # the shape onto itself
    assert len(upright_symmetry_transforms(object_symmetries("ball"), turns=12)) == 12
    assert len(upright_symmetry_transforms(object_symmetries("drum"), turns=1)) == 1
    with pytest.raises(ValueError, match="turns"):
        upright_symmetry_transforms(object_symmetries("drum"), turns=0)
