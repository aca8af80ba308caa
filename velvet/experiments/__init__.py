"""Experiments: the paper's evaluation end to end (``velvet reproduce``), resumable, on a process pool or a cluster.

- :mod:`velvet.experiments.dag`: stages with completion markers (finished stages are not redone).
- :mod:`velvet.experiments.executor`: where tasks run (this process, a local pool, Dask distributed).
- :mod:`velvet.experiments.offline`: the offline stage from synthetic recordings with velvet's commands.
- :mod:`velvet.experiments.feasibility`: recognition and the feasibility study's tasks (paper Sec. IV-B).
- :mod:`velvet.experiments.clearing`: clutter clearing with and without pull-in (paper Sec. IV-C).
- :mod:`velvet.experiments.report`: Table II, Fig. 8, the paper's values and qualitative findings.
- :mod:`velvet.experiments.reproduce`: the DAG and its configs (full, ``--quick``).
"""
