"""Is a seeded `velvet clear` the same in every process? Runs it N times in fresh interpreters.

Each run gets another PYTHONHASHSEED (string hashing and set order change) and, with ``--no-snap``, the
pipeline uses recognition's poses as they come instead of snapping them (velvet.execution.pick.snap_pose:
Open3D's ICP returns last-bit different poses from call to call), which is how the flip of issue 11 is
reproduced. The reports are compared without their wall-clock timings. Writes
docs/results/eval_reproducibility.json (or ``--out``).

    .venv/bin/python scripts/eval_reproducibility.py --db DB --objects box_flat,box_tall --seed 3 --runs 4
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from velvet.fileio import atomic_write_json

log = logging.getLogger("eval_reproducibility")

ROOT = Path(__file__).resolve().parents[1]
RUN = """import sys
if sys.argv[1] == "no-snap":
    import velvet.execution.pick as pick
    pick.snap_pose = lambda T, grid=None: T
from velvet.cli import main
sys.exit(main(sys.argv[2:]))
"""


def without_wall_times(report: dict) -> dict:
    out = {k: v for k, v in report.items() if k not in ("timings_s", "wall_s", "realtime_factor")}
    out["picks"] = [{k: v for k, v in pick.items() if k not in ("timings_s", "wall_s")} for pick in report["picks"]]
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--db", type=Path, required=True)
    parser.add_argument("--objects", required=True)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--max-looks", type=int, default=2)
    parser.add_argument("--runs", type=int, default=4)
    parser.add_argument("--no-snap", action="store_true", help="use recognition's poses unsnapped (the old pipeline)")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "eval_reproducibility.json")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    started, load_start = time.perf_counter(), os.getloadavg()
    outcomes = []
    with tempfile.TemporaryDirectory() as tmp:
        for run in range(args.runs):
            report_path = Path(tmp) / f"clear_{run}.json"
            command = [sys.executable, "-c", RUN, "no-snap" if args.no_snap else "snap", "clear", "--db", str(args.db),
                       "--objects", args.objects, "--seed", str(args.seed), "--max-looks", str(args.max_looks),
                       "--report", str(report_path)]
            t0 = time.perf_counter()
            done = subprocess.run(command, env=dict(os.environ, PYTHONHASHSEED=str(run)), capture_output=True,
                                  text=True)
            if done.returncode not in (0, 1):
                raise SystemExit(f"run {run} failed ({done.returncode}): {done.stderr[-2000:]}")
            report = without_wall_times(json.loads(report_path.read_text()))
            digest = hashlib.sha256(json.dumps(report, sort_keys=True).encode()).hexdigest()[:12]
            outcomes.append({"run": run, "pythonhashseed": run, "report_sha256": digest,
                             "retrieved": report["retrieved"], "attempts": report["attempts"],
                             "slip_m": [(p["attempt"] or {}).get("slip_m") for p in report["picks"]],
                             "wall_s": round(time.perf_counter() - t0, 1)})
            log.info("run %d: %s %s", run, digest, outcomes[-1]["retrieved"])
    distinct = sorted({o["report_sha256"] for o in outcomes})
    result = {"db": str(args.db), "objects": args.objects.split(","), "seed": args.seed, "max_looks": args.max_looks,
              "snap": not args.no_snap, "runs": outcomes, "distinct_reports": len(distinct),
              "loadavg_start": list(load_start), "loadavg_end": list(os.getloadavg()),
              "seconds": round(time.perf_counter() - started, 1)}
    existing = json.loads(args.out.read_text()) if args.out.exists() else {}
    existing["snap" if not args.no_snap else "no_snap"] = result
    atomic_write_json(args.out, existing)
    print(json.dumps({"snap": not args.no_snap, "distinct_reports": len(distinct), "runs": args.runs}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
