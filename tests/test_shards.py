"""The shard executor: plans, done markers, resume, failures, local processes and Ray."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from demoforge.errors import InputError
from demoforge.pipelines.machinery.shards import (
    ExecutorConfig,
    ResumeError,
    Shard,
    ShardBugError,
    ShardError,
    default_shard_size,
    plan_shards,
    run_sharded,
)


def square_shard(job: dict, shard: Shard, shard_dir: Path) -> dict:
    """Writes the squares of the shard's items; fails on ``job['fail']`` and on the item
    written in the file ``job['bad']`` (a corrupt input that can be fixed)."""
    bad = Path(job["bad"]).read_text() if job.get("bad") and Path(job["bad"]).exists() else ""
    for item in shard.items:
        if item == job.get("fail") or str(item) == bad:
            raise InputError(f"episode {item}: bad input")
    (shard_dir / "squares.json").write_text(json.dumps([i * i for i in shard.items]))
    log = job.get("log")
    if log:
        with open(log, "a") as f:
            f.write(f"{shard.id}\n")
    return {"n": len(shard.items)}


def merge_squares(done: list[tuple[Shard, Path, dict]], out: Path) -> None:
    out.mkdir(parents=True)
    values = [v for _, d, _ in done for v in json.loads((d / "squares.json").read_text())]
    (out / "squares.json").write_text(json.dumps(values))


def run(out: Path, job: dict, executor=ExecutorConfig(), resume=False, items=range(10)):
    return run_sharded(
        out,
        {"job": {k: v for k, v in job.items() if k != "log"}, "input": "x"},
        plan_shards(list(items), 3),
        square_shard,
        job,
        merge_squares,
        executor=executor,
        resume=resume,
    )


def test_plan_is_deterministic_and_covers_items():
    shards = plan_shards(range(10), 3)
    assert [s.items for s in shards] == [(0, 1, 2), (3, 4, 5), (6, 7, 8), (9,)]
    assert shards[1].id == "shard-00001"
    assert default_shard_size(20) == 1 and default_shard_size(1600) == 25
    assert default_shard_size(100_000) == 200


@pytest.mark.parametrize(
    "executor", [ExecutorConfig(workers=1), ExecutorConfig(workers=2)], ids=["1", "2"]
)
def test_output_is_the_same_for_any_worker_count(tmp_path, executor):
    summaries = run(tmp_path / "out", {}, executor)
    assert [s["n"] for s in summaries] == [3, 3, 3, 1]
    assert json.loads((tmp_path / "out" / "squares.json").read_text()) == [i * i for i in range(10)]
    assert not (tmp_path / "out.partial").exists()


def test_failed_shard_is_named_and_finished_shards_are_resumed(tmp_path):
    out, log, bad = tmp_path / "out", tmp_path / "log.txt", tmp_path / "bad.txt"
    bad.write_text("7")
    job = {"bad": str(bad), "log": str(log)}
    with pytest.raises(ShardError, match=r"shard-00002 \(items 6-8\).*episode 7"):
        run(out, job)
    assert not out.exists()
    shards = sorted(p.name for p in (tmp_path / "out.partial" / "shards").iterdir())
    assert shards == ["shard-00000", "shard-00001", "shard-00003"]
    bad.unlink()  # the input is fixed; the config is the same
    log.write_text("")
    run(out, job, resume=True)
    assert log.read_text().split() == ["shard-00002"]
    assert json.loads((out / "squares.json").read_text()) == [i * i for i in range(10)]


def test_resume_of_other_work_is_refused_naming_the_parameter(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(ShardError):
        run(out, {"fail": 4})
    with pytest.raises(ResumeError, match=r"job: .*fail.*4.*-> .*fail.*5"):
        run(out, {"fail": 5}, resume=True)
    run(out, {}, resume=False)  # a fresh run starts over
    assert out.exists()
    with pytest.raises(ResumeError, match="the output was made with other parameters"):
        run(out, {"other": 1}, resume=True)
    assert run(out, {}, resume=True) == []  # complete already


def test_ray_executor_gives_the_same_output(tmp_path):
    run(tmp_path / "ray", {}, ExecutorConfig(kind="ray", workers=2))
    run(tmp_path / "local", {}, ExecutorConfig(workers=1))
    assert (tmp_path / "ray" / "squares.json").read_text() == (
        tmp_path / "local" / "squares.json"
    ).read_text()


def test_a_changed_or_missing_shard_file_redoes_that_shard(tmp_path, caplog):
    out, log, bad = tmp_path / "out", tmp_path / "log.txt", tmp_path / "bad.txt"
    bad.write_text("7")
    job = {"bad": str(bad), "log": str(log)}
    with pytest.raises(ShardError):
        run(out, job)
    shards = tmp_path / "out.partial" / "shards"
    (shards / "shard-00000" / "squares.json").write_text("[0, 1, 5]")  # same size, other bytes
    (shards / "shard-00001" / "squares.json").unlink()
    bad.unlink()
    log.write_text("")
    with caplog.at_level("WARNING", logger="demoforge.pipelines.machinery.shards"):
        run(out, job, resume=True)
    assert sorted(log.read_text().split()) == ["shard-00000", "shard-00001", "shard-00002"]
    assert "shard-00000: squares.json changed since the shard finished" in caplog.text
    assert "shard-00001: squares.json is missing" in caplog.text
    assert json.loads((out / "squares.json").read_text()) == [i * i for i in range(10)]


def buggy_shard(job: dict, shard: Shard, shard_dir: Path) -> dict:
    return {"n": list(zip(shard.items, [], strict=True))}  # a bug, not the input's fault


@pytest.mark.parametrize("workers", [1, 2])
def test_a_bug_in_a_shard_stays_a_bug(tmp_path, workers):
    """A shard that fails with an exception that is no ``DemoforgeError`` fails the run as a
    bug (``ShardBugError``: the CLI exits 1 with the traceback), naming the shard; the
    worker's own traceback travels with it."""
    import traceback

    out = tmp_path / "out"
    with pytest.raises(ShardBugError, match=r"shard-00000 \(items 0-2\): ValueError: zip") as e:
        run_sharded(
            out, {"input": "x"}, plan_shards(range(4), 3), buggy_shard, {}, merge_squares,
            executor=ExecutorConfig(workers=workers), resume=False,
        )  # fmt: skip
    assert not isinstance(e.value, ValueError)
    assert "buggy_shard" in "".join(traceback.format_exception(e.value))
    assert not out.exists()


class StreamingSquares:
    """A ``StreamingMerge`` that appends each shard's squares as it is added and logs the
    add into the job's log, beside the shards' own runs."""

    def __init__(self, log: Path) -> None:
        self.log, self.values = log, []

    def add(self, shard: Shard, shard_dir: Path, _summary: dict, tmp: Path) -> None:
        tmp.mkdir(parents=True, exist_ok=True)
        self.values += json.loads((shard_dir / "squares.json").read_text())
        with open(self.log, "a") as f:
            f.write(f"merged-{shard.id}\n")

    def finish(self, done: list, tmp: Path) -> None:
        assert len(done) == 4
        (tmp / "squares.json").write_text(json.dumps(self.values))


def run_streaming(out: Path, job: dict, log: Path, executor=ExecutorConfig(), resume=False):
    return run_sharded(
        out,
        {"job": {k: v for k, v in job.items() if k != "log"}, "input": "x"},
        plan_shards(list(range(10)), 3),
        square_shard,
        job,
        StreamingSquares(log),
        executor=executor,
        resume=resume,
    )


def test_a_streaming_merge_takes_each_shard_as_it_finishes_in_plan_order(tmp_path):
    out, log = tmp_path / "out", tmp_path / "log.txt"
    run_streaming(out, {"log": str(log)}, log)
    events = log.read_text().split()
    ids = [f"shard-0000{i}" for i in range(4)]
    assert events == [e for i in ids for e in (i, f"merged-{i}")]  # not all runs, then merges
    assert json.loads((out / "squares.json").read_text()) == [i * i for i in range(10)]
    two = tmp_path / "two"
    run_streaming(two, {}, tmp_path / "log2.txt", ExecutorConfig(workers=2))
    assert (two / "squares.json").read_text() == (out / "squares.json").read_text()
    merged = (tmp_path / "log2.txt").read_text().split()
    assert merged == [f"merged-{i}" for i in ids]


def test_a_streaming_merge_stops_at_a_failed_shard_and_resume_completes(tmp_path):
    out, log, bad = tmp_path / "out", tmp_path / "log.txt", tmp_path / "bad.txt"
    bad.write_text("4")
    job = {"bad": str(bad), "log": str(log)}
    with pytest.raises(ShardError, match=r"shard-00001 \(items 3-5\)"):
        run_streaming(out, job, log)
    assert "merged-shard-00000" in log.read_text().split()
    assert "merged-shard-00002" not in log.read_text().split()
    assert not out.exists() and not list(tmp_path.glob(".out.tmp-*"))
    bad.unlink()
    log.write_text("")
    run_streaming(out, job, log, resume=True)
    events = log.read_text().split()
    assert [e for e in events if not e.startswith("merged")] == ["shard-00001"]
    assert json.loads((out / "squares.json").read_text()) == [i * i for i in range(10)]
