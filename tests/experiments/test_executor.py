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
