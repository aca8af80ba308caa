"""The stage DAG: finished stages are found by their markers and not redone; changed inputs redo downstream."""

from __future__ import annotations

import json

import pytest

from velvet.experiments.dag import MARKER_NAME, Stage, StageError, read_marker, run_stages


def _stages(calls: list[str], *, value: int = 1, fail_in: str | None = None):
    def writer(name: str):
        def run(ctx):
            calls.append(name)
            if name == fail_in:
                (ctx.staging / "half.txt").write_text("half")
                raise RuntimeError(f"{name} fails")
            upstream = {dep: (path / "out.txt").read_text() for dep, path in ctx.inputs.items()}
            (ctx.staging / "out.txt").write_text(json.dumps({"name": name, "config": ctx.config, "up": upstream}))
            return {"wrote": name}
        return run

    return [Stage("a", writer("a"), {"value": value}), Stage("b", writer("b"), {"k": 2}, after=("a",)),
            Stage("c", writer("c"), {}, after=("b",)), Stage("d", writer("d"), {}, after=())]


def test_finished_stages_are_not_redone(tmp_path):
    calls: list[str] = []
    first = run_stages(tmp_path, _stages(calls))
    assert calls == ["a", "b", "c", "d"]
    assert all(read_marker(tmp_path / n)["inputs_sha256"] == first[n]["inputs_sha256"] for n in "abcd")
    again: list[str] = []
    second = run_stages(tmp_path, _stages(again))
    assert again == []
    assert all(second[n]["resumed"] for n in "abcd")


def test_changed_config_redoes_the_stage_and_what_depends_on_it(tmp_path):
    run_stages(tmp_path, _stages([]))
    calls: list[str] = []
    run_stages(tmp_path, _stages(calls, value=5))
    assert calls == ["a", "b", "c"]  # d does not depend on a
    assert json.loads((tmp_path / "a" / "out.txt").read_text())["config"] == {"value": 5}


def test_a_failed_stage_leaves_no_finished_folder_and_the_rest_is_kept(tmp_path):
    with pytest.raises(RuntimeError):
        run_stages(tmp_path, _stages([], fail_in="b"))
    assert read_marker(tmp_path / "a") is not None
    assert not (tmp_path / "b").exists()
    calls: list[str] = []
    run_stages(tmp_path, _stages(calls))
    assert calls == ["b", "c", "d"]
    assert not (tmp_path / "b" / "half.txt").exists()  # the killed attempt's staging folder was discarded


def test_a_foreign_folder_is_refused(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "mine.txt").write_text("not a stage")
    with pytest.raises(StageError, match="no stage marker"):
        run_stages(tmp_path, _stages([]))
    assert (tmp_path / "a" / "mine.txt").exists()


def test_marker_holds_config_and_summary(tmp_path):
    run_stages(tmp_path, _stages([]))
    marker = json.loads((tmp_path / "b" / MARKER_NAME).read_text())
    assert marker["config"] == {"k": 2} and marker["after"] == ["a"] and marker["summary"] == {"wrote": "b"}


def test_cycles_and_unknown_dependencies_are_refused(tmp_path):
    noop = lambda ctx: {}  # noqa: E731
    with pytest.raises(StageError, match="cycle"):
        run_stages(tmp_path, [Stage("x", noop, {}, after=("y",)), Stage("y", noop, {}, after=("x",))])
    with pytest.raises(StageError, match="unknown stage"):
        run_stages(tmp_path, [Stage("x", noop, {}, after=("nope",))])
