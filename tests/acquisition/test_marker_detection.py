"""ArUco detection: real OpenCV tutorial photos against gold.json, a ChArUco board pose on the
calibration photos, and the split into unique / duplicate / unknown-size detections."""

from __future__ import annotations

import json
from collections import Counter

import cv2
import numpy as np
import pytest

from velvet.acquisition import AcquisitionConfig, MarkerDetection, detect_markers, load_dictionary, make_detector
from velvet.acquisition.charuco import CharucoBoardSpec, estimate_charuco_pose
from velvet.acquisition.detection import split_detections
from velvet.camera import PinholeCamera
from velvet.errors import AcquisitionError

#: gold.json's corners are hand-checked integers, "good to 1 px".
GOLD_TOLERANCE_PX = 1.0
#: The gold corners are the unrefined detector's integers. Sub-pixel refinement (window 0.5 of the
#: module size, the default: 2x closer to the truth on the synthetic renders) moves a few corners of
#: blurred edges by up to ~1.7 px from them (measured: 7 of the grid board's 140 corners and 1 of the
#: single markers' 24 beyond 1 px, none on the ChArUco photos); it must not move any by more than this ...
SUBPIX_MAX_DEVIATION_PX = 2.0
#: ... and keeps at least this fraction of every image's corners within the 1 px gold tolerance.
SUBPIX_WITHIN_GOLD_FRACTION = 0.93
#: The four calibration photos reprojected with the calibration they produced (rms 0.18 px).
CHARUCO_RMS_PX = 0.5
#: Corners of a rendered marker: sub-pixel refinement on a sharp synthetic edge.
RENDERED_CORNER_TOLERANCE_PX = 0.3


def _photos(realdata):
    folder = realdata / "opencv-aruco-photos"
    gold = json.loads((folder / "gold.json").read_text())
    return folder, gold["images"]


def _dictionary(folder, name):
    return load_dictionary(name if name.startswith("DICT_") else folder / name)


def _rgb(path):
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


def _match(found, ids, corners):
    """Max corner deviation per gold marker, matching duplicate ids greedily; None when missing."""
    remaining = list(found)
    out = []
    for marker_id, gold in zip(ids, np.asarray(corners, dtype=np.float64)):
        candidates = [(np.abs(d.corners_px - gold).max(axis=1), d) for d in remaining if d.marker_id == marker_id]
        if not candidates:
            out.append(None)
            continue
        best = min(candidates, key=lambda c: c[0].max())
        remaining.remove(best[1])
        out.append(best[0])
    return out, remaining


@pytest.mark.parametrize("image", ["singlemarkersoriginal.jpg", "gboriginal.png", "choriginal.jpg",
                                   "chocclusion_original.jpg"])
def test_detection_matches_gold(realdata, image):
    folder, gold = _photos(realdata)
    entry = gold[image]
    dictionary = _dictionary(folder, entry["dictionary"])
    picture = _rgb(folder / image)
    # the gold's own method (no refinement): every corner within 1 px, ids exact
    unrefined = detect_markers(picture, make_detector(dictionary, config=AcquisitionConfig(corner_refinement="none")))
    deviations, extra = _match(unrefined, entry["ids"], entry["corners_px"])
    assert all(d is not None for d in deviations) and not extra
    assert max(d.max() for d in deviations) <= GOLD_TOLERANCE_PX
    # the default (sub-pixel) detector: same ids, corners within the stated bounds
    refined = detect_markers(picture, make_detector(dictionary))
    deviations, extra = _match(refined, entry["ids"], entry["corners_px"])
    assert all(d is not None for d in deviations) and not extra
    corner_dev = np.concatenate(deviations)
    assert corner_dev.max() <= SUBPIX_MAX_DEVIATION_PX
    assert np.mean(corner_dev <= GOLD_TOLERANCE_PX) >= SUBPIX_WITHIN_GOLD_FRACTION


def test_diamond_ids_multiset(realdata):
    folder, gold = _photos(realdata)
    entry = gold["diamondmarkers.png"]
    storage = cv2.FileStorage(str(folder / "detector_params.yml"), cv2.FILE_STORAGE_READ)
    params = cv2.aruco.DetectorParameters()
    assert params.readDetectorParameters(storage.root())
    detector = make_detector(_dictionary(folder, entry["dictionary"]),
                             config=AcquisitionConfig(corner_refinement="apriltag"), parameters=params)
    found = detect_markers(_rgb(folder / "diamondmarkers.png"), detector)
    assert Counter(d.marker_id for d in found) == Counter(entry["ids"])


@pytest.mark.parametrize("index", range(4))
def test_charuco_board_pose_reprojects(realdata, index):
    folder = realdata / "opencv-aruco-photos"
    storage = cv2.FileStorage(str(folder / "tutorial_camera_charuco.yml"), cv2.FILE_STORAGE_READ)
    camera = PinholeCamera.from_K(storage.getNode("camera_matrix").mat(), 640, 480,
                                  storage.getNode("distortion_coefficients").mat().ravel())
    spec = CharucoBoardSpec(5, 7, 0.04, 0.02, "DICT_6X6_250")
    pose = estimate_charuco_pose(_rgb(folder / f"img_{index:02d}.jpg"), spec, camera)
    assert len(pose.corner_ids) >= 12
    assert pose.reprojection_rms_px <= CHARUCO_RMS_PX
    assert pose.T_camera_board[2, 3] > 0


def test_charuco_wrong_dictionary_is_a_clear_error(realdata):
    folder = realdata / "opencv-aruco-photos"
    camera = PinholeCamera(640, 480, 452.5, 456.8, 317.7, 277.8)
    with pytest.raises(AcquisitionError, match="corners found"):
        estimate_charuco_pose(_rgb(folder / "img_00.jpg"), CharucoBoardSpec(5, 7, 0.04, 0.02, "DICT_4X4_50"), camera)


def test_rendered_marker_corners_subpixel():
    """A marker drawn at a known, non-integer affine placement is found at the right corners."""
    dictionary = load_dictionary("DICT_4X4_50")
    side = 120
    marker = cv2.aruco.generateImageMarker(dictionary, 7, side, borderBits=1)
    canvas = np.full((320, 400), 255, np.uint8)
    scale, offset = 1.5, np.array([97.3, 61.8])
    A = np.array([[scale, 0.0, offset[0]], [0.0, scale, offset[1]]])
    # the marker image's pixel edges (-0.5 .. side - 0.5) are its outer corners
    warped = cv2.warpAffine(marker, A, (400, 320), flags=cv2.INTER_AREA, borderValue=255)
    canvas = np.minimum(canvas, warped)
    found = detect_markers(canvas, make_detector(dictionary))
    assert [d.marker_id for d in found] == [7]
    src = np.array([[-0.5, -0.5], [side - 0.5, -0.5], [side - 0.5, side - 0.5], [-0.5, side - 0.5]])
    expected = src * scale + offset
    assert np.abs(found[0].corners_px - expected).max() <= RENDERED_CORNER_TOLERANCE_PX


def test_split_detections_duplicates_and_unknown_sizes():
    corners = np.zeros((4, 2))
    found = [MarkerDetection(3, corners), MarkerDetection(5, corners), MarkerDetection(3, corners + 50),
             MarkerDetection(9, corners), MarkerDetection(1, corners)]
    lengths = {1: 0.04, 3: 0.04, 5: 0.05}
    frame = split_detections(4, found, lengths.get)
    assert [d.marker_id for d in frame.detections] == [1, 5]
    assert frame.duplicate_ids == (3,)
    assert frame.unknown_size_ids == (9,)


def test_unknown_dictionary_is_a_clear_error(tmp_path):
    with pytest.raises(AcquisitionError, match="DICT_4X4_51"):
        load_dictionary("DICT_4X4_51")
    (tmp_path / "bad.yml").write_text("%YAML:1.0\nfoo: 1\n")
    with pytest.raises(AcquisitionError, match="bad.yml"):
        load_dictionary(tmp_path / "bad.yml")


#: Marker poses on the real ChArUco photos (no depth) against the board pose: the direction to each
#: marker centre agrees within this (px at fx; measured max 1.0) ...
REAL_RAY_TOL_PX = 1.5
#: ... the range is off by one common factor (the print's true marker size vs the nominal 0.02 m;
#: measured 1.02-1.03) with this spread (measured 0.010-0.017) ...
REAL_RANGE_RATIO_STD = 0.03
#: ... and one of the two planar-ambiguity candidates has the board's normal within this (measured
#: max 8.9 deg on 22 px markers): the flip is there to be settled, which is what depth is for.
REAL_CANDIDATE_NORMAL_DEG = 12.0


@pytest.mark.parametrize("index", range(4))
def test_marker_observations_agree_with_the_charuco_board(realdata, index):
    from velvet import geometry
    from velvet.acquisition import observe_marker

    folder = realdata / "opencv-aruco-photos"
    storage = cv2.FileStorage(str(folder / "tutorial_camera_charuco.yml"), cv2.FILE_STORAGE_READ)
    camera = PinholeCamera.from_K(storage.getNode("camera_matrix").mat(), 640, 480,
                                  storage.getNode("distortion_coefficients").mat().ravel())
    spec = CharucoBoardSpec(5, 7, 0.04, 0.02, "DICT_6X6_250")
    board = spec.board()
    image = _rgb(folder / f"img_{index:02d}.jpg")
    T_camera_board = estimate_charuco_pose(image, spec, camera).T_camera_board
    board_ids = list(board.getIds().ravel())
    rays, ratios = [], []
    found = detect_markers(image, make_detector(load_dictionary("DICT_6X6_250")))
    assert len(found) >= 12
    for detection in found:
        centre_board = np.asarray(board.getObjPoints()[board_ids.index(detection.marker_id)]).reshape(4, 3).mean(0)
        expected = geometry.transform_points(T_camera_board, centre_board[None])[0]
        obs = observe_marker(detection, view=index, length_m=0.02, camera=camera, depth_m=None)
        t = obs.T_camera_marker[:3, 3]
        cos = t @ expected / np.linalg.norm(t) / np.linalg.norm(expected)
        rays.append(np.arccos(np.clip(cos, -1.0, 1.0)) * camera.fx)
        ratios.append(np.linalg.norm(t) / np.linalg.norm(expected))
        normal_errors = [np.degrees(np.arccos(min(1.0, abs(c[:3, 2] @ T_camera_board[:3, 2])))) for c in obs.candidates]
        assert min(normal_errors) <= REAL_CANDIDATE_NORMAL_DEG
    assert max(rays) <= REAL_RAY_TOL_PX
    assert np.std(ratios) <= REAL_RANGE_RATIO_STD
