"""``velvet clear --db DB --objects a,b,c --seed S``: clear a seeded cluttered simulated table (Fig. 4, repeated)."""

from __future__ import annotations

import argparse

from ..errors import ConfigError
from ..viz import Recorder
from . import COMMANDS
from .pick import add_execution_options, execute


def register(subparsers, parents) -> None:
    parser = subparsers.add_parser(
        "clear", parents=parents, help=COMMANDS["clear"],
        description=(
            "Put database objects on a simulated table at seeded non-overlapping poses and clear it with the KUKA "
            "arm and the Velvet Fingers: look with the wrist camera, recognise, pick the best-scored detection "
            "(ranked stored grasps, first feasible), drop it over the bin area, look again, until nothing is "
            "seen. An object whose grasps fail 3 times is left. Writes a JSON report (attempts, successes, "
            "drops, every rejected grasp's reason); exit status 0 when the table was cleared, 1 when not. "
            "An empty --objects '' is an empty table: nothing to do."),
        epilog="example: velvet clear --db out/velvet.db --objects box_flat,ball,keg --seed 4")
    parser.add_argument("--objects", required=True, metavar="A,B,C",
                        help="comma-separated database objects to put on the table (each once)")
    add_execution_options(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace, recorder: Recorder) -> int:
    names = [n.strip() for n in args.objects.split(",") if n.strip()]
    if len(set(names)) != len(names):
        raise ConfigError(f"--objects {args.objects}: each object may stand on the table once")
    return execute(args, recorder, command="clear", on_table=names, scene=None, only=None)
