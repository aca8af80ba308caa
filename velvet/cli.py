"""The ``velvet`` command: one entry point, one module per subcommand (velvet/commands/).

Errors on bad input (:class:`~velvet.errors.VelvetError`) print one clear message and exit with
status 2; a traceback means a bug.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import logging
import os
import signal
import sys
from pathlib import Path

from . import __version__
from .errors import VelvetError
from .fileio import describe_os_error
from .viz import open_recorder

from .commands import COMMANDS

#: The common options every level of the parser accepts, by destination.
COMMON_DESTS = ("rerun", "rerun_spawn", "verbose", "quiet")
#: Separates an option's destination from the parser (level) it was given at in the namespace.
_LEVEL_SEP = "@"


class _PerLevel(argparse.Action):
    """Stores a common option under ``<dest>@<prog>`` of the parser that saw it.

    argparse parses a subcommand into a fresh namespace and then copies every key of it over the
    parent's, so one option declared at two levels (``velvet synth --rerun X scan``) was overwritten
    by the inner level's default. Keyed per level and defaulting to nothing, no level can clobber
    another; :func:`merge_common_options` combines them after parsing.
    """

    def __init__(self, option_strings, dest, *, kind: str, **kwargs) -> None:
        self.kind = kind
        nargs = 0 if kind in ("flag", "count") else None
        super().__init__(option_strings, dest, nargs=nargs, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        key = f"{self.dest}{_LEVEL_SEP}{parser.prog}"
        if self.kind == "count":
            setattr(namespace, key, getattr(namespace, key, 0) + 1)
        elif self.kind == "flag":
            setattr(namespace, key, True)
        else:
            setattr(namespace, key, values)


def _add_common_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("logging")
    group.add_argument("--rerun", metavar="FILE.rrd", type=Path, dest="rerun", action=_PerLevel, kind="value",
                       help="save a rerun recording of what this command did (open with `rerun FILE.rrd`)")
    group.add_argument("--rerun-spawn", dest="rerun_spawn", action=_PerLevel, kind="flag",
                       help="stream to a rerun viewer started now")
    group.add_argument("-v", "--verbose", dest="verbose", action=_PerLevel, kind="count",
                       help="more log output (-vv for debug)")
    group.add_argument("-q", "--quiet", dest="quiet", action=_PerLevel, kind="flag",
                       help="only warnings and errors")


def _common_options() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    _add_common_options(common)
    return common


def merge_common_options(args: argparse.Namespace) -> argparse.Namespace:
    """Combine the common options given at any level into ``rerun``, ``rerun_spawn``, ``verbose``, ``quiet``.

    ``-v`` counts add up over the levels and flags are set if given anywhere; ``--rerun`` given at
    two levels takes the innermost (the last on the command line, as argparse does for a repeated
    option). The per-level keys are removed, so ``vars(args)`` holds the merged values only.
    """
    given: dict[str, list[tuple[int, object]]] = {dest: [] for dest in COMMON_DESTS}
    for key in [k for k in vars(args) if _LEVEL_SEP in k]:
        dest, prog = key.split(_LEVEL_SEP, 1)
        if dest in given:
            given[dest].append((len(prog.split()), getattr(args, key)))
            delattr(args, key)
    rerun = sorted(given["rerun"], key=lambda level_value: level_value[0])
    args.rerun = rerun[-1][1] if rerun else None
    args.rerun_spawn = any(value for _, value in given["rerun_spawn"])
    args.verbose = sum(value for _, value in given["verbose"])
    args.quiet = any(value for _, value in given["quiet"])
    return args


def _subparser_actions(parser: argparse.ArgumentParser):
    # argparse keeps a parser's subcommands in a _SubParsersAction among its actions (no public accessor)
    return [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]


def _give_every_level_the_common_options(parser: argparse.ArgumentParser) -> None:
    """Add the common options to ``parser`` and each parser under it that lacks them (``velvet db``,
    ``velvet eval``, ``velvet convert`` register them on their leaves only), so they work before or
    after any subcommand word."""
    if not any("--rerun" in a.option_strings for a in parser._actions):
        _add_common_options(parser)
    for action in _subparser_actions(parser):
        for child in set(action.choices.values()):
            _give_every_level_the_common_options(child)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``velvet`` parser with the full parser of ``command`` only.

    Other subcommands get a placeholder that only lists their summary, so that running one
    command imports one command module and ``velvet --help`` imports none. The common options
    (--rerun, --rerun-spawn, -v, -q) are accepted at every level: ``velvet -v synth --rerun X scan``
    is ``velvet synth scan --rerun X -v`` (see :func:`merge_common_options`).
    """
    parser = argparse.ArgumentParser(
        prog="velvet",
        description=(
            "Scan objects from RGB-D views among ArUco markers, recognise them in new scenes, and plan "
            "and execute grasps for the Velvet Fingers gripper. Every subcommand has --help."
        ),
    )
    parser.add_argument("--version", action="version", version=f"velvet {__version__}")
    _add_common_options(parser)
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    parents = [_common_options()]
    for name, summary in COMMANDS.items():
        if name == command:
            importlib.import_module(f"velvet.commands.{name}").register(subparsers, parents)
            _give_every_level_the_common_options(subparsers.choices[name])
        else:
            subparsers.add_parser(name, help=summary, add_help=False)
    return parser


def _chosen_command(argv: list[str]) -> str | None:
    """The subcommand named in argv (the first word that is neither an option nor an option's value)."""
    words = iter(argv)
    for word in words:
        if word == "--rerun":  # the only common option that takes a value
            next(words, None)
        elif not word.startswith("-"):
            return word if word in COMMANDS else None
    return None


def _configure_logging(verbose: int, quiet: bool) -> None:
    # INFO by default (progress of long stages), DEBUG from -vv, WARNING with --quiet.
    level = logging.WARNING if quiet else (logging.DEBUG if verbose >= 2 else logging.INFO)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)


#: Exit statuses of a command stopped by a signal (the shell convention 128 + signal number).
EXIT_INTERRUPTED = 128 + signal.SIGINT
EXIT_TERMINATED = 128 + signal.SIGTERM
#: Exit status after the reader of our output went away (`velvet db list | head`): 128 + SIGPIPE.
EXIT_BROKEN_PIPE = 128 + signal.SIGPIPE


#: OSErrors that come from the user's environment (disk, permissions, paths), not from a bug: one line, exit 2.
ENVIRONMENT_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM,
                                errno.ENAMETOOLONG, errno.ENOTDIR, errno.EISDIR, errno.EFBIG})


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that the same clean-up as for Ctrl-C runs (transactions
    roll back, worker processes are stopped, temporary files removed)."""


def _raise_terminated(signum, frame) -> None:
    raise Terminated()


def _silence_stdout() -> None:
    """After a broken pipe: point stdout at /dev/null so that flushing at exit raises nothing."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):
        pass


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = _chosen_command(argv)
    parser = build_parser(command)
    args = merge_common_options(parser.parse_args(argv))
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    _configure_logging(args.verbose, args.quiet)
    previous_sigterm = None
    if threading_is_main():
        previous_sigterm = signal.signal(signal.SIGTERM, _raise_terminated)
    recorder = None
    try:
        recorder = open_recorder(args.rerun, spawn=args.rerun_spawn)
        code = int(args.func(args, recorder) or 0)
        sys.stdout.flush()  # a closed pipe shows up here, inside the handlers below
        return code
    except VelvetError as error:
        print(f"velvet {args.command}: error: {error}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        _silence_stdout()
        return EXIT_BROKEN_PIPE
    except Terminated:
        print(f"velvet {args.command}: terminated", file=sys.stderr)
        return EXIT_TERMINATED
    except KeyboardInterrupt:
        print(f"velvet {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except MemoryError:
        print(f"velvet {args.command}: error: out of memory; make the job smaller (e.g. a coarser --voxel-size or "
              "a smaller --box) or run it on a machine with more memory", file=sys.stderr)
        return 2
    except OSError as error:
        if error.errno not in ENVIRONMENT_ERRNOS:
            raise
        # The environment, not a bug: a full disk, a read-only folder, a path through a file.
        print(f"velvet {args.command}: error: {describe_os_error(error)}", file=sys.stderr)
        return 2
    finally:
        if recorder is not None:
            try:
                recorder.close()
            except Exception as error:  # a recording that cannot be flushed must not hide the result
                logging.getLogger(__name__).warning("the rerun recording could not be closed: %s", error)
        if previous_sigterm is not None:
            signal.signal(signal.SIGTERM, previous_sigterm)


def threading_is_main() -> bool:
    """Signal handlers can only be installed from the main thread (main() may run in a test thread)."""
    import threading

    return threading.current_thread() is threading.main_thread()


if __name__ == "__main__":
    sys.exit(main())
