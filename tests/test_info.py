"""`velvet info`: the summary's numbers and the rerun recording it writes (read back from the .rrd)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import rerun.chunk

from velvet import geometry
from velvet.camera import PinholeCamera
from velvet.cli import main
from velvet.datasets import DatasetWriter, MarkerSpec, write_tum_trajectory

CAMERA = PinholeCamera(32, 24, 30.0, 30.0, 15.5, 11.5)
DEPTHS_M = (0.5, 1.0, 2.0)  # one fronto-parallel plane per frame


@pytest.fixture
def dataset(tmp_path) -> tuple[Path, np.ndarray]:
    root = tmp_path / "ds"
    poses = np.stack([geometry.from_rotvec([0, 0, 0.1 * i], [0.1 * i, 0.2, 0.3]) for i in range(len(DEPTHS_M))])
    with DatasetWriter(root, CAMERA, markers=MarkerSpec("DICT_4X4_50", 0.04)) as writer:
        for depth_m in DEPTHS_M:
            depth = np.full(CAMERA.shape, depth_m, np.float32)
            depth[:, :8] = 0.0  # a quarter of each frame has no data
            writer.add(np.full((*CAMERA.shape, 3), 100, np.uint8), depth)
        write_tum_trajectory(writer.staging / "poses.txt", np.arange(len(DEPTHS_M), dtype=float), poses)
    return root, poses


def test_summary_numbers(dataset, capsys):
    root, _ = dataset
    assert main(["info", str(root), "--json", "-q"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 3 and summary["resolution"] == [32, 24]
    assert summary["intrinsics"]["fx"] == 30.0 and summary["depth_scale"] == 1000.0
    assert summary["depth_m"] == {"frames_read": 3, "min": 0.5, "median": 1.0, "max": 2.0, "valid_fraction": 0.75}
    assert summary["markers"] == {"dictionary": "DICT_4X4_50", "marker_length_m": 0.04}
    assert summary["poses"] == 3 and summary["groundtruth"] == []


def test_text_output(dataset, capsys):
    root, _ = dataset
    assert main(["info", str(root), "--max-frames", "1", "-q"]) == 0
    out = capsys.readouterr().out
    assert "frames       3" in out and "median 0.500" in out and "over 1 frames" in out
    assert "poses.txt for 3 of 3 frames" in out


def _chunks(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    for chunk in rerun.chunk.RrdReader(path).stream():
        out.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return out


def _column(batches, suffix: str) -> list:
    values = []
    for batch in batches:
        for name in batch.schema.names:
            if name.endswith(suffix):
                values += batch.column(name).to_pylist()
    return values


def test_rerun_recording_has_cameras_images_depth_and_points(dataset, tmp_path):
    root, poses = dataset
    rrd = tmp_path / "info.rrd"
    assert main(["info", str(root), "--rerun", str(rrd), "-q"]) == 0
    chunks = _chunks(rrd)
    for i in range(len(DEPTHS_M)):
        camera = f"/world/cameras/{i}"
        for path in (camera, f"{camera}/image", f"{camera}/image/depth", f"{camera}/points"):
            assert path in chunks, f"{path} missing; recording has {sorted(chunks)}"
        (translation,) = _column(chunks[camera], "Transform3D:translation")
        np.testing.assert_allclose(np.reshape(translation, 3), poses[i][:3, 3], atol=1e-6)
        (K,) = _column(chunks[f"{camera}/image"], "Pinhole:image_from_camera")
        # rerun stores the 3x3 column-major.
        np.testing.assert_allclose(np.reshape(K, (3, 3)).T, CAMERA.K, atol=1e-6)
        assert _column(chunks[f"{camera}/image"], "Image:buffer")
        assert _column(chunks[f"{camera}/image/depth"], "DepthImage:meter") == [[1.0]]
        (positions,) = _column(chunks[f"{camera}/points"], "Points3D:positions")
        z = np.reshape(positions, (-1, 3))[:, 2]
        np.testing.assert_allclose(z, DEPTHS_M[i], atol=1e-6)  # the plane, in the camera frame
        assert _column(chunks[camera], "frame") == [i]


def test_max_frames_must_be_positive(dataset, capsys):
    root, _ = dataset
    assert main(["info", str(root), "--max-frames", "0"]) == 2
    assert "--max-frames must be at least 1, got 0" in capsys.readouterr().err
