"""BOP results CSV: the written file follows the BOP challenge format, reads back exactly, bad lines are named."""

from __future__ import annotations

import numpy as np
import pytest

from velvet import geometry
from velvet.datasets.bop import BOP_RESULTS_HEADER, BopResult, read_bop_results, write_bop_results
from velvet.errors import DatasetError

#: Rotations are printed with 9 significant digits: a round trip keeps them to ~1e-9.
ROTATION_ROUND_TRIP_ATOL = 1e-8
#: Translations are printed in mm with 6 decimals (1 nm): metres round trip to 1e-9 m.
TRANSLATION_ROUND_TRIP_ATOL_M = 1e-9


def _rows():
    rng = np.random.default_rng(3)
    rows = []
    for k in range(4):
        T = geometry.from_rotvec(rng.normal(size=3), rng.uniform(-0.3, 0.3, 3) + [0, 0, 0.8])
        rows.append(BopResult.from_pose(1 + k // 2, k % 2, 1 + k, float(rng.uniform()), T, time_s=0.25 * k))
    return rows


def test_round_trip_and_format(tmp_path):
    rows = _rows()
    path = write_bop_results(tmp_path / "res.csv", rows)
    lines = path.read_text().splitlines()
    assert lines[0] == ",".join(BOP_RESULTS_HEADER)
    fields = lines[1].split(",")
    assert len(fields[4].split()) == 9 and len(fields[5].split()) == 3
    # t is written in millimetres
    np.testing.assert_allclose([float(v) for v in fields[5].split()], rows[0].t_m * 1000.0, atol=1e-5)
    back = read_bop_results(path)
    assert len(back) == len(rows)
    for a, b in zip(rows, back):
        assert (a.scene_id, a.im_id, a.obj_id) == (b.scene_id, b.im_id, b.obj_id)
        assert a.score == b.score and a.time_s == b.time_s
        np.testing.assert_allclose(b.R, a.R, atol=ROTATION_ROUND_TRIP_ATOL)
        np.testing.assert_allclose(b.t_m, a.t_m, atol=TRANSLATION_ROUND_TRIP_ATOL_M)
        np.testing.assert_allclose(b.T_camera_object, a.T_camera_object, atol=ROTATION_ROUND_TRIP_ATOL)


def test_empty_results_have_only_the_header(tmp_path):
    path = write_bop_results(tmp_path / "res.csv", [])
    assert path.read_text().strip() == ",".join(BOP_RESULTS_HEADER)
    assert read_bop_results(path) == []


def test_columns_in_other_order_are_read(tmp_path):
    path = tmp_path / "res.csv"
    path.write_text("time,obj_id,scene_id,im_id,score,R,t\n0.5,2,1,7,0.9,1 0 0 0 1 0 0 0 1,10 20 300\n")
    (row,) = read_bop_results(path)
    assert (row.scene_id, row.im_id, row.obj_id, row.score, row.time_s) == (1, 7, 2, 0.9, 0.5)
    np.testing.assert_allclose(row.t_m, [0.01, 0.02, 0.3])


@pytest.mark.parametrize("line, words", [
    ("1,0,1,0.5,1 0 0 0 1 0 0 0,0 0 500,-1", "R needs 9"),
    ("1,0,1,0.5,2 0 0 0 1 0 0 0 1,0 0 500,-1", "not a rotation"),
    ("1,x,1,0.5,1 0 0 0 1 0 0 0 1,0 0 500,-1", "must be integers"),
    ("1,0,0,0.5,1 0 0 0 1 0 0 0 1,0 0 500,-1", "obj_id must be >= 1"),
    ("1,0,1,nan,1 0 0 0 1 0 0 0 1,0 0 500,-1", "score must be a finite"),
    ("1,0,1,0.5,1 0 0 0 1 0 0 0 1,0 0 500,-3", "time must be"),
    ("1,0,1,0.5", "4 fields"),
])
def test_malformed_lines_name_file_and_line(tmp_path, line, words):
    path = tmp_path / "res.csv"
    good = "1,0,1,0.5,1 0 0 0 1 0 0 0 1,0 0 500,-1"
    path.write_text(",".join(BOP_RESULTS_HEADER) + "\n" + good + "\n" + line + "\n")
    with pytest.raises(DatasetError, match=words) as info:
        read_bop_results(path)
    assert f"{path}:3" in str(info.value)


def test_missing_header_and_file(tmp_path):
    path = tmp_path / "res.csv"
    path.write_text("1,0,1,0.5,1 0 0 0 1 0 0 0 1,0 0 500,-1\n")
    with pytest.raises(DatasetError, match="header"):
        read_bop_results(path)
    with pytest.raises(DatasetError, match="not found"):
        read_bop_results(tmp_path / "none.csv")
    path.write_text("")
    with pytest.raises(DatasetError, match="empty"):
        read_bop_results(path)


def test_writer_refuses_bad_rows_and_writes_nothing(tmp_path):
    bad = BopResult(1, 0, 1, 0.5, np.eye(3) * 2, np.zeros(3))
    with pytest.raises(DatasetError, match="row 1"):
        write_bop_results(tmp_path / "res.csv", [_rows()[0], bad])
    assert not (tmp_path / "res.csv").exists()
