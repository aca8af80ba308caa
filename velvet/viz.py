"""rerun logging.

Library code receives a :class:`Recorder` and logs through it; the default :class:`NullRecorder`
does nothing, so code paths are identical with and without a viewer. The CLI creates a
:class:`RerunRecorder` for ``--rerun FILE.rrd`` or ``--rerun-spawn``.

Entity paths mirror the frames (DESIGN.md): ``world/markers/<id>``, ``world/cameras/<view>``
(transform) with ``.../image`` (Pinhole + colour + depth), ``world/tsdf/mesh``,
``world/objects/<name>``, ``world/grasps/<object>/<i>``, ``scene/detections/<name>``, ``sim/...``.
Timelines: ``frame``, ``iteration`` and ``sim_time`` (seconds of simulated time, for execution).
Plots (time series) go under one root, ``plots/<stage>/...``.

rerun-sdk is pinned: a .rrd file opens only in a viewer of the same (or next) version.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .camera import PinholeCamera

__all__ = ["Recorder", "NullRecorder", "RerunRecorder", "open_recorder"]

APPLICATION_ID = "velvet"


class Recorder:
    """Interface of a logging sink; every method is a no-op here.

    All poses are ``T_parent_child`` 4x4 arrays; points are (N, 3) metres in the entity's frame.
    """

    enabled = False

    def set_frame(self, frame: int) -> None:
        """Set the ``frame`` timeline (a view / image index) for subsequent logs."""

    def set_iteration(self, iteration: int) -> None:
        """Set the ``iteration`` timeline (optimiser / annealing steps) for subsequent logs."""

    def set_sim_time(self, seconds: float) -> None:
        """Set the ``sim_time`` timeline (simulated seconds) for subsequent logs."""

    def transform(self, path: str, T_parent_child: np.ndarray, *, static: bool = False) -> None:
        """Log the pose of entity ``path`` in its parent's frame."""

    def camera(
        self,
        path: str,
        camera: PinholeCamera,
        T_world_camera: np.ndarray | None = None,
        *,
        color: np.ndarray | None = None,
        depth_m: np.ndarray | None = None,
    ) -> None:
        """Log a camera at ``path`` (pose), ``path/image`` (Pinhole, colour, ``depth`` in metres)."""

    def points(self, path: str, points: np.ndarray, *, colors: np.ndarray | None = None,
               radii: float | None = None, static: bool = False) -> None:
        """Log a (N, 3) point cloud; ``colors`` (N, 3) uint8 or one RGB triple."""

    def mesh(self, path: str, vertices: np.ndarray, faces: np.ndarray, *,
             vertex_colors: np.ndarray | None = None, vertex_normals: np.ndarray | None = None,
             static: bool = False) -> None:
        """Log a triangle mesh: (V, 3) float vertices (m), (F, 3) int faces."""

    def arrows(self, path: str, origins: np.ndarray, vectors: np.ndarray, *,
               colors: np.ndarray | None = None, static: bool = False) -> None:
        """Log (N, 3) arrows starting at ``origins`` with lengths/directions ``vectors`` (m)."""

    def boxes(self, path: str, centers: np.ndarray, half_sizes: np.ndarray, *,
              colors: np.ndarray | None = None, static: bool = False) -> None:
        """Log axis-aligned (in the entity frame) boxes: (N, 3) centres and half sizes in metres."""

    def lines(self, path: str, strips: list[np.ndarray], *, colors: np.ndarray | None = None,
              static: bool = False) -> None:
        """Log 3-D line strips, each (K, 3)."""

    def image(self, path: str, color: np.ndarray) -> None:
        """Log an (H, W, 3) uint8 RGB image (or (H, W) grey)."""

    def points2d(self, path: str, uv: np.ndarray, *, colors: np.ndarray | None = None,
                 labels: list[str] | None = None) -> None:
        """Log (N, 2) pixel positions on an image entity."""

    def lines2d(self, path: str, strips: list[np.ndarray], *, colors: np.ndarray | None = None) -> None:
        """Log 2-D line strips in pixels, each (K, 2) (e.g. marker outlines)."""

    def scalar(self, path: str, value: float) -> None:
        """Log one value of a time series (plotted against the current timelines)."""

    def text(self, path: str, message: str) -> None:
        """Log a text entry (warnings, reports)."""

    def close(self) -> None:
        """Flush and release the sink."""


class NullRecorder(Recorder):
    """The default recorder: logs nothing, costs nothing."""


class RerunRecorder(Recorder):
    """Logs to a rerun recording stream (its own stream: no global state).

    Heavy logs (images, dense clouds) are rate-limited per entity path by ``min_interval_s`` so
    that logging never dominates a pipeline's run time; transforms, meshes and scalars are not.
    """

    enabled = True

    def __init__(self, *, save_path: str | Path | None = None, spawn: bool = False,
                 application_id: str = APPLICATION_ID, min_interval_s: float = 0.0) -> None:
        import rerun as rr

        self._rr = rr
        self._stream = rr.RecordingStream(application_id)
        if save_path is not None:
            self._stream.save(str(save_path))
        if spawn:
            self._stream.spawn()
        self._min_interval_s = float(min_interval_s)
        self._last_heavy: dict[str, float] = {}
        self._stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def _heavy_allowed(self, path: str) -> bool:
        if self._min_interval_s <= 0:
            return True
        now = time.monotonic()
        if now - self._last_heavy.get(path, -np.inf) < self._min_interval_s:
            return False
        self._last_heavy[path] = now
        return True

    def set_frame(self, frame: int) -> None:
        self._stream.set_time("frame", sequence=int(frame))

    def set_iteration(self, iteration: int) -> None:
        self._stream.set_time("iteration", sequence=int(iteration))

    def set_sim_time(self, seconds: float) -> None:
        self._stream.set_time("sim_time", duration=float(seconds))

    def transform(self, path: str, T_parent_child: np.ndarray, *, static: bool = False) -> None:
        T = np.asarray(T_parent_child, dtype=np.float64)
        self._stream.log(path, self._rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), static=static)

    def camera(self, path, camera, T_world_camera=None, *, color=None, depth_m=None) -> None:
        rr = self._rr
        if T_world_camera is not None:
            self.transform(path, T_world_camera)
        self._stream.log(
            f"{path}/image",
            rr.Pinhole(image_from_camera=camera.K, resolution=[camera.width, camera.height],
                       camera_xyz=rr.ViewCoordinates.RDF),
        )
        if (color is not None or depth_m is not None) and self._heavy_allowed(f"{path}/image"):
            if color is not None:
                self._stream.log(f"{path}/image", rr.Image(np.asarray(color)))
            if depth_m is not None:
                d = np.nan_to_num(np.asarray(depth_m, dtype=np.float32), nan=0.0)
                self._stream.log(f"{path}/image/depth", rr.DepthImage(d, meter=1.0))

    def points(self, path, points, *, colors=None, radii=None, static=False) -> None:
        if not self._heavy_allowed(path):
            return
        self._stream.log(path, self._rr.Points3D(np.asarray(points, dtype=np.float32), colors=colors,
                                                 radii=radii), static=static)

    def mesh(self, path, vertices, faces, *, vertex_colors=None, vertex_normals=None, static=False) -> None:
        self._stream.log(
            path,
            self._rr.Mesh3D(vertex_positions=np.asarray(vertices, dtype=np.float32),
                            triangle_indices=np.asarray(faces, dtype=np.uint32),
                            vertex_colors=vertex_colors, vertex_normals=vertex_normals),
            static=static,
        )

    def arrows(self, path, origins, vectors, *, colors=None, static=False) -> None:
        self._stream.log(path, self._rr.Arrows3D(origins=np.asarray(origins, dtype=np.float32),
                                                 vectors=np.asarray(vectors, dtype=np.float32),
                                                 colors=colors), static=static)

    def boxes(self, path, centers, half_sizes, *, colors=None, static=False) -> None:
        self._stream.log(path, self._rr.Boxes3D(centers=centers, half_sizes=half_sizes, colors=colors),
                         static=static)

    def lines(self, path, strips, *, colors=None, static=False) -> None:
        self._stream.log(path, self._rr.LineStrips3D([np.asarray(s, dtype=np.float32) for s in strips],
                                                     colors=colors), static=static)

    def image(self, path, color) -> None:
        if self._heavy_allowed(path):
            self._stream.log(path, self._rr.Image(np.asarray(color)))

    def points2d(self, path, uv, *, colors=None, labels=None) -> None:
        self._stream.log(path, self._rr.Points2D(np.asarray(uv, dtype=np.float32), colors=colors, labels=labels))

    def lines2d(self, path, strips, *, colors=None) -> None:
        self._stream.log(path, self._rr.LineStrips2D([np.asarray(s, dtype=np.float32) for s in strips],
                                                     colors=colors))

    def scalar(self, path, value) -> None:
        self._stream.log(path, self._rr.Scalars(float(value)))

    def text(self, path, message) -> None:
        self._stream.log(path, self._rr.TextLog(str(message)))

    def close(self) -> None:
        self._stream.flush()
        self._stream.disconnect()


def _has_display() -> bool:
    """Whether a viewer window could open: on Linux/BSD an X11 or Wayland display must be set."""
    import os
    import sys

    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def open_recorder(save_path: str | Path | None = None, *, spawn: bool = False) -> Recorder:
    """A RerunRecorder when a file or a viewer is asked for, else a NullRecorder.

    Raises ConfigError (before any work) when ``save_path`` cannot be written or a viewer cannot be
    started (no display, no viewer executable).
    """
    from .errors import ConfigError
    from .fileio import check_output_path

    if save_path is None and not spawn:
        return NullRecorder()
    if save_path is not None:
        check_output_path(save_path, what="--rerun")
        Path(save_path).parent.mkdir(parents=True, exist_ok=True)
    if spawn and not _has_display():
        raise ConfigError("--rerun-spawn: no display to open a viewer on (DISPLAY and WAYLAND_DISPLAY are unset); "
                          "save a recording with --rerun FILE.rrd instead and open it with `rerun FILE.rrd` where "
                          "there is a screen")
    try:
        return RerunRecorder(save_path=save_path, spawn=spawn)
    except RuntimeError as error:  # rerun reports a missing viewer or an unwritable file this way
        first_line = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        what = "--rerun-spawn" if spawn else f"--rerun {save_path}"
        raise ConfigError(f"{what}: rerun cannot start ({first_line}); use --rerun FILE.rrd, or install the viewer "
                          "(pip install rerun-sdk of the pinned version)") from None
