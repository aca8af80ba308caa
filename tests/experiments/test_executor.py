"""The same task function gives the same results in this process, on a local process pool and on a Dask cluster."""

from __future__ import annotations

import zlib

import pytest

from velvet.errors import ConfigError
from velvet.experiments.executor import ExecutorSpec, open_executor, run_tasks

#: Payloads of the test tasks (zlib.crc32 is a picklable top-level function every worker can import).
PAYLOADS = {f"t{k}": f"payload {k}".encode() for k in range(6)}


def _results(spec: ExecutorSpec) -> dict:
    out = {}
    with open_executor(spec) as executor:
        run_tasks(executor, zlib.crc32, PAYLOADS, on_result=out.__setitem__)
    return out


def test_local_pool_matches_this_process():
    serial = _results(ExecutorSpec(workers=1))
    assert serial == {k: zlib.crc32(v) for k, v in PAYLOADS.items()}
    assert _results(ExecutorSpec(workers=2)) == serial


@pytest.mark.slow
def test_dask_local_cluster_matches_this_process():
    pytest.importorskip("distributed", reason="the cluster extra is not installed")
    assert _results(ExecutorSpec(cluster="local:2")) == _results(ExecutorSpec(workers=1))


@pytest.mark.parametrize("value", ["local:0", "local:x", "local:"])
def test_bad_local_cluster_size_is_refused(value):
    with pytest.raises(ConfigError, match="local:N"):
        ExecutorSpec(cluster=value)


def test_a_failed_task_raises_in_the_caller():
    with pytest.raises(TypeError):
        with open_executor(ExecutorSpec(workers=1)) as executor:
            run_tasks(executor, zlib.crc32, {"bad": "not bytes"}, on_result=lambda k, v: None)


def test_this_process_hands_each_result_over_before_the_next_task_runs():
    """A resumable stage saves each result in on_result: on one worker a task failing midway must
    leave the results before it saved (they were all held back until the last task ran)."""
    saved = []

    def task(payload):
        if payload == b"stop":
            raise RuntimeError("killed midway")
        return zlib.crc32(payload)

    specs = {"a": b"first", "b": b"second", "c": b"stop", "d": b"never"}
    with pytest.raises(RuntimeError, match="killed midway"):
        with open_executor(ExecutorSpec(workers=1)) as executor:
            run_tasks(executor, task, specs, on_result=lambda key, value: saved.append(key))
    assert saved == ["a", "b"]
