"""Which of camera.json / markers.json / depth is the likelier fault when marker sizes and depth disagree."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass

import numpy as np
import pytest

from velvet.acquisition.diagnosis import diagnose_range_mismatch
from velvet.cli import main
from velvet.datasets.synth import SynthConfig, synth_markers

#: Per-observation relative scatter of the two ranges on a healthy synthetic Xtion recording (~0.1 %).
HEALTHY_SCATTER = 0.001


@dataclass
class _Obs:
    size_range_m: float
    depth_range_m: float


def _observations(ratio, *, scatter=HEALTHY_SCATTER, n=40, seed=0):
    rng = np.random.default_rng(seed)
    size = rng.uniform(0.5, 1.5, n)
    return [_Obs(s, s * ratio * (1 + scatter * e)) for s, e in zip(size, rng.standard_normal(n))]


@pytest.mark.parametrize("ratio, likely", [(1.0, "none"), (0.5, "depth_scale"), (5.0, "depth_scale"),
                                           (0.2, "depth_scale"), (60 / 66, "markers_json"), (0.93, "unclear")])
def test_a_common_ratio_is_told_apart_by_what_it_makes_of_units_and_lengths(ratio, likely):
    diagnosis = diagnose_range_mismatch(_observations(ratio), depth_scale=1000.0, lengths_m=[0.066])
    assert diagnosis.likely == likely
    assert diagnosis.ratio == pytest.approx(ratio, rel=0.01)


def test_a_ratio_varying_between_markers_points_at_the_intrinsics():
    diagnosis = diagnose_range_mismatch(_observations(1.0, scatter=0.03), depth_scale=1000.0, lengths_m=[0.06])
    assert diagnosis.likely == "intrinsics" and "cx, cy, fx, fy" in diagnosis.suggestion


def test_wrong_depth_units_name_the_scale_that_fits():
    diagnosis = diagnose_range_mismatch(_observations(0.5), depth_scale=2000.0, lengths_m=[0.06])
    assert "depth_scale in camera.json to 1000" in diagnosis.suggestion


def test_too_few_observations_give_no_verdict():
    assert diagnose_range_mismatch(_observations(0.5, n=3), depth_scale=1000.0, lengths_m=[0.06]) is None


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    root = tmp_path_factory.mktemp("faults")
    synth_markers(root / "base", config=SynthConfig(n_views=12), seed=3)
    return root


def _variant(recording, name, edit_camera=None, edit_markers=None):
    target = recording / name
    if not target.exists():
        shutil.copytree(recording / "base", target)
        for file, edit in (("camera.json", edit_camera), ("markers.json", edit_markers)):
            if edit is not None:
                data = json.loads((target / file).read_text())
                edit(data)
                (target / file).write_text(json.dumps(data))
    return target


def test_doubled_depth_scale_is_refused_naming_camera_json_and_the_scale(recording, tmp_path, capsys):
    dataset = _variant(recording, "ds", edit_camera=lambda c: c.update(depth_scale=2 * c["depth_scale"]))
    assert main(["markers", str(dataset), "--out", str(tmp_path / "map.json"), "-q"]) == 2
    error = capsys.readouterr().err.strip()
    assert "camera.json" in error and "likelier fault: depth_scale" in error and "to 1000" in error
    assert not (tmp_path / "map.json").exists()


def test_wrong_fx_is_blamed_on_the_intrinsics(recording, tmp_path, capsys):
    dataset = _variant(recording, "fx", edit_camera=lambda c: c.update(fx=1.1 * c["fx"]))
    assert main(["markers", str(dataset), "--out", str(tmp_path / "map.json"), "-q"]) == 2
    assert "likelier fault: the intrinsics in camera.json" in capsys.readouterr().err


def _said(capsys, caplog) -> str:
    captured = capsys.readouterr()
    return captured.out + captured.err + caplog.text


def test_wrong_cx_is_reported_although_the_scale_looks_right(recording, tmp_path, capsys, caplog):
    dataset = _variant(recording, "cx", edit_camera=lambda c: c.update(cx=c["cx"] + 40))
    main(["markers", str(dataset), "--out", str(tmp_path / "map.json")])
    assert "likelier fault: the intrinsics in camera.json" in _said(capsys, caplog)


def test_a_misprinted_marker_length_is_blamed_on_markers_json(recording, tmp_path, capsys, caplog):
    dataset = _variant(recording, "ml", edit_markers=lambda m: m.update(marker_length_m=1.1 * m["marker_length_m"]))
    main(["markers", str(dataset), "--out", str(tmp_path / "map.json")])
    assert "likelier fault: the marker length in markers.json" in _said(capsys, caplog)
