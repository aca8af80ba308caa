"""The `velvet` command through velvet.cli.main: help, version, convert, and errors (exit 2 + one message)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest

from velvet import __version__
from velvet.cli import main
from velvet.datasets import open_dataset


def test_version_and_help(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert __version__ in capsys.readouterr().out
    assert main([]) == 0
    out = capsys.readouterr().out
    assert "convert" in out and "info" in out


@pytest.mark.parametrize("kind", ["tum", "open3d", "bop", "pairs", "pcd"])
def test_every_convert_kind_has_help(kind, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["convert", kind, "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert "--out" in out and "example" in out and "--rerun" in out


def test_convert_requires_a_kind(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["convert"])
    assert exit_info.value.code == 2
    assert "KIND" in capsys.readouterr().err


def test_convert_pairs_then_info(realdata, tmp_path, capsys):
    out = tmp_path / "pcl"
    code = main(["convert", "pairs", str(realdata / "pcl-kinect" / "test" / "grabber_sequences" / "tiff"),
                 "--out", str(out), "--intrinsics", "525", "525", "320", "240", "--depth-scale", "1000",
                 "--max-frames", "2", "-q"])
    assert code == 0
    assert f"wrote {out}: 2 frames 640x480" in capsys.readouterr().out
    assert main(["info", str(out), "--json", "-q"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 2 and summary["intrinsics"]["cx"] == 320.0
    source = json.loads((out / "source.json").read_text())
    assert source["converter"] == "velvet convert pairs"
    assert source["source"].endswith("grabber_sequences/tiff")
    assert source["options"]["intrinsics"] == ["525", "525", "320", "240"] and source["options"]["depth_scale"] == 1000


def test_convert_tum_frame_with_a_preset(realdata, tmp_path, capsys):
    out = tmp_path / "tum"
    assert main(["convert", "pairs", str(realdata / "open3d-testdata" / "other_formats"), "--pattern", "TUM_*",
                 "--out", str(out), "--intrinsics", "tum-fr1", "--depth-scale", "5000", "-q"]) == 0
    camera = open_dataset(out).camera
    assert (camera.fx, camera.cy) == (517.3, 255.3) and camera.distortion[0] == pytest.approx(0.2624)


def _error(argv, capsys) -> str:
    code = main(argv)
    captured = capsys.readouterr()
    assert code == 2, captured
    assert "Traceback" not in captured.err
    return captured.err


def test_bad_intrinsics_is_a_clear_error(realdata, tmp_path, capsys):
    err = _error(["convert", "pairs", str(realdata / "slambook2-kinect" / "ch5" / "rgbd"), "--out",
                  str(tmp_path / "x"), "--intrinsics", "518", "519", "325.5", "--depth-scale", "1000"], capsys)
    assert err.startswith("velvet convert: error: --intrinsics takes FX FY CX CY")
    assert not (tmp_path / "x").exists()


def test_implausible_depth_scale_exits_2_naming_the_fix(realdata, tmp_path, capsys):
    err = _error(["convert", "pairs", str(realdata / "open3d-testdata" / "other_formats"), "--pattern", "TUM_*",
                  "--out", str(tmp_path / "x"), "--intrinsics", "tum", "--depth-scale", "1", "-q"], capsys)
    assert "TUM_depth.png: depth_scale 1 gives a median depth of" in err
    assert "5000 (median 2.4" in err and "--depth-scale" in err
    assert list(tmp_path.iterdir()) == []


def test_existing_output_needs_force(realdata, tmp_path, capsys):
    out = tmp_path / "o3d"
    args = ["convert", "open3d", str(realdata / "open3d-testdata"), "--out", str(out), "--max-frames", "1", "-q"]
    assert main(args) == 0
    capsys.readouterr()
    err = _error(args, capsys)
    assert f"{out}: already exists" in err and "--force" in err
    assert main(args + ["--force", "--max-frames", "2"]) == 0
    assert len(open_dataset(out)) == 2


def test_info_on_a_folder_without_camera_json(tmp_path, capsys):
    (tmp_path / "color").mkdir()
    err = _error(["info", str(tmp_path)], capsys)
    assert err.startswith("velvet info: error: ") and "camera.json: missing" in err


def test_convert_tum_without_lists(tmp_path, capsys):
    err = _error(["convert", "tum", str(tmp_path), "--out", str(tmp_path / "x"), "--intrinsics", "tum"], capsys)
    assert "rgb.txt: file not found" in err


def test_convert_bop_missing_scene_camera(tmp_path, capsys):
    err = _error(["convert", "bop", str(tmp_path), "--out", str(tmp_path / "x")], capsys)
    assert "scene_camera.json: missing" in err


def test_colour_without_depth_via_cli(realdata, tmp_path, capsys):
    src = tmp_path / "ycb"
    shutil.copytree(realdata / "ycbvideo-xtion-demo" / "data" / "demo_images", src)
    (src / "000004-depth.png").unlink()
    err = _error(["convert", "pairs", str(src), "--out", str(tmp_path / "x"), "--intrinsics", "1066.778",
                  "1067.487", "312.9869", "241.3109", "--depth-scale", "10000"], capsys)
    assert "colour image 000004-color.png has no depth image" in err
    assert not (tmp_path / "x").exists()


def test_info_on_a_raw_recording_suggests_the_converter(realdata, capsys):
    err = _error(["info", str(realdata / "open3d-testdata")], capsys)
    assert "camera.json: missing" in err and "looks like the Open3D reconstruction layout" in err
    assert f"velvet convert open3d {realdata / 'open3d-testdata'} --out DIR" in err
    err = _error(["info", str(realdata / "slambook2-kinect" / "ch5" / "rgbd")], capsys)
    assert "velvet convert pairs" in err


def test_every_registered_subcommand_has_help(capsys):
    from velvet.commands import COMMANDS

    for name in COMMANDS:
        with pytest.raises(SystemExit) as stop:
            main([name, "--help"])
        assert stop.value.code == 0
        assert f"usage: velvet {name}" in capsys.readouterr().out


def test_top_level_help_imports_no_command_module():
    # `velvet --help` must stay instant: listing commands must not import open3d/gtsam/numba stages
    code = ("import sys; from velvet.cli import main\n"
            "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "loaded = [m for m in sys.modules if m.startswith('velvet.commands.')]\n"
            "print(sorted(loaded))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "[]"


def _parsers_under(parser):
    """Every parser in the tree under ``parser`` (itself included), with its subcommand path."""
    import argparse

    found = [((), parser)]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                found += [((name, *path), p) for path, p in _parsers_under(child)]
    return found


def test_common_options_at_every_level_of_every_command():
    # `velvet synth --rerun X scan` dropped --rerun: the inner level's default overwrote it
    from velvet.cli import build_parser
    from velvet.commands import COMMANDS

    nested = []
    for name in COMMANDS:
        command_parser = build_parser(name)
        for path, parser in _parsers_under(command_parser):
            if path and path[0] != name:
                continue  # the other commands are one-line placeholders until chosen
            options = {o for action in parser._actions for o in action.option_strings}
            assert {"--rerun", "--rerun-spawn", "-v", "-q"} <= options, f"velvet {' '.join(path)}"
            if len(path) == 2:
                nested.append(path[0])
    assert {"synth", "db", "eval", "convert"} <= set(nested)


@pytest.mark.parametrize("argv, rerun, verbose", [
    (["synth", "--rerun", "x.rrd", "scan", "--out", "o"], "x.rrd", 0),
    (["synth", "scan", "--out", "o", "--rerun", "x.rrd"], "x.rrd", 0),
    (["--rerun", "x.rrd", "-v", "synth", "-v", "scan", "--out", "o"], "x.rrd", 2),
    (["synth", "--rerun", "outer.rrd", "scan", "--out", "o", "--rerun", "inner.rrd", "-vv"], "inner.rrd", 2),
    (["db", "--rerun", "x.rrd", "-q", "show", "--db", "d.sqlite", "box"], "x.rrd", 0),
    (["db", "show", "--db", "d.sqlite", "box"], None, 0),
    (["eval", "-v", "recognition", "r.csv", "--gt", "g"], None, 1),
    (["convert", "--rerun", "x.rrd", "pcd", "cloud.pcd", "--out", "o"], "x.rrd", 0),
])
def test_common_options_before_or_after_the_subcommand(argv, rerun, verbose):
    from pathlib import Path

    from velvet.cli import _chosen_command, build_parser, merge_common_options

    args = merge_common_options(build_parser(_chosen_command(argv)).parse_args(argv))
    assert args.rerun == (Path(rerun) if rerun else None)
    assert args.verbose == verbose
    assert args.quiet == ("-q" in argv)
    assert not [key for key in vars(args) if "@" in key]  # per-level keys never reach the commands


def test_synth_rerun_before_the_kind_writes_the_recording(tmp_path, capsys):
    from rerun.chunk import RrdReader

    recording = tmp_path / "synth.rrd"
    assert main(["synth", "--rerun", str(recording), "-q", "scan", "--out", str(tmp_path / "scan"),
                 "--views", "1", "--supersampling", "1"]) == 0
    paths = {chunk.entity_path for chunk in RrdReader(recording).stream()}
    assert {"/world/cameras/0", "/world/cameras/0/image"} <= paths
