"""Pinhole camera model and RGB-D frames.

Camera frame: OpenCV optical (x right, y down, z forward), metres. Pixel coordinates (u, v) follow
OpenCV's convention: the centre of the top-left pixel is (0, 0). Depth images are float32 metres,
with 0 or NaN meaning "no measurement".
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

__all__ = ["PinholeCamera", "RGBDFrame", "OPENCV_DISTORTION_LENGTHS"]

#: Distortion vector lengths OpenCV accepts (0 = none; 4/5 plumb bob, 8 rational, 12 thin prism, 14 tilted).
OPENCV_DISTORTION_LENGTHS = (0, 4, 5, 8, 12, 14)


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics of a pinhole camera with optional OpenCV distortion.

    Attributes:
        width, height: image size in pixels.
        fx, fy: focal lengths in pixels.
        cx, cy: principal point in pixels (OpenCV convention, pixel centres at integers).
        distortion: (5,) OpenCV coefficients (k1, k2, p1, p2, k3). project/backproject ignore it
            (depth cameras deliver registered, undistorted images); detectors pass it to OpenCV.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = field(default=(0.0, 0.0, 0.0, 0.0, 0.0))

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"PinholeCamera: width and height must be positive, got {self.width}x{self.height}")
        if not (math.isfinite(self.fx) and math.isfinite(self.fy) and self.fx > 0 and self.fy > 0):
            raise ValueError(f"PinholeCamera: fx and fy must be finite and positive, got fx={self.fx}, fy={self.fy}")
        if not (math.isfinite(self.cx) and math.isfinite(self.cy)):
            raise ValueError(f"PinholeCamera: cx and cy must be finite, got cx={self.cx}, cy={self.cy}")
        distortion = tuple(float(d) for d in self.distortion)
        if len(distortion) not in OPENCV_DISTORTION_LENGTHS:
            raise ValueError(
                f"PinholeCamera: {len(distortion)} distortion coefficients {list(distortion)}; OpenCV takes "
                f"{', '.join(map(str, OPENCV_DISTORTION_LENGTHS[1:]))} (k1 k2 p1 p2 [k3 [k4 k5 k6 [s1..s4 [tx ty]]]]) "
                "or none; pad with zeros, e.g. [k1, k2, 0, 0, 0]")
        if not all(math.isfinite(d) for d in distortion):
            raise ValueError(f"PinholeCamera: distortion coefficients must be finite, got {list(distortion)}")
        object.__setattr__(self, "distortion", distortion)

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width), the shape of images from this camera."""
        return (self.height, self.width)

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int, distortion=(0.0,) * 5) -> "PinholeCamera":
        """Camera from a (3, 3) intrinsic matrix."""
        K = np.asarray(K, dtype=np.float64)
        return cls(int(width), int(height), K[0, 0], K[1, 1], K[0, 2], K[1, 2], tuple(distortion))

    def project(self, points_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project (N, 3) camera-frame points to pixels.

        Returns (uv, z): (N, 2) pixel coordinates and (N,) depths in metres. Points with z <= 0
        get uv = NaN.
        """
        p = np.asarray(points_camera, dtype=np.float64).reshape(-1, 3)
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx * p[:, 0] / z + self.cx
            v = self.fy * p[:, 1] / z + self.cy
        uv = np.stack([u, v], axis=1)
        uv[z <= 0] = np.nan
        return uv, z

    def backproject(self, uv: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
        """Lift (N, 2) pixels with (N,) depths in metres to (N, 3) camera-frame points."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        z = np.asarray(depth_m, dtype=np.float64).reshape(-1)
        x = (uv[:, 0] - self.cx) / self.fx * z
        y = (uv[:, 1] - self.cy) / self.fy * z
        return np.stack([x, y, z], axis=1)

    def backproject_depth(self, depth_m: np.ndarray, *, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Lift every valid pixel of an (H, W) depth image (metres) to camera-frame points.

        Returns (points_camera (N, 3) float64, pixel_index (N, 2) int as (v, u) rows/cols).
        ``stride`` > 1 keeps every stride-th row and column. Zero, NaN and negative depths are skipped.
        """
        depth = np.asarray(depth_m)
        if depth.shape != self.shape:
            raise ValueError(f"backproject_depth: depth has shape {depth.shape}, camera expects {self.shape}")
        vs, us = np.mgrid[0 : self.height : stride, 0 : self.width : stride]
        d = depth[::stride, ::stride]
        valid = np.isfinite(d) & (d > 0)
        u, v, z = us[valid], vs[valid], d[valid].astype(np.float64)
        points = self.backproject(np.stack([u, v], axis=1), z)
        return points, np.stack([v, u], axis=1)

    def scaled(self, width: int, height: int) -> "PinholeCamera":
        """The same camera at another resolution (e.g. half size for a coarse pass).

        Scales about the image corner in OpenCV's pixel-centre convention: a pixel centre u maps
        to (u + 0.5) * s - 0.5, so the field of view and the optical axis are preserved exactly.
        """
        sx, sy = width / self.width, height / self.height
        return replace(
            self,
            width=int(width),
            height=int(height),
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )

    def to_dict(self) -> dict:
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "distortion": list(self.distortion),
        }


@dataclass(frozen=True)
class RGBDFrame:
    """One registered colour + depth image pair.

    Attributes:
        color: (H, W, 3) uint8 RGB.
        depth_m: (H, W) float32 depth in metres along the optical axis; 0 = no measurement.
        camera: intrinsics shared by both images (depth is registered to colour).
        index: position of the frame in its dataset.
        timestamp: seconds, where the recording has them (else the index).
        T_world_camera: (4, 4) ground-truth or given pose where known, else None.
    """

    color: np.ndarray
    depth_m: np.ndarray
    camera: PinholeCamera
    index: int = 0
    timestamp: float = 0.0
    T_world_camera: np.ndarray | None = None

    def points_camera(self, *, stride: int = 1) -> np.ndarray:
        """(N, 3) back-projected valid depth pixels in the camera frame (metres)."""
        return self.camera.backproject_depth(self.depth_m, stride=stride)[0]

    def colored_points_camera(self, *, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Valid depth pixels as ((N, 3) camera-frame points, (N, 3) uint8 RGB colours)."""
        points, vu = self.camera.backproject_depth(self.depth_m, stride=stride)
        return points, self.color[vu[:, 0], vu[:, 1]]
