"""ChArUco board pose (cv2.aruco.CharucoDetector, OpenCV 5): a check of detection and intrinsics on
real photos, and a calibration-target pose where a board lies among the markers.

Board frame: OpenCV's ChArUco object frame (origin at the board's first chessboard corner
region, z out of the board), metres as given by the board's square length.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .. import geometry
from ..camera import PinholeCamera
from ..errors import AcquisitionError

__all__ = ["CharucoBoardSpec", "BoardPose", "estimate_charuco_pose"]

#: Fewer interpolated chessboard corners than this give no reliable board pose (PnP needs >= 4;
#: 6 keeps one bad corner from deciding it).
MIN_CHARUCO_CORNERS = 6


@dataclass(frozen=True)
class CharucoBoardSpec:
    """A printed ChArUco board.

    Attributes:
        squares_x, squares_y: chessboard squares along x and y.
        square_length_m, marker_length_m: sizes in metres (or the print's nominal units).
        dictionary: OpenCV dictionary name, e.g. "DICT_6X6_250".
    """

    squares_x: int
    squares_y: int
    square_length_m: float
    marker_length_m: float
    dictionary: str

    def board(self) -> cv2.aruco.CharucoBoard:
        from .detection import load_dictionary

        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_length_m, self.marker_length_m,
                                      load_dictionary(self.dictionary))


@dataclass(frozen=True)
class BoardPose:
    """Pose of a ChArUco board in one image.

    Attributes:
        T_camera_board: (4, 4) board pose in the camera frame.
        corner_ids: (N,) ids of the chessboard corners used.
        corners_px: (N, 2) their detected (sub-pixel) positions, distorted image.
        reprojection_rms_px: RMS reprojection error of those corners with the camera's distortion.
    """

    T_camera_board: np.ndarray
    corner_ids: np.ndarray
    corners_px: np.ndarray
    reprojection_rms_px: float


def estimate_charuco_pose(image: np.ndarray, spec: CharucoBoardSpec, camera: PinholeCamera) -> BoardPose:
    """Detect the board's chessboard corners and solve their pose (iterative PnP with distortion)."""
    board = spec.board()
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    detector = cv2.aruco.CharucoDetector(board)
    corners, ids, _marker_corners, _marker_ids = detector.detectBoard(grey)
    if ids is None or len(ids) < MIN_CHARUCO_CORNERS:
        found = 0 if ids is None else len(ids)
        raise AcquisitionError(f"ChArUco board {spec.squares_x}x{spec.squares_y} ({spec.dictionary}): {found} "
                               f"chessboard corners found, need {MIN_CHARUCO_CORNERS}; is the board in view and "
                               "the dictionary right?")
    ids = np.asarray(ids).reshape(-1)
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    object_points = np.asarray(board.getChessboardCorners(), dtype=np.float64)[ids]
    dist = np.asarray(camera.distortion, dtype=np.float64)
    ok, rvec, tvec = cv2.solvePnP(object_points, corners, camera.K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise AcquisitionError("ChArUco board: PnP failed on the detected corners")
    projected, _ = cv2.projectPoints(object_points, rvec, tvec, camera.K, dist)
    rms = float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - corners) ** 2, axis=1))))
    return BoardPose(geometry.from_rotvec(rvec.ravel(), tvec.ravel()), ids, corners, rms)
