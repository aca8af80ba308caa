#!/usr/bin/env python
"""Speed of `velvet markers` against raw cv2.aruco detection on the same images.

A synthetic recording of 200 views of a table with 20 markers (sensor model on). Measured in one run,
each timing the best of --repeat passes with the files in the OS cache:

- raw cv2.aruco: the loop a user of OpenCV writes - cv2.imread each colour image and
  ArucoDetector(dictionary, DetectorParameters()).detectMarkers on it; also with velvet's detector
  parameters (sub-pixel refinement), and detection alone on images already in memory;
- `velvet markers DATASET --out map.json` run in-process (velvet.cli.main: detection, depth,
  observation model, gtsam graph with marginals, writing map, trajectory and report), and the same
  command as a fresh process (adds interpreter start-up and imports), --repeat-fresh times, each
  run right after a raw pass so that a drifting machine load hits both alike.

Goal (issue 4): the whole `velvet markers` run <= 1.5 x the raw detection time + 1 s.

    .venv/bin/python scripts/bench_markers.py --out out/bench_markers.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from velvet import cli
from velvet.acquisition import AcquisitionConfig, load_dictionary, make_detector
from velvet.datasets import open_dataset
from velvet.datasets.synth.generate import SynthConfig, synth_markers
from velvet.datasets.synth.scene import MarkerConfig
from velvet.fileio import atomic_write_json

GOAL_FACTOR, GOAL_OFFSET_S = 1.5, 1.0


def _best(function, repeat: int) -> tuple[float, float]:
    """(best wall seconds, CPU seconds of that pass: all threads of this process)."""
    best = (np.inf, np.inf)
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        function()
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        best = min(best, (wall, cpu))
    return best


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("out/bench_markers.json"))
    parser.add_argument("--data", type=Path, default=Path("out/bench_markers_data"), help="the recording (made if missing)")
    parser.add_argument("--views", type=int, default=200)
    parser.add_argument("--markers", type=int, default=20)
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--repeat-fresh", type=int, default=5,
                        help="fresh-process runs, each paired with a raw pass (default 5)")
    parser.add_argument("--seed", type=int, default=5)
    args = parser.parse_args(argv)

    if not (args.data / "camera.json").exists():
        synth = SynthConfig(n_views=args.views, markers=MarkerConfig(count=args.markers, layout="random"))
        synth = replace(synth, render=replace(synth.render, supersampling=1))
        t0 = time.perf_counter()
        synth_markers(args.data, config=synth, seed=args.seed, overwrite=True)
        print(f"rendered {args.views} views in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    dataset = open_dataset(args.data)
    paths = [str(dataset.color_path(i)) for i in range(len(dataset))]
    dictionary = load_dictionary(dataset.markers.dictionary)
    raw_detector = cv2.aruco.ArucoDetector(dictionary, cv2.aruco.DetectorParameters())
    our_detector = make_detector(dictionary, config=AcquisitionConfig())
    counts = []

    def raw_loop(detector, record=False):
        for path in paths:
            grey = cv2.cvtColor(cv2.imread(path), cv2.COLOR_BGR2GRAY)
            _corners, ids, _ = detector.detectMarkers(grey)
            if record:
                counts.append(0 if ids is None else len(ids))

    def raw_loop_default():
        raw_loop(raw_detector)

    load_before = os.getloadavg()
    raw_loop(raw_detector, record=True)  # warm the OS file cache and OpenCV
    t_raw = _best(lambda: raw_loop(raw_detector), args.repeat)
    t_raw_subpix = _best(lambda: raw_loop(our_detector), args.repeat)
    greys = [cv2.cvtColor(cv2.imread(p), cv2.COLOR_BGR2GRAY) for p in paths]
    t_detect_only = _best(lambda: [raw_detector.detectMarkers(g) for g in greys], args.repeat)
    del greys

    with tempfile.TemporaryDirectory() as tmp:
        map_path = Path(tmp) / "map.json"
        argv_cli = ["markers", str(args.data), "--out", str(map_path), "-q"]
        cli.main(argv_cli)  # warm-up (numba kernels load from their cache)
        t_ours = _best(lambda: cli.main(argv_cli), args.repeat)
        report = json.loads(map_path.with_suffix("").with_name("map.report.json").read_text())
        env = dict(os.environ, VELVET_PROGRESS="0")

        def fresh_process():
            subprocess.run([sys.executable, "-m", "velvet.cli", *argv_cli], check=True, env=env,
                           stdout=subprocess.DEVNULL)

        # A shared machine drifts by tens of percent within a minute: fresh-process runs alternate
        # with raw passes, so each pair sees the same conditions; the goal compares the best of each.
        pairs = [(_best(raw_loop_default, 1)[0], _best(fresh_process, 1)[0]) for _ in range(args.repeat_fresh)]
        t_process = min(p[1] for p in pairs)
        t_raw_paired = min(p[0] for p in pairs)

    load_after = os.getloadavg()
    (t_raw, c_raw), (t_raw_subpix, c_raw_subpix), (t_detect_only, c_detect_only) = t_raw, t_raw_subpix, t_detect_only
    (t_ours, c_ours) = t_ours
    t_raw = min(t_raw, t_raw_paired)  # the fastest raw pass of the run: the strictest budget
    budget = GOAL_FACTOR * t_raw + GOAL_OFFSET_S
    result = {
        "description": "velvet markers vs raw cv2.aruco detection on the same images (best of repeats, warm cache)",
        "recording": {"path": str(args.data), "views": len(dataset), "markers": args.markers,
                      "resolution": [dataset.camera.width, dataset.camera.height],
                      "detections_per_view_median": float(np.median(counts)), "detections_total": int(sum(counts))},
        "cpu_count": os.cpu_count(), "opencv_threads": cv2.getNumThreads(),
        "load_average_1_5_15_min": {"before": load_before, "after": load_after,
                                    "note": "the machine is shared: a load above the core count slows every figure"},
        "raw_cv2_aruco_s": {"imread_and_detect_default_params": t_raw, "imread_and_detect_subpix": t_raw_subpix,
                            "detect_only_in_memory": t_detect_only},
        "raw_cv2_aruco_cpu_s": {"imread_and_detect_default_params": c_raw, "imread_and_detect_subpix": c_raw_subpix,
                                "detect_only_in_memory": c_detect_only},
        "velvet_markers_s": {"in_process": t_ours, "fresh_process": t_process,
                             "fresh_process_pairs_raw_then_velvet_s": pairs,
                             "fresh_process_budget_from_paired_raw_s": GOAL_FACTOR * t_raw_paired + GOAL_OFFSET_S,
                             "stages_s": report["detection"]["timings_s"]},
        "velvet_markers_cpu_s": {"in_process": c_ours},
        "goal": {"budget_s": budget, "rule": f"<= {GOAL_FACTOR} x raw (imread + detect, default params) + {GOAL_OFFSET_S} s",
                 "met_in_process": t_ours <= budget, "met_fresh_process": t_process <= budget,
                 "ratio_in_process_to_raw": t_ours / t_raw, "cpu_ratio_in_process_to_raw": c_ours / c_raw,
                 "met_in_cpu_time": c_ours <= GOAL_FACTOR * c_raw + GOAL_OFFSET_S},
        "map": {"markers": len(report["graph"]["markers"]), "views_registered": report["graph"]["views_registered"],
                "observations": report["graph"]["observations"]},
    }
    atomic_write_json(args.out, result)
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
