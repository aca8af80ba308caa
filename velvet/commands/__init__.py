"""One module per ``velvet`` subcommand.

Each module defines ``register(subparsers, parents)``, which adds its parser with
``parents=parents`` (the common --rerun/--verbose options) and sets ``func=run`` where
``run(args, recorder) -> int`` is the exit status. cli.COMMAND_MODULES lists them in --help order.
"""
