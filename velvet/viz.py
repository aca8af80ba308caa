"""rerun logging.

Library code receives a :class:`Recorder` and logs through it; the default :class:`NullRecorder`
does nothing, so code paths are identical with and without a viewer. The CLI creates a
:class:`RerunRecorder` for ``--rerun FILE.rrd`` or ``--rerun-spawn``.

One entity tree for every stage; entity paths mirror the frames (DESIGN.md), a child is given in
its parent's frame:

- ``world/markers/<id>``: T_world_marker, with ``outline`` and ``axes``;
- ``world/cameras/<view>``: T_world_camera, with ``image`` (Pinhole, colour, ``depth``) and
  ``points``; ``world/cameras/scene`` (recognition), ``world/wrist_camera`` (execution);
- ``world/support``: T_world_support of a scan, with the scan ``box`` in the support frame;
- ``world/tsdf/surface`` (growing surface while fusing) and ``world/tsdf/mesh`` (a fused scene):
  world coordinates;
- ``world/objects/<name>``: T_world_object (the pose the stage believes: scanned, recognised,
  acted upon; identity when the object frame is the world, as in ``plan`` and ``db show``), with
  ``mesh`` and ``features`` in the object frame and ``grasps/<group>/...`` (arrows and gripper
  frames T_object_gripper) in the object frame too, so grasps follow the object. Log these with
  :meth:`Recorder.log_object` and :meth:`Recorder.log_grasps`, never by hand;
- ``sim/...``: the simulation's ground truth (robot links, gripper, true object poses);
- ``scene/...``: 2-D evidence of recognition; ``log/...``: text;
- ``plots/<stage>/...``: every time series (:meth:`Recorder.scalar` puts a path given outside
  ``plots/`` under it, so all plots share one root).

Timelines: ``frame``, ``iteration`` and ``sim_time`` (seconds of simulated time, for execution).

Rate limiting: images, depth images and point clouds logged again to the same entity path within
:data:`HEAVY_MIN_INTERVAL_S` seconds (wall time) of the last one kept are dropped, so that a stream
(the wrist camera during execution, recognition over many frames) cannot dominate a run's time or
the recording's size; the first log of every path is always kept (a 60-view scan keeps all its
views: one path per view). Transforms, meshes, boxes, arrows, text and scalars are never dropped.
``open_recorder(min_interval_s=0)`` switches it off.

rerun-sdk is pinned: a .rrd file opens only in a viewer of the same (or next) version.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .camera import PinholeCamera

__all__ = ["Recorder", "NullRecorder", "RerunRecorder", "open_recorder", "object_path", "grasps_path",
           "PLOTS_ROOT", "HEAVY_MIN_INTERVAL_S"]

APPLICATION_ID = "velvet"
#: The root of every time series.
PLOTS_ROOT = "plots"
#: Default of the rate limit on heavy logs (images, depth, point clouds) per entity path: at most
#: about 5 per second of wall time, about what a viewer shows smoothly; see the module docstring.
HEAVY_MIN_INTERVAL_S = 0.2
#: Grasp arrows: approach (gripper y) red, lateral (gripper x) blue; length in metres.
GRASP_APPROACH_COLOR = (220, 40, 40)
GRASP_LATERAL_COLOR = (40, 80, 230)
GRASP_ARROW_LENGTH_M = 0.03


def object_path(name: str) -> str:
    """``world/objects/<name>``: the entity carrying T_world_object."""
    if not name or "/" in name:
        raise ValueError(f"object name {name!r}: must be non-empty without '/' (it is one rerun path segment)")
    return f"world/objects/{name}"


def grasps_path(name: str, group: str) -> str:
    """``world/objects/<name>/grasps/<group>``: grasps of one kind (a flavour, ``candidates``, ...)."""
    return f"{object_path(name)}/grasps/{group}"


def plot_path(path: str) -> str:
    """``path`` under :data:`PLOTS_ROOT` (unchanged when it is there already)."""
    path = path.strip("/")
    return path if path == PLOTS_ROOT or path.startswith(PLOTS_ROOT + "/") else f"{PLOTS_ROOT}/{path}"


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

    # -- the one entity tree: objects and their grasps ------------------------------------------------
    def log_object(self, name: str, *, T_world_object: np.ndarray | None = None, mesh=None,
                   static: bool = False) -> str:
        """Log object ``name`` at ``world/objects/<name>``: its pose ``T_world_object`` (4x4; omitted:
        the object frame is the world) on the current timelines (``static`` for a pose that never
        changes), and ``mesh`` (a :class:`velvet.mesh.Mesh` in the object frame) at ``.../mesh``, once
        per name and recording (static: re-logging an unchanged mesh per frame would bloat the
        recording). Returns the object's entity path."""
        path = object_path(name)
        if not self.enabled:
            return path
        if T_world_object is not None:
            self.transform(path, T_world_object, static=static)
        # names whose mesh this recording has; kept on the instance without an __init__ of the interface,
        # so that sinks subclassing Recorder need not call one
        logged = self.__dict__.setdefault("_object_meshes", set())
        if mesh is not None and name not in logged:
            logged.add(name)
            self.mesh(f"{path}/mesh", mesh.vertices, mesh.faces, vertex_colors=mesh.vertex_colors, static=True)
        return path

    def log_grasps(self, name: str, T_object_gripper: np.ndarray, *, group: str, static: bool = False,
                   length_m: float = GRASP_ARROW_LENGTH_M, color: tuple[int, int, int] | None = None) -> str:
        """Log grasps of object ``name`` as arrows at ``world/objects/<name>/grasps/<group>/approach`` and
        ``.../lateral`` in the object frame: ``T_object_gripper`` (N, 4, 4) or (4, 4); approach = the
        gripper's y axis, lateral = its x axis, starting at the grasp origin. ``color`` (RGB) paints both
        arrows one colour (highlighting a chosen grasp). Returns the group's entity path."""
        path = grasps_path(name, group)
        if not self.enabled:
            return path
        T = np.asarray(T_object_gripper, dtype=np.float64).reshape(-1, 4, 4)
        origins = T[:, :3, 3]
        approach = np.asarray(color or GRASP_APPROACH_COLOR, dtype=np.uint8)
        lateral = np.asarray(color or GRASP_LATERAL_COLOR, dtype=np.uint8)
        self.arrows(f"{path}/approach", origins, length_m * T[:, :3, 1], colors=approach, static=static)
        self.arrows(f"{path}/lateral", origins, length_m * T[:, :3, 0], colors=lateral, static=static)
        return path


class NullRecorder(Recorder):
    """The default recorder: logs nothing, costs nothing."""


class RerunRecorder(Recorder):
    """Logs to a rerun recording stream (its own stream: no global state).

    Heavy logs (images, depth images, point clouds) are rate-limited per entity path by
    ``min_interval_s`` (wall seconds; 0 = off) so that logging never dominates a pipeline's run
    time; transforms, meshes and scalars are not. :attr:`dropped` counts what the limit dropped,
    per entity path (logged at close).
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
        if not min_interval_s >= 0:
            raise ValueError(f"min_interval_s must be >= 0 seconds, got {min_interval_s}")
        self._min_interval_s = float(min_interval_s)
        self._last_heavy: dict[str, float] = {}
        self.dropped: dict[str, int] = {}
        self._stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def _heavy_allowed(self, path: str) -> bool:
        if self._min_interval_s <= 0:
            return True
        now = time.monotonic()
        if now - self._last_heavy.get(path, -np.inf) < self._min_interval_s:
            self.dropped[path] = self.dropped.get(path, 0) + 1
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
        self._stream.log(plot_path(path), self._rr.Scalars(float(value)))

    def text(self, path, message) -> None:
        self._stream.log(path, self._rr.TextLog(str(message)))

    def close(self) -> None:
        if self.dropped:
            import logging

            logging.getLogger(__name__).info(
                "rerun rate limit (one heavy log per %g s and entity path) dropped %d log(s) of %d path(s)",
                self._min_interval_s, sum(self.dropped.values()), len(self.dropped))
        self._stream.flush()
        self._stream.disconnect()


def _has_display() -> bool:
    """Whether a viewer window could open: on Linux/BSD an X11 or Wayland display must be set."""
    import os
    import sys

    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def open_recorder(save_path: str | Path | None = None, *, spawn: bool = False,
                  min_interval_s: float = HEAVY_MIN_INTERVAL_S) -> Recorder:
    """A RerunRecorder when a file or a viewer is asked for, else a NullRecorder.

    ``min_interval_s`` is the rate limit on heavy logs per entity path (see the module docstring).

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
        return RerunRecorder(save_path=save_path, spawn=spawn, min_interval_s=min_interval_s)
    except RuntimeError as error:  # rerun reports a missing viewer or an unwritable file this way
        first_line = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        what = "--rerun-spawn" if spawn else f"--rerun {save_path}"
        raise ConfigError(f"{what}: rerun cannot start ({first_line}); use --rerun FILE.rrd, or install the viewer "
                          "(pip install rerun-sdk of the pinned version)") from None
