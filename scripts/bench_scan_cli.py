"""`velvet scan` as a user runs it: wall time of fresh processes on one 60-view recording (issue 13's goal:
a 60-view scan with the planner-ready mesh in <= 10 s wall at load <= 3).

Makes (or reuses, with --work) a marker map and a `velvet synth scan` recording of --object, then runs
`velvet scan RECORDING --name OBJECT --db <new file> --map MAP` --runs times, each in a fresh process, and
records per run: the wall time of the process (interpreter start-up and imports included), the load
average before and after, and the stage timings of the scan's own report (registration, fusion, meshing
incl. decimation, database). Numba's on-disk cache is warm after the first run of a checkout; the first run
is reported separately for that reason.

With --baseline DIR (another velvet checkout, e.g. `git worktree add /tmp/velvet_old <commit>`), every run
of this checkout is paired with one of the baseline's in the same process set-up (PYTHONPATH=DIR), taken
alternately so that both see the same load; the baseline gets one untimed warm-up run for its numba cache.

    .venv/bin/python scripts/bench_scan_cli.py --out docs/results/bench_scan_cli.json [--baseline /tmp/velvet_old]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VELVET = [sys.executable, "-c", "import sys; from velvet.cli import main; sys.exit(main(sys.argv[1:]))"]


def velvet(*args: str, cwd: Path, checkout: Path | None = None) -> None:
    env = None if checkout is None else {**os.environ, "PYTHONPATH": str(checkout)}
    subprocess.run([*VELVET, *args], cwd=cwd, check=True, stdout=subprocess.DEVNULL, env=env)


def timed_scan(work: Path, recording: str, name: str, db: Path, checkout: Path | None) -> dict:
    """One `velvet scan` in a fresh process: wall time, load before/after, the report's stage timings."""
    db.unlink(missing_ok=True)
    load_before = os.getloadavg()
    started = time.perf_counter()
    velvet("scan", recording, "--name", name, "--db", str(db), "--map", "map.json", "-q", cwd=work, checkout=checkout)
    wall = time.perf_counter() - started
    report = json.loads((work / f"{name}.scan.json").read_text())
    return {"wall_s": round(wall, 3), "load_before": load_before, "load_after": os.getloadavg(),
            "stages_s": {key: round(value, 3) for key, value in report["metrics"]["timings_s"].items()},
            "faces": report["metrics"]["mesh"]["faces"]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=Path("/tmp/velvet_bench_scan_cli"))
    parser.add_argument("--object", default="keg")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "bench_scan_cli.json")
    parser.add_argument("--baseline", type=Path, default=None,
                        help="another velvet checkout to time alternately with this one (see above)")
    args = parser.parse_args()
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    if not (work / "map.json").exists():
        velvet("synth", "markers", "--out", "markers", "--seed", "1", "-q", cwd=work)
        velvet("markers", "markers", "--out", "map.json", "-q", cwd=work)
    recording = f"scan_{args.object}"
    if not (work / recording).exists():
        velvet("synth", "scan", "--object", args.object, "--markers-from", "markers", "--out", recording, "-q",
               cwd=work)
    baseline = None if args.baseline is None else args.baseline.resolve()
    if baseline is not None and not (baseline / "velvet" / "cli.py").is_file():
        parser.error(f"--baseline {baseline}: not a velvet checkout (no velvet/cli.py there)")
    if baseline is not None:
        timed_scan(work, recording, args.object, work / "warmup.db", baseline)
    runs, baseline_runs = [], []
    for k in range(args.runs):
        if baseline is not None:
            baseline_runs.append(timed_scan(work, recording, args.object, work / f"baseline{k}.db", baseline))
            print(f"baseline run {k}: {baseline_runs[-1]['wall_s']:.2f} s wall", flush=True)
        runs.append(timed_scan(work, recording, args.object, work / f"run{k}.db", None))
        print(f"run {k}: {runs[-1]['wall_s']:.2f} s wall at load {runs[-1]['load_before'][0]:.2f}", flush=True)
    walls = [r["wall_s"] for r in runs]
    out = {"object": args.object, "views": len(list((work / recording / "color").iterdir())), "runs": runs,
           "wall_s_median": statistics.median(walls), "wall_s_min": min(walls),
           "goal": "<= 10 s wall at load <= 3 (issue 13)", "cpu_count": os.cpu_count(),
           "python": platform.python_version()}
    if baseline is not None:
        base_walls = [r["wall_s"] for r in baseline_runs]
        out["baseline"] = {"checkout": str(baseline), "commit": _commit(baseline), "runs": baseline_runs,
                           "wall_s_median": statistics.median(base_walls),
                           "speedup_median": round(statistics.median(base_walls) / statistics.median(walls), 3)}
        print(f"baseline median {out['baseline']['wall_s_median']:.2f} s: {out['baseline']['speedup_median']:.2f}x")
    out["commit"] = _commit(ROOT)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    print(f"wrote {args.out}: median {out['wall_s_median']:.2f} s")
    return 0


def _commit(checkout: Path) -> str | None:
    result = subprocess.run(["git", "-C", str(checkout), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    return result.stdout.strip() or None


if __name__ == "__main__":
    raise SystemExit(main())
