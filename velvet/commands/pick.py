"""``velvet pick [SCENE] --db DB --object NAME``: pick one database object off the simulated table (Fig. 4).

Also the shared part of ``velvet clear`` (options, set-up, report, summary lines).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from ..fileio import atomic_write_json, to_jsonable, write_config
from ..viz import Recorder
from . import COMMANDS
from ._checks import check_outputs, check_seed, print_json

log = logging.getLogger(__name__)

#: Version of the JSON report layout.
REPORT_FORMAT = 1


def add_execution_options(parser: argparse.ArgumentParser) -> None:
    """Options shared by ``velvet pick`` and ``velvet clear``."""
    parser.add_argument("--db", type=Path, required=True, metavar="DB",
                        help="the model database file (the objects' convex decompositions are kept in DB.convex/ "
                             "beside it, when its folder is writable)")
    parser.add_argument("--seed", type=int, default=0,
                        help="random seed of the table, the sensor noise, IK restarts and planning (default: 0)")
    parser.add_argument("--no-pull-in", action="store_true", help="close and squeeze without the belts' pull-in")
    parser.add_argument("--pose-noise", type=float, nargs=2, default=(0.0, 0.0), metavar=("MM", "DEG"),
                        help="move the grasp pose the executor uses by MM millimetres and turn it by DEG degrees "
                             "(random directions per grasp; default: 0 0)")
    parser.add_argument("--flavor", "--flavour", choices=("pinch", "envelope"), default=None, dest="flavour",
                        help="use only grasps of this flavour (default: all stored grasps)")
    parser.add_argument("--verified", choices=("prefer", "only", "ignore"), default="prefer",
                        help="grasps that `velvet plan --verify` tested in simulation: prefer = those that held "
                             "first, untested next, failed last (the paper's ranking within each; without stored "
                             "outcomes it is the paper's ranking); only = just those that held; ignore = the "
                             "paper's ranking (default: prefer)")
    parser.add_argument("--max-looks", type=int, default=None, help="stop after this many looks")
    parser.add_argument("--gui", action="store_true", help="show a pybullet window (needs a display)")
    parser.add_argument("--report", type=Path, default=None, metavar="FILE.json",
                        help="JSON report (default: <DB>.<command>.json next to the database)")
    parser.add_argument("--json", action="store_true", help="print a one-line JSON summary instead of text lines")


def register(subparsers, parents) -> None:
    parser = subparsers.add_parser(
        "pick", parents=parents, help=COMMANDS["pick"],
        description=(
            "Pick one database object off a simulated table with the KUKA arm and the Velvet Fingers (the paper's "
            "Fig. 4): the wrist camera looks, velvet's recogniser finds the object, its stored grasps in the "
            "detected pose are ranked (energy / max energy + 1 - cos of the wrist rotation), the first feasible "
            "one (IK, collision-free pre-grasp and grasp, RRT-Connect path) is executed: approach, close, pull in, "
            "lift 10 cm, hold 2 s, verify, drop over the bin area. Without SCENE the object stands alone at a "
            "seeded pose; SCENE is a JSON file {\"objects\": [{\"name\": ..., \"xy_yaw\": [x, y, yaw_rad]}]} of "
            "database objects on the table (x, y in metres from the table centre). Writes a JSON report; exit "
            "status 0 when the object was placed, 1 when not."),
        epilog="example: velvet pick --db out/velvet.db --object box_flat --seed 3")
    parser.add_argument("scene", type=Path, nargs="?", default=None, metavar="SCENE",
                        help="JSON scene of database objects on the table (default: the object alone)")
    parser.add_argument("--object", required=True, metavar="NAME", help="the object to pick")
    add_execution_options(parser)
    parser.set_defaults(func=run)


def check_execution_arguments(args: argparse.Namespace) -> None:
    check_seed(args.seed)
    mm, deg = args.pose_noise
    if not (math.isfinite(mm) and math.isfinite(deg) and mm >= 0 and deg >= 0):
        raise ConfigError(f"--pose-noise needs two finite numbers >= 0 (millimetres, degrees), got {mm} {deg}")
    if args.max_looks is not None and args.max_looks < 1:
        raise ConfigError(f"--max-looks must be >= 1, got {args.max_looks}")
    if args.gui and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        raise ConfigError("--gui needs a display (DISPLAY is not set); run without --gui, or under X / xvfb-run")
    if not args.db.exists():
        raise ConfigError(f"{args.db}: no such database; build one with `velvet scan`, `velvet plan` and "
                          "`velvet train`")


def pick_config(args: argparse.Namespace):
    from ..execution.pick import PickConfig

    return PickConfig(pull_in=not args.no_pull_in, flavour=args.flavour, verified_grasps=args.verified,
                      pose_noise_m=args.pose_noise[0] / 1000.0, pose_noise_rad=math.radians(args.pose_noise[1]))


def decomposition_cache(db_path: Path) -> str | None:
    """The folder beside the database where the objects' convex decompositions are kept between runs
    (``<DB>.convex/``; coacd needed 92 s for a scanned ball's 49 parts at load ~6), or None (memory only)
    when the database's folder is not writable."""
    folder = db_path.resolve().parent
    return str(folder / f"{db_path.name}.convex") if os.access(folder, os.W_OK) else None


def read_scene(path: Path, db) -> list[tuple[str, np.ndarray]]:
    """[(name, T_world_object)] of a SCENE file (objects standing as stored on the table)."""
    from ..execution.scene import CellConfig
    from ..geometry import from_rotvec

    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise ConfigError(f"{path}: cannot be read as a JSON scene ({error})") from None
    entries = data.get("objects") if isinstance(data, dict) else None
    if not isinstance(entries, list):
        raise ConfigError(f"{path}: needs {{\"objects\": [{{\"name\": NAME, \"xy_yaw\": [x, y, yaw_rad]}}, ...]}}")
    top = CellConfig().world.table_height_m
    out = []
    for k, entry in enumerate(entries):
        try:
            name = str(entry["name"])
            x, y, yaw = (float(v) for v in entry["xy_yaw"])
        except (KeyError, TypeError, ValueError):
            raise ConfigError(f"{path}: objects[{k}] needs \"name\" and \"xy_yaw\": [x, y, yaw_rad]") from None
        if not all(math.isfinite(v) for v in (x, y, yaw)):
            raise ConfigError(f"{path}: objects[{k}] ({name}) has a non-finite xy_yaw")
        mesh = db.get_object(name).mesh  # unknown name -> DatabaseError listing the names
        T = from_rotvec(np.array([0.0, 0.0, yaw]), np.array([x, y, top - mesh.vertices[:, 2].min()]))
        out.append((name, T))
    return out


def execute(args: argparse.Namespace, recorder: Recorder, *, command: str, on_table: list[str] | None,
            scene: list | None, only: str | None) -> int:
    """Set up the table (seeded poses for ``on_table``, or the ``scene``), clear it (or pick ``only``),
    write the report, print the summary. Exit status 0 when everything asked for was placed, else 1."""
    from ..db import ModelDatabase
    from ..execution.pick import ClearConfig, load_table_objects, open_session
    from ..execution.config import ObjectConfig
    from ..execution.scene import CellConfig, seeded_table

    check_execution_arguments(args)
    report_path = args.report or args.db.with_name(f"{args.db.name}.{command}.json")
    check_outputs({"--report": report_path}, db=args.db, with_config=True)
    config = pick_config(args)
    cell_config = CellConfig(objects=replace(ObjectConfig(), cache_dir=decomposition_cache(args.db)))
    rng = np.random.default_rng(args.seed)
    with ModelDatabase.open(args.db, create=False, readonly=True) as db:
        if scene is not None:
            names = [name for name, _ in scene]
            if len(set(names)) != len(names):
                raise ConfigError(f"{args.scene}: each object may stand on the table once")
            poses = [T for _, T in scene]
            table_objects = load_table_objects(db, names)
        else:
            names = list(on_table)
            table_objects = load_table_objects(db, names)
            poses = seeded_table([(o.name, o.mesh) for o in table_objects], rng=rng, config=cell_config)
        if only is not None and only not in names:
            raise ConfigError(f"--object {only}: it is not on the table of {args.scene}")
        session = open_session(db, names, poses, config=config, cell_config=cell_config,
                               rng=np.random.default_rng([args.seed, 1]), recorder=recorder, gui=args.gui,
                               table_objects=table_objects)
    clear = ClearConfig(pick=config) if args.max_looks is None else ClearConfig(pick=config, max_looks=args.max_looks)
    with session.cell:
        result = session.clear(config=clear, only=only)
    look = session.look_pose
    report = {"format": REPORT_FORMAT, "command": command, "db": str(args.db), "seed": args.seed,
              "objects": names, "target": only, "pull_in": config.pull_in,
              "pose_noise": {"mm": args.pose_noise[0], "deg": args.pose_noise[1]},
              "camera_appearance": {o.name: o.appearance for o in table_objects},
              "look_pose": {"eye_m": [round(float(v), 4) for v in look.eye_m], "step_back_m": round(look.step_back_m, 4),
                            "nearest_depth_m": round(look.nearest_depth_m, 4) if math.isfinite(look.nearest_depth_m)
                            else None},
              **result.report()}
    atomic_write_json(report_path, report)
    write_config(report_path, config)
    wanted = [only] if only is not None else names
    ok = all(n in result.retrieved for n in wanted)
    if args.json:
        print_json({"report": str(report_path), "attempts": result.attempts, "successes": result.successes,
                    "drops": result.drops, "retrieved": list(result.retrieved), "remaining": list(result.remaining),
                    "nothing_to_do": result.nothing_to_do, "stop_reason": result.stop_reason})
        return 0 if ok else 1
    if result.nothing_to_do:
        print("nothing to do: the wrist camera sees no database object on the table")
    for pick in result.picks:
        for rejection in pick.rejected:
            print(f"{pick.object_name}: grasp {rejection.grasp_id} (rank {rejection.rank}) infeasible: "
                  f"{rejection.reason}: {rejection.message}")
        if pick.attempt is None:
            print(f"{pick.object_name}: no feasible grasp among the {len(pick.rejected)} ranked")
        else:
            a = pick.attempt
            state = "placed" if a.success else f"failed ({a.reason})"
            print(f"{pick.object_name}: grasp {a.grasp_id} {state}: {a.message} ({pick.wall_s:.1f} s wall, "
                  f"{pick.sim_time_s:.1f} s simulated)")
    for name in result.never_detected:
        print(f"{name}: not recognised in any look (left on the table)")
    for name, look in result.false_detections:
        print(f"{name}: detected in look {look + 1} where no such object stands (ignored)")
    print(f"{result.successes} of {len(wanted)} placed in {result.attempts} attempts ({result.drops} dropped), "
          f"{result.looks} looks, {result.wall_s:.1f} s wall for {result.sim_time_s:.1f} s simulated")
    print(f"report: {report_path}")
    return 0 if ok else 1


def run(args: argparse.Namespace, recorder: Recorder) -> int:
    from ..db import ModelDatabase

    scene = None
    if args.scene is not None:
        check_execution_arguments(args)
        with ModelDatabase.open(args.db, create=False, readonly=True) as db:
            scene = read_scene(args.scene, db)
    return execute(args, recorder, command="pick", on_table=[args.object], scene=scene, only=args.object)
