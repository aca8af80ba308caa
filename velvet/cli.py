"""The ``velvet`` command: one entry point, one module per subcommand (velvet/commands/).

Errors on bad input (:class:`~velvet.errors.VelvetError`) print one clear message and exit with
status 2; a traceback means a bug.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from pathlib import Path

from . import __version__
from .errors import VelvetError
from .viz import open_recorder

from .commands import COMMANDS

def _common_options() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    group = common.add_argument_group("logging")
    group.add_argument("--rerun", metavar="FILE.rrd", type=Path,
                       help="save a rerun recording of what this command did (open with `rerun FILE.rrd`)")
    group.add_argument("--rerun-spawn", action="store_true", help="stream to a rerun viewer started now")
    group.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    group.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    return common


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``velvet`` parser with the full parser of ``command`` only.

    Other subcommands get a placeholder that only lists their summary, so that running one
    command imports one command module and ``velvet --help`` imports none.
    """
    parser = argparse.ArgumentParser(
        prog="velvet",
        description=(
            "Scan objects from RGB-D views among ArUco markers, recognise them in new scenes, and plan "
            "and execute grasps for the Velvet Fingers gripper. Every subcommand has --help."
        ),
    )
    parser.add_argument("--version", action="version", version=f"velvet {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    parents = [_common_options()]
    for name, summary in COMMANDS.items():
        if name == command:
            importlib.import_module(f"velvet.commands.{name}").register(subparsers, parents)
        else:
            subparsers.add_parser(name, help=summary, add_help=False)
    return parser


def _chosen_command(argv: list[str]) -> str | None:
    """The subcommand named in argv (the first non-option word), if it is one of ours."""
    word = next((a for a in argv if not a.startswith("-")), None)
    return word if word in COMMANDS else None


def _configure_logging(verbose: int, quiet: bool) -> None:
    # INFO by default (progress of long stages), DEBUG from -vv, WARNING with --quiet.
    level = logging.WARNING if quiet else (logging.DEBUG if verbose >= 2 else logging.INFO)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = _chosen_command(argv)
    parser = build_parser(command)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    _configure_logging(args.verbose, args.quiet)
    recorder = None
    try:
        recorder = open_recorder(args.rerun, spawn=args.rerun_spawn)
        return int(args.func(args, recorder) or 0)
    except VelvetError as error:
        print(f"velvet {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"velvet {args.command}: interrupted", file=sys.stderr)
        return 130
    finally:
        if recorder is not None:
            recorder.close()


if __name__ == "__main__":
    sys.exit(main())
