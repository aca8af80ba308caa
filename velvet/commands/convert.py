"""``velvet convert tum|open3d|bop|pairs|pcd SRC --out DIR``: other RGB-D layouts into velvet's format."""

from __future__ import annotations

import argparse
import math
import textwrap
from pathlib import Path

from ..datasets import open_dataset
from ..datasets.bop import convert_bop_scene
from ..datasets.readers import (
    INTRINSICS_PRESETS,
    OPEN3D_DEPTH_SCALE,
    TUM_DEPTH_SCALE,
    TUM_MAX_DT_S,
    convert_open3d,
    convert_organized_pcd,
    convert_pairs,
    convert_tum,
    find_image_pairs,
)
from .. import __version__
from ..errors import ConfigError
from ..viz import Recorder
from . import COMMANDS
from ._checks import at_least, positive_finite

_PRESETS_HELP = ", ".join(f"{name} ({v[0]:g} {v[1]:g} {v[2]:g} {v[3]:g})" for name, v in INTRINSICS_PRESETS.items())

_OUTPUT_HELP = textwrap.dedent("""\
    The output is a dataset in velvet's format: camera.json (intrinsics and depth_scale), color/, depth/
    (the depth values are copied unchanged, with their scale), timestamps.txt where the source has
    timestamps, and poses.txt (TUM lines of T_world_camera) where the source comes with camera poses:
    those are the recording's own poses (SLAM or motion capture), input to the pipeline, not ground truth.
    source.json records the converter, the source and the options. Nothing is written unless the whole
    conversion succeeds. Check the result with `velvet info DIR`.
""")


def _common(parser: argparse.ArgumentParser, *, frames: bool = True) -> None:
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="the new dataset folder")
    parser.add_argument("--force", action="store_true", help="replace DIR if it exists")
    if not frames:
        parser.set_defaults(stride=1, max_frames=None)
        return
    parser.add_argument("--stride", type=int, default=1, help="keep every n-th frame (default 1)")
    parser.add_argument("--max-frames", type=int, default=None, help="convert at most this many frames")


def _intrinsics_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--intrinsics", nargs="+", required=True, metavar="V",
                        help=f"FX FY CX CY in pixels, or one preset name: {_PRESETS_HELP}")
    parser.add_argument("--distortion", nargs=5, type=float, default=None, metavar=("K1", "K2", "P1", "P2", "K3"),
                        help="OpenCV distortion of the colour camera (default: the preset's, else none)")


def register(subparsers, parents) -> None:
    parser = subparsers.add_parser(
        "convert", help=COMMANDS["convert"],
        description="Convert a recording from another layout into velvet's dataset format.\n\n" + _OUTPUT_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    kinds = parser.add_subparsers(dest="kind", metavar="KIND", required=True)

    tum = kinds.add_parser(
        "tum", parents=parents, help="a TUM RGB-D sequence (rgb.txt, depth.txt, groundtruth.txt)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=textwrap.dedent(f"""\
            Convert a TUM RGB-D sequence folder. Colour and depth frames are paired one to one by nearest
            timestamp within --max-dt; groundtruth.txt (if present) is interpolated to the colour timestamps
            and written to poses.txt. Unsorted timestamps, or colour frames with no depth frame, are errors
            naming the file and line.

            example: velvet convert tum rgbd_dataset_freiburg1_xyz --out fr1_xyz --intrinsics tum-fr1
            """) + "\n" + _OUTPUT_HELP)
    tum.add_argument("src", type=Path, help="sequence folder (holds rgb.txt and depth.txt)")
    _intrinsics_option(tum)
    tum.add_argument("--depth-scale", type=float, default=TUM_DEPTH_SCALE,
                     help=f"stored depth units per metre (default {TUM_DEPTH_SCALE:g}, TUM's)")
    tum.add_argument("--max-dt", type=float, default=TUM_MAX_DT_S,
                     help=f"largest colour-depth time difference of one frame, s (default {TUM_MAX_DT_S:g})")
    tum.add_argument("--skip-unmatched", action="store_true",
                     help="drop colour frames that have no depth frame instead of failing")
    tum.add_argument("--no-poses", action="store_true", help="ignore groundtruth.txt")
    _common(tum)
    tum.set_defaults(func=run)

    o3d = kinds.add_parser(
        "open3d", parents=parents, help="the Open3D reconstruction-system layout (color/, depth/, trajectory.log)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=textwrap.dedent("""\
            Convert a folder in the layout of Open3D's reconstruction system: color/ and depth/ (paired by
            file name, else in sorted order), a PinholeCameraIntrinsic JSON (found in SRC when there is exactly
            one, else --intrinsics), and optionally trajectory.log (a camera-to-world 4x4 per frame, written to
            poses.txt).

            example: velvet convert open3d open3d-testdata --out livingroom
            """) + "\n" + _OUTPUT_HELP)
    o3d.add_argument("src", type=Path, help="dataset folder (holds color/ and depth/)")
    o3d.add_argument("--intrinsics", type=Path, default=None, metavar="FILE.json",
                     help="Open3D PinholeCameraIntrinsic JSON (width, height, column-major intrinsic_matrix)")
    o3d.add_argument("--config", type=Path, default=None, metavar="FILE.json",
                     help="an Open3D reconstruction config (its path_intrinsic and depth_scale are used)")
    o3d.add_argument("--depth-scale", type=float, default=None,
                     help=f"stored depth units per metre (default: the config's, else {OPEN3D_DEPTH_SCALE:g})")
    o3d.add_argument("--trajectory", type=Path, default=None, metavar="FILE.log",
                     help="camera-to-world trajectory (default SRC/trajectory.log if present)")
    o3d.add_argument("--no-poses", action="store_true", help="ignore the trajectory")
    _common(o3d)
    o3d.set_defaults(func=run)

    bop = kinds.add_parser(
        "bop", parents=parents, help="one BOP scene (scene_camera.json, rgb/, depth/, scene_gt.json)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=textwrap.dedent("""\
            Convert one BOP scene folder (e.g. DATASET/test/000001). Depth is converted per image with that
            image's depth_scale from scene_camera.json (depth_mm = stored * depth_scale) and stored at
            --depth-scale units per metre. cam_R_w2c/cam_t_w2c, where present, go to poses.txt; the object
            annotations (scene_gt.json) to groundtruth/bop_gt.json (metres, for evaluation). All images must
            share one cam_K.

            example: velvet convert bop ycbv/test/000048 --out ycbv_48
            """) + "\n" + _OUTPUT_HELP)
    bop.add_argument("src", type=Path, help="BOP scene folder (holds scene_camera.json)")
    bop.add_argument("--depth-scale", type=float, default=1000.0,
                     help="stored depth units per metre of the output (default 1000: millimetre PNGs)")
    _common(bop)
    bop.set_defaults(func=run)

    pairs = kinds.add_parser(
        "pairs", parents=parents, help="plain colour + depth image pairs with given intrinsics and depth scale",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=textwrap.dedent("""\
            Convert colour/depth image pairs: either color/ (or rgb/) and depth/ sub-folders with matching file
            names, or one folder with names like X_rgb.tiff + X_depth.tiff, X-color.png + X-depth.png,
            X.png + X_depth.png. Frames are in natural order of their names (2 before 10). The depth scale is
            required (never guessed); an implausible one is reported with a scale that would fit.

            examples (the samples in ../shared/realdata):
              velvet convert pairs pcl-kinect/test/grabber_sequences/tiff --out pcl --intrinsics 525 525 320 240 \\
                  --depth-scale 1000
              velvet convert pairs slambook2-kinect/ch5/rgbd --out ch5 --intrinsics 518 519 325.5 253.5 \\
                  --depth-scale 1000 --poses slambook2-kinect/ch5/rgbd/pose.txt
              velvet convert pairs ycbvideo-xtion-demo/data/demo_images --out ycb --depth-scale 10000 \\
                  --intrinsics 1066.778 1067.487 312.9869 241.3109 --distortion 0.04112172 -0.4798174 0 0 1.890084
              velvet convert pairs open3d-testdata/other_formats --pattern 'TUM_*' --out tum1 --intrinsics tum \\
                  --depth-scale 5000
            """) + "\n" + _OUTPUT_HELP)
    pairs.add_argument("src", type=Path, help="folder of colour and depth images")
    _intrinsics_option(pairs)
    pairs.add_argument("--depth-scale", type=float, required=True,
                       help="stored depth units per metre: 1000 for millimetres, 5000 TUM, 10000 YCB-Video")
    pairs.add_argument("--poses", type=Path, default=None, metavar="FILE",
                       help="camera poses T_world_camera: 7 columns 'tx ty tz qx qy qz qw' one line per frame "
                            "in order (slambook2 pose.txt), or 8 columns TUM 't tx ...' with t = frame index")
    pairs.add_argument("--pattern", default="*", metavar="GLOB",
                       help="consider only files matching this glob (e.g. 'TUM_*')")
    _common(pairs)
    pairs.set_defaults(func=run)

    pcd = kinds.add_parser(
        "pcd", parents=parents, help="one organized point cloud (PCD from an RGB-D grabber) as a 1-frame dataset",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=textwrap.dedent("""\
            Convert an organized PCD cloud (x y z rgb/rgba, WIDTH x HEIGHT = the image size, camera frame, metres)
            into a one-frame dataset: depth = each pixel's z, colour = its rgb. The intrinsics are fitted to the
            organized grid (an error if the points are not the image of a pinhole camera) unless --intrinsics
            is given.

            example: velvet convert pcd pcl-kinect/test/milk_cartoon_all_small_clorox.pcd --out milk_scene
            """) + "\n" + _OUTPUT_HELP)
    pcd.add_argument("src", type=Path, help="the .pcd file")
    pcd.add_argument("--intrinsics", nargs=4, type=float, default=None, metavar=("FX", "FY", "CX", "CY"),
                     help="use these instead of fitting them to the cloud")
    pcd.add_argument("--depth-scale", type=float, default=1000.0,
                     help="stored depth units per metre of the output (default 1000: millimetres)")
    _common(pcd, frames=False)
    pcd.set_defaults(func=run)


def _parse_intrinsics(values: list[str], distortion: list[float] | None):
    if len(values) == 1 and values[0] in INTRINSICS_PRESETS:
        fx, fy, cx, cy, preset_distortion = INTRINSICS_PRESETS[values[0]]
        return (fx, fy, cx, cy), tuple(distortion) if distortion is not None else preset_distortion
    if len(values) != 4:
        raise ConfigError(f"--intrinsics takes FX FY CX CY (pixels) or one preset name "
                          f"({', '.join(INTRINSICS_PRESETS)}), "
                          f"got {' '.join(values)!r}")
    try:
        numbers = tuple(float(v) for v in values)
    except ValueError:
        raise ConfigError(f"--intrinsics: {' '.join(values)!r} are not four numbers; give FX FY CX CY in pixels "
                          f"or a preset ({', '.join(INTRINSICS_PRESETS)})") from None
    if not all(math.isfinite(v) for v in numbers) or numbers[0] <= 0 or numbers[1] <= 0:
        raise ConfigError(f"--intrinsics {' '.join(values)}: FX FY must be finite and > 0, CX CY finite (pixels)")
    return numbers, tuple(distortion) if distortion is not None else (0.0,) * 5


def _provenance(args: argparse.Namespace) -> dict:
    """What source.json records: the converter, the resolved source path and every option."""
    skip = {"func", "command", "kind", "src", "out", "force", "rerun", "rerun_spawn", "verbose", "quiet"}
    options = {k: (str(v) if isinstance(v, Path) else v) for k, v in sorted(vars(args).items()) if k not in skip}
    return {"converter": f"velvet convert {args.kind}", "velvet_version": __version__,
            "source": str(Path(args.src).resolve()), "options": options}


def _check_numbers(args: argparse.Namespace) -> None:
    """Numeric options before any frame is read (inf/nan would otherwise reach OpenCV and numpy)."""
    at_least(args.stride, "--stride", 1)
    at_least(args.max_frames, "--max-frames", 1)
    for option in ("depth_scale", "max_dt"):
        value = getattr(args, option, None)
        if value is not None:
            positive_finite(value, "--" + option.replace("_", "-"))
    for option in ("distortion", "intrinsics"):
        values = getattr(args, option, None)
        if values and all(isinstance(v, float) for v in values) and not all(math.isfinite(v) for v in values):
            raise ConfigError(f"--{option} must be finite numbers, got {values}")


def run(args: argparse.Namespace, recorder: Recorder) -> int:
    _check_numbers(args)
    common = dict(stride=args.stride, max_frames=args.max_frames, overwrite=args.force,
                  provenance=_provenance(args))
    if args.kind == "tum":
        intrinsics, distortion = _parse_intrinsics(args.intrinsics, args.distortion)
        out = convert_tum(args.src, args.out, intrinsics=intrinsics, distortion=distortion,
                          depth_scale=args.depth_scale, max_dt_s=args.max_dt, skip_unmatched=args.skip_unmatched,
                          use_groundtruth=not args.no_poses, **common)
    elif args.kind == "open3d":
        out = convert_open3d(args.src, args.out, intrinsics_path=args.intrinsics, depth_scale=args.depth_scale,
                             config_path=args.config, trajectory_path=args.trajectory,
                             use_trajectory=not args.no_poses, **common)
    elif args.kind == "bop":
        out = convert_bop_scene(args.src, args.out, depth_scale=args.depth_scale, **common)
    elif args.kind == "pcd":
        out = convert_organized_pcd(args.src, args.out, depth_scale=args.depth_scale,
                                    intrinsics=None if args.intrinsics is None else tuple(args.intrinsics),
                                    overwrite=args.force, provenance=common["provenance"])
    else:
        intrinsics, distortion = _parse_intrinsics(args.intrinsics, args.distortion)
        pairs = find_image_pairs(args.src, pattern=args.pattern)
        out = convert_pairs(pairs, args.out, intrinsics=intrinsics, distortion=distortion,
                            depth_scale=args.depth_scale, poses_path=args.poses, **common)
    dataset = open_dataset(out)
    poses = "poses.txt" if dataset.poses_path.exists() else "no poses"
    print(f"wrote {out}: {len(dataset)} frames {dataset.camera.width}x{dataset.camera.height}, depth_scale "
          f"{dataset.depth_scale:g}, {poses}; check it with `velvet info {out}`")
    return 0
