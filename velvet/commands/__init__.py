"""One module per ``velvet`` subcommand.

Each module ``velvet/commands/<name>.py`` defines ``register(subparsers, parents)``, which adds its
parser with ``parents=parents`` (the common --rerun/--verbose options) and ``help=COMMANDS[name]``
and sets ``func=run`` where ``run(args, recorder) -> int`` is the exit status.

:data:`COMMANDS` is the registry: the CLI lists these summaries for ``velvet --help`` and imports
only the module of the subcommand that runs, so a command does not pay for importing every
stage's libraries (open3d, gtsam, numba kernels) at start-up.
"""

#: Subcommand name -> one-line summary, in ``velvet --help`` order.
COMMANDS = {
    "info": "summarise a recorded RGB-D dataset",
    "convert": "convert TUM RGB-D, Open3D, BOP, image pairs or organized PCD clouds into velvet's format",
    "db": "list, show, export or remove objects of a model database",
    "markers": "build an ArUco marker map, or register views against one",
    "synth": "synthetic RGB-D recordings with ground truth",
    "scan": "scan an object among markers into the model database",
    "fuse": "TSDF-fuse a recording that has camera poses into a mesh",
    "train": "train feature-graph recognition models of database objects (scan views or --from-mesh)",
    "recognize": "recognise database objects in a recorded or BOP scene (BOP results CSV + evidence JSON)",
    "plan": "plan Velvet Fingers grasps of database objects",
    "eval": "score results against ground truth (BOP metrics, recall and precision of recognition)",
    "pick": "pick one database object off a simulated table (wrist camera, recognition, ranked grasps, KUKA + Velvet Fingers)",
    "clear": "clear a seeded cluttered simulated table of database objects into a bin, with or without pull-in",
    "reproduce": "reproduce the paper's evaluation end to end (feasibility study, clutter clearing), resumable",
}
