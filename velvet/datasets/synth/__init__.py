"""Synthetic RGB-D recordings with exact ground truth: marker tables, object scans, cluttered scenes.

Python API (see each function's docstring)::

    from velvet.datasets.synth import SynthConfig, SensorConfig, synth_markers, synth_scan, synth_clutter
    synth_markers(out, *, config=SynthConfig(), seed=0, markers_from=None, overwrite=False) -> Path
    synth_scan(out, *, object_name="box_tall", config=..., seed=0, markers_from=None, obj=None, overwrite=False)
    synth_clutter(out, *, config=ClutterConfig(), seed=0, extra_objects=(), overwrite=False) -> Path (BOP)
    SynthObject(name, mesh, texture); SynthObject.builtin(name); load_mesh_object(path) -> (Mesh, Texture)
    objects.object_names() -> list[str];  objects.make_object(name) -> (Mesh, Texture)

``SynthConfig().ideal()`` switches the sensor model off. Rendering is an exact CPU ray-cast
rasteriser (velvet.render.raster): depth at pixel centres in OpenCV's convention, supersampled colour.
"""

from .generate import (SynthConfig, SynthObject, load_marker_layout, render_recording, synth_markers, synth_scan,
                       visible_marker_corners, xtion_camera)
from .objects import Texture, load_mesh_object, make_object, object_dimensions, object_names
from .paths import HandheldPathConfig, HemispherePathConfig, handheld_path, hemisphere_path
from .scene import (MarkerConfig, MarkerLayout, RenderConfig, RenderedFrame, Scene, Surface, TableConfig,
                    build_scene, make_marker_layout, make_table_surfaces, marker_corners_marker, render,
                    render_labels)
from .sensor import SensorConfig, apply_color_model, apply_depth_model, axial_sigma_m
from .clutter import ClutterConfig, place_objects, synth_clutter  # after .generate, which it uses

__all__ = [
    "SynthConfig", "SynthObject", "SensorConfig", "MarkerConfig", "MarkerLayout", "RenderConfig", "TableConfig",
    "HandheldPathConfig", "HemispherePathConfig", "Texture", "Surface", "Scene", "RenderedFrame",
    "synth_markers", "synth_scan", "synth_clutter", "ClutterConfig", "place_objects", "render_recording",
    "visible_marker_corners", "load_marker_layout",
    "xtion_camera", "object_names", "make_object", "object_dimensions", "load_mesh_object",
    "handheld_path", "hemisphere_path", "build_scene", "make_marker_layout",
    "make_table_surfaces", "marker_corners_marker", "render", "render_labels", "apply_color_model",
    "apply_depth_model", "axial_sigma_m",
]
