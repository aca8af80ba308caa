"""``velvet synth markers|scan|clutter``: synthetic RGB-D recordings with exact ground truth."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

from ..errors import ConfigError
from ..fileio import check_output_path
from ..viz import Recorder
from . import COMMANDS
from ._checks import at_least, check_seed, positive_finite


def _common(parser: argparse.ArgumentParser, *, views: int | None) -> None:
    parser.add_argument("--out", type=Path, required=True, help="output folder (must not exist unless --force)")
    parser.add_argument("--seed", type=int, default=0, help="random seed; the same seed gives identical files")
    parser.add_argument("--ideal", action="store_true",
                        help="switch the sensor model off: exact depth (rounded to mm) and noiseless colour")
    parser.add_argument("--force", action="store_true", help="replace an existing output folder")
    parser.add_argument("--supersampling", type=int, default=2,
                        help="colour samples per pixel side (anti-aliasing; default 2)")
    if views is not None:
        parser.add_argument("--views", type=int, default=views, help=f"number of frames (default {views})")


def _marker_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("markers")
    group.add_argument("--dictionary", default="DICT_4X4_50", help="ArUco dictionary (default DICT_4X4_50)")
    group.add_argument("--markers", type=int, default=12, dest="marker_count", help="number of markers (default 12)")
    group.add_argument("--marker-size", type=float, nargs="+", default=[0.06], metavar="M",
                       help="black-square side lengths in metres, cycled over the ids (several = mixed sizes)")
    group.add_argument("--layout", choices=["ring", "grid", "random"], default="ring",
                       help="marker placement (default: a ring around a free centre)")
    group.add_argument("--border", type=float, default=0.012, help="white paper margin around each marker, m")
    group.add_argument("--markers-from", type=Path, default=None, metavar="DIR",
                       help="reuse the marker layout (and table) of an earlier synthetic recording")


def register(subparsers, parents) -> None:
    parser = subparsers.add_parser(
        "synth", parents=parents, help=COMMANDS["synth"],
        description=(
            "Render synthetic RGB-D recordings of a table with printed ArUco markers and objects, seen by a "
            "simulated Asus Xtion (640x480, fx 570), with exact ground truth in groundtruth/."
        ),
    )
    kinds = parser.add_subparsers(dest="kind", metavar="KIND", required=True)
    markers = kinds.add_parser("markers", parents=parents, help="marker table, hand-held camera path",
                               description="The training sequence for the marker map: markers on a table, a "
                                           "hand-held camera 0.4-1.0 m away with varied tilt and roll.")
    _common(markers, views=60)
    _marker_options(markers)
    markers.set_defaults(func=run)
    scan = kinds.add_parser("scan", parents=parents, help="one object among the markers, hemisphere path",
                            description="An object scan: one object at the table centre among the markers, "
                                        "viewed from a hemisphere-like path.")
    _common(scan, views=60)
    _marker_options(scan)
    what = scan.add_mutually_exclusive_group()
    what.add_argument("--object", default="box_tall",
                      help="built-in object: box_tall, box_flat, keg, ball, drum (default box_tall)")
    what.add_argument("--object-file", type=Path, default=None,
                      help="a metric mesh file (OBJ/PLY/glTF; glTF is taken as Y-up) to scan instead")
    scan.set_defaults(func=run)
    clutter = kinds.add_parser("clutter", parents=parents, help="BOP-layout isolated and cluttered scenes",
                               description="Recognition test scenes in the BOP layout: S^I (isolated objects) "
                                           "and S^C (all objects, cleared one at a time).")
    _common(clutter, views=None)
    clutter.add_argument("--isolated", type=int, default=3, help="observations per object in S^I (default 3)")
    clutter.add_argument("--scenes", type=int, default=15, help="cluttered scenes in S^C (default 15)")
    clutter.add_argument("--extra-mesh", type=Path, nargs="*", default=[], metavar="FILE",
                         help="extra objects from metric mesh files (e.g. YCB .gltf), added to every scene")
    clutter.set_defaults(func=run)


def _config(args):
    from ..datasets.synth import MarkerConfig, SynthConfig

    config = SynthConfig()
    if getattr(args, "views", None) is not None:
        if args.views < 1:
            raise ConfigError(f"--views must be at least 1, got {args.views}")
        config = replace(config, n_views=args.views)
    if hasattr(args, "marker_count"):
        config = replace(config, markers=MarkerConfig(
            dictionary=args.dictionary, count=args.marker_count, sizes_m=tuple(args.marker_size), layout=args.layout,
            border_m=args.border))
    config = replace(config, render=replace(config.render, supersampling=args.supersampling))
    return config.ideal() if args.ideal else config


def _check_output(out: Path, force: bool) -> None:
    """The output folder, before any rendering: refused when it exists (without --force), when --force
    would delete something velvet did not write, or when its folder cannot be written."""
    from ..datasets.recorded import check_replaceable
    from ..errors import DatasetError

    if out.exists() and not force:
        raise DatasetError(f"{out}: already exists; choose another --out or pass --force to replace it")
    if force:
        check_replaceable(out)
    # the folder is built beside its destination and renamed into place: that folder must take files
    check_output_path(out.with_name(out.name + ".staging"), what=f"--out {out}")


def run(args: argparse.Namespace, recorder: Recorder) -> int:
    from ..datasets import synth

    check_seed(args.seed)
    at_least(args.supersampling, "--supersampling", 1)
    if hasattr(args, "marker_size"):
        for size in args.marker_size:
            positive_finite(size, "--marker-size", unit="(metres)")
        at_least(args.marker_count, "--markers", 0)
        if not (args.border >= 0 and args.border < float("inf")):
            raise ConfigError(f"--border must be a finite number >= 0 (metres), got {args.border}")
    if args.kind == "clutter":
        at_least(args.isolated, "--isolated", 0)
        at_least(args.scenes, "--scenes", 0)
    _check_output(args.out, args.force)
    config = _config(args)
    if args.kind == "markers":
        out = synth.synth_markers(args.out, config=config, seed=args.seed, markers_from=args.markers_from,
                                  overwrite=args.force)
    elif args.kind == "scan":
        obj = None
        if args.object_file is not None:
            mesh, texture = synth.load_mesh_object(args.object_file)
            obj = synth.SynthObject(args.object_file.stem, mesh, texture)
        out = synth.synth_scan(args.out, object_name=args.object, config=config, seed=args.seed,
                               markers_from=args.markers_from, obj=obj, overwrite=args.force)
    else:
        from ..datasets.synth import ClutterConfig, synth_clutter

        extras = []
        for path in args.extra_mesh:
            mesh, texture = synth.load_mesh_object(path)
            extras.append(synth.SynthObject(path.stem, mesh, texture))
        clutter_config = ClutterConfig(synth=config, isolated_per_object=args.isolated, cluttered_scenes=args.scenes)
        out = synth_clutter(args.out, config=clutter_config, seed=args.seed, extra_objects=extras,
                            overwrite=args.force)
    if recorder is not None and recorder.enabled and args.kind != "clutter":
        from .info import summarise
        from ..datasets import open_dataset

        summarise(open_dataset(out), recorder=recorder)
    print(json.dumps({"out": str(out), "kind": args.kind, "seed": args.seed, "ideal": bool(args.ideal)}))
    return 0
