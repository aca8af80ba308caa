"""``velvet reproduce --out DIR [--quick] [--cluster ADDRESS]``: the paper's evaluation end to end, resumable."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

from ..errors import ConfigError
from ..viz import Recorder
from . import COMMANDS


def register(subparsers, parents) -> None:
    parser = subparsers.add_parser(
        "reproduce", parents=parents, help=COMMANDS["reproduce"],
        description=(
            "Reproduce the paper's evaluation from synthetic recordings with velvet's own commands: scan the five "
            "objects, train recognition, plan grasps per flavour, then the feasibility study (recognise each S^I "
            "and S^C observation, test every grasp of every detected object up to motion planning: Fig. 8 and "
            "Table II beside the paper's values) and clutter clearing with and without pull-in. Resumable: "
            "finished stages (OUT/<stage>/stage.json) are not redone and a killed run continues where it "
            "stopped. Tasks run in this process (--workers 1), a local process pool, or on a Dask cluster."),
        epilog="example: velvet reproduce --out out/repro --quick --workers 2")
    parser.add_argument("--out", type=Path, required=True, help="output folder (created; reused to resume)")
    parser.add_argument("--quick", action="store_true",
                        help="a small study (1 S^I observation per object, 1 S^C scene, 20 grasps per flavour)")
    parser.add_argument("--workers", type=int, default=2, help="local worker processes (default: %(default)s)")
    parser.add_argument("--cluster", default=None, metavar="ADDRESS",
                        help="run the tasks on a Dask cluster (tcp://host:8786, or local:N for a LocalCluster of N "
                             "processes here); needs `pip install velvet-grasp[cluster]`")
    size = parser.add_argument_group("size (override the full or --quick preset)")
    size.add_argument("--objects", default=None, metavar="A,B", help="paper objects to use (default: all five)")
    size.add_argument("--grasps", type=int, default=None, help="grasps planned per object and flavour")
    size.add_argument("--isolated", type=int, default=None, help="S^I observations per object")
    size.add_argument("--scenes", type=int, default=None, help="S^C scenes")
    size.add_argument("--marker-views", type=int, default=None, help="frames of the marker-map recording")
    size.add_argument("--scan-views", type=int, default=None, help="frames per synthetic scan recording")
    size.add_argument("--planner-steps", type=int, default=None, help="annealing steps per planner chain")
    size.add_argument("--planner-vertices", type=int, default=None, help="surface vertices the planner samples")
    size.add_argument("--chunk", type=int, default=None, help="grasps per feasibility task")
    size.add_argument("--clearing-scenes", type=int, default=None, help="S^C tables cleared per mode (0: none)")
    size.add_argument("--seed", type=int, default=None, help="seed of planning, feasibility and clearing")
    parser.add_argument("--json", action="store_true", help="print the stage summaries as one JSON line")
    parser.set_defaults(func=run)


def resolve_config(args: argparse.Namespace):
    from ..experiments.reproduce import FULL, QUICK

    base = QUICK if args.quick else FULL
    overrides = {"grasps_per_flavour": args.grasps, "isolated": args.isolated, "scenes": args.scenes,
                 "scan_views": args.scan_views, "marker_views": args.marker_views, "planner_steps": args.planner_steps,
                 "planner_max_vertices": args.planner_vertices, "chunk_size": args.chunk,
                 "clearing_scenes": args.clearing_scenes, "seed": args.seed}
    overrides = {k: v for k, v in overrides.items() if v is not None}
    if args.objects is not None:
        overrides["objects"] = tuple(o.strip() for o in args.objects.split(",") if o.strip())
    if "scenes" in overrides and "clearing_scenes" not in overrides:
        overrides["clearing_scenes"] = min(base.clearing_scenes, overrides["scenes"])
    return replace(base, **overrides)


def run(args: argparse.Namespace, recorder: Recorder) -> int:
    from ..experiments.executor import ExecutorSpec
    from ..experiments.reproduce import reproduce

    config = resolve_config(args)
    spec = ExecutorSpec(workers=args.workers, cluster=args.cluster)
    if args.out.exists() and not args.out.is_dir():
        raise ConfigError(f"--out {args.out}: is a file; give a folder")
    size = "quick" if args.quick else "full"
    if any(getattr(args, k) is not None for k in ("objects", "grasps", "isolated", "scenes", "scan_views", "marker_views",
                                                  "planner_steps", "planner_vertices", "chunk", "clearing_scenes", "seed")):
        size += " (overridden)"
    markers = reproduce(args.out, config, spec=spec, size=size)
    if args.json:
        print(json.dumps({name: {"resumed": bool(m.get("resumed")), "seconds": m["seconds"]}
                          for name, m in markers.items()}))
        return 0
    for name, marker in markers.items():
        state = "done before" if marker.get("resumed") else f"{marker['seconds']:.1f} s"
        print(f"{name:12s} {state}")
    print(f"report: {args.out / 'report' / 'report.md'}")
    return 0
