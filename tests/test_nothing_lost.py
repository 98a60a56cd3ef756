"""Nothing already written is lost: no command writes into an input, replaces an existing
file, or deletes a folder it did not make; resume checks the files it reuses; one run at a
time writes an output. The ``demoforge`` command runs as a real process on real files, and
every input tree is hashed before and after."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import textwrap
import typing
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from demoforge.labelers.tracking.clips import ClipSpec
from demoforge.pipelines.demo import DEMO_MARK, prepare_demo_folder, run_demo
from demoforge.pipelines.machinery.atomic import (
    OWNER_FILE,
    NotOursError,
    OutputExistsError,
    claim,
    remove_leftovers,
)
from demoforge.pipelines.track import TrackConfig, track

DEMOFORGE = Path(sys.executable).with_name("demoforge")


def tree_hash(root: Path) -> dict[str, str]:
    """Every file (sha256) and folder under ``root``, by relative path."""
    root = Path(root)
    return {
        p.relative_to(root).as_posix(): (
            hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "folder"
        )
        for p in sorted(root.rglob("*"))
    }


def demoforge(*args: object, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(DEMOFORGE), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=cwd,
        env={**os.environ, "COLUMNS": "40"},  # a narrow terminal: errors stay one line
    )


def assert_refused(result: subprocess.CompletedProcess, *needles: str) -> str:
    """Exit status 2 and one plain ``error:`` line (containing ``needles``); returns it."""
    output = result.stdout + result.stderr
    lines = [line for line in output.splitlines() if line.strip()]
    assert result.returncode == 2, output
    assert len(lines) == 1 and lines[0].startswith("error: "), output
    for needle in needles:
        assert needle in lines[0], output
    return lines[0]


@pytest.fixture
def ds(door_dataset: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "ds"
    shutil.copytree(door_dataset, copy)
    return copy


@pytest.fixture(scope="module")
def tracks(door_dataset: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tracks") / "tracks"
    short = ClipSpec(clip_seconds=2.0, min_seconds=1.0)
    track(TrackConfig(door_dataset, out, clips=short, grid=3, episodes=[0]))
    return out


def test_view_rrd_onto_an_input_or_an_existing_file_is_refused(ds, tracks, tmp_path):
    before, tracks_before = tree_hash(ds), tree_hash(tracks)
    info = ds / "meta" / "info.json"
    result = demoforge("view", ds, "--episode", 0, "--rrd", info)
    assert_refused(result, "lies inside the input")
    result = demoforge("view", tracks, "--rrd", tracks / "clips.parquet")
    assert_refused(result, "lies inside the input")
    notes, old = tmp_path / "notes.txt", tmp_path / "old.rrd"
    notes.write_text("mine")
    old.write_bytes(b"an earlier recording")
    for existing in (notes, old):  # an existing .rrd is refused too: view has no --overwrite
        assert_refused(demoforge("view", ds, "--rrd", existing), "already exists")
    assert notes.read_text() == "mine" and old.read_bytes() == b"an earlier recording"
    assert tree_hash(ds) == before and tree_hash(tracks) == tracks_before


def test_card_never_replaces_a_readme_demoforge_did_not_write(ds):
    (ds / "meta" / "demoforge.json").unlink()  # as a hub dataset: its own card, no card meta
    (ds / "README.md").write_text("# my dataset\n\nnotes of mine\n")
    before = tree_hash(ds)
    assert_refused(demoforge("card", ds), "did not write this card", "left as it is")
    assert tree_hash(ds) == before
    (ds / "README.md").unlink()  # nothing in the way: the card is written
    assert demoforge("card", ds).returncode == 0 and (ds / "README.md").exists()


def test_demo_never_deletes_a_folder_it_did_not_make(tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("years of work")
    assert_refused(demoforge("demo", "--out", mine), "not made by demoforge demo")
    with pytest.raises(NotOursError, match="not made by demoforge demo"):
        run_demo(mine, episodes=6, overwrite=True)
    assert (mine / "thesis.tex").read_text() == "years of work"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"]
    earlier = claim(tmp_path / "earlier", DEMO_MARK)
    (earlier / "door_demo").mkdir()
    with pytest.raises(OutputExistsError, match="--overwrite"):
        prepare_demo_folder(earlier, overwrite=False)
    prepare_demo_folder(earlier, overwrite=True)  # a folder an earlier demo made is replaced
    assert [p.name for p in earlier.iterdir()] == [OWNER_FILE]


def test_collect_action_free_never_deletes_a_folder_named_like_its_copy(tmp_path):
    """``collect --action-free`` collects into ``.OUT.with-actions`` and deletes it at the end:
    a folder of that name that the run did not make is refused, and kept, before any work."""
    theirs = tmp_path / ".data.with-actions"
    theirs.mkdir()
    (theirs / "keep.txt").write_text("mine")
    result = demoforge("collect", "--out", tmp_path / "data", "--action-free", "--episodes", 1)
    assert_refused(result, str(theirs), "already exists")
    assert (theirs / "keep.txt").read_text() == "mine"
    assert not (tmp_path / "data").exists()


def test_augment_refuses_its_own_partial_folder_as_input(ds, tmp_path):
    source = tmp_path / "in.partial"
    ds.rename(source)
    before = tree_hash(source)
    result = demoforge("augment", source, tmp_path / "in")
    assert_refused(result, "working folder of this output")
    assert tree_hash(source) == before and not (tmp_path / "in").exists()


def test_a_pipe_in_an_input_extras_folder_is_refused_not_read(ds, tmp_path):
    """A copy of the extras opens each file: a named pipe would block it for ever."""
    pipe = ds / "extras" / "episode_000000" / "notes"
    os.mkfifo(pipe)
    before = tree_hash(ds)
    result = demoforge("augment", ds, tmp_path / "out")
    last = (result.stdout + result.stderr).strip().splitlines()[-1]
    assert result.returncode == 2 and last.startswith("error: "), result.stdout + result.stderr
    assert str(pipe) in last and "not a file or folder" in last
    assert not (tmp_path / "out").exists() and tree_hash(ds) == before


def test_a_folder_named_like_a_leftover_is_not_deleted(ds, tmp_path):
    before = tree_hash(ds)
    for name in ("out.partial", ".out.tmp-1234abcd"):
        unrelated = tmp_path / name
        unrelated.mkdir()
        (unrelated / "keep.txt").write_text("not demoforge's")
        assert_refused(demoforge("augment", ds, tmp_path / "out"), str(unrelated))
        assert (unrelated / "keep.txt").read_text() == "not demoforge's"
        shutil.rmtree(unrelated)
    assert tree_hash(ds) == before and not (tmp_path / "out").exists()
    ours = claim(tmp_path / ".out.tmp-5678abcd")
    remove_leftovers(tmp_path / "out")  # a leftover with the owner marker is removed
    assert not ours.exists()


def _data(root: Path):
    return pq.read_table(root / "data").sort_by([("index", "ascending")])


def test_a_corrupted_shard_is_redone_on_resume(ds, tmp_path):
    before = tree_hash(ds)
    states = ds / "extras" / "episode_000002" / "states.npz"
    good_states = states.read_bytes()
    broken = np.load(states)["states"]
    broken[3, 0] = np.nan
    np.savez(states, states=broken)
    out = tmp_path / "out"
    first = demoforge("augment", ds, out, "--shard-size", 1, "--no-videos")
    assert first.returncode == 2 and "shard-00002" in first.stdout + first.stderr
    states.write_bytes(good_states)  # the input is fixed; shard 0's output is then damaged
    shard0 = tmp_path / "out.partial" / "shards" / "shard-00000"
    victim = sorted((shard0 / "data").rglob("*.parquet"))[0]
    data = bytearray(victim.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 200] = np.random.default_rng(0).bytes(200)
    victim.write_bytes(bytes(data))
    resumed = demoforge("augment", ds, out, "--shard-size", 1, "--no-videos", "--resume")
    output = resumed.stdout + resumed.stderr
    assert resumed.returncode == 0, output
    assert "shard-00000" in output and "redoing the shard" in output
    fresh = tmp_path / "fresh"
    assert demoforge("augment", ds, fresh, "--shard-size", 1, "--no-videos").returncode == 0
    assert _data(out).equals(_data(fresh))
    assert tree_hash(ds) == before


def test_outputs_inside_inputs_are_refused(ds, tmp_path):
    truth = tmp_path / "truth"
    shutil.copytree(ds / "meta", truth / "meta")
    before, truth_before = tree_hash(ds), tree_hash(truth)
    assert_refused(demoforge("idm", "train", ds, ds / "model"), "lies inside the input")
    score = ("label", "score", ds, "--ground-truth", truth, "--out")
    assert_refused(demoforge(*score, ds / "score"), "lies inside the input")
    assert_refused(demoforge(*score, truth / "score"), "lies inside the input")
    actions = ("label", "score", ds, "--ground-truth", truth / "ground_truth" / "actions.parquet")
    assert_refused(demoforge(*actions, "--out", truth / "score"), "lies inside the input")
    tracks = tmp_path / "tracks"
    result = demoforge("track", ds, tracks, "--as-features", tracks / "feat")
    assert_refused(result, "the other output")
    assert not tracks.exists()
    assert tree_hash(ds) == before and tree_hash(truth) == truth_before


HOLD_LOCK = textwrap.dedent(
    """
    import sys
    from demoforge.pipelines.machinery.guard import output_lock
    with output_lock(sys.argv[1]):
        print("locked", flush=True)
        sys.stdin.read()
    """
)


def test_a_second_writer_of_one_output_is_refused_naming_the_pid(ds, tmp_path):
    out = tmp_path / "out"
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD_LOCK, str(out)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        result = demoforge("augment", ds, out)
        assert_refused(result, "another run is writing this output", f"pid {holder.pid}")
        assert not out.exists() and not (tmp_path / "out.partial").exists()
    finally:
        holder.communicate("", timeout=30)
    assert not (tmp_path / ".out.lock").exists()  # released and removed when the run ends


OUTPUT_PARAMS = {"out", "rrd", "as_features"}
INPUT_PARAMS = {"source", "path", "paths", "dataset", "labeled", "ground_truth", "idm"}
INPUT_PARAMS |= {"run_a", "run_b", "sources"}


def _path_params(command) -> list[str]:
    """The parameters whose values are paths (``Path``, ``Path | None``, ``list[Path]``)."""
    names = []
    for param in command.params:
        annotation = param.type_descriptor.annotation
        if annotation is Path or Path in typing.get_args(annotation):
            names.append(param.name)
    return names


def _commands(group, prefix=()) -> dict[tuple[str, ...], object]:
    """Every leaf command of the app, by its path (``("eval", "sim")``)."""
    found = {}
    for name, command in group.commands.items():
        if hasattr(command, "commands"):
            found |= _commands(command, (*prefix, name))
        else:
            found[(*prefix, name)] = command
    return found


def _bad_invocations(ds: Path, tmp_path: Path) -> dict[tuple[tuple[str, ...], str], list]:
    """Per command and output parameter: a command line whose output lies inside ``ds`` (or,
    for commands without inputs, an existing folder that is not theirs)."""
    mine = tmp_path / "mine"
    return {
        (("collect",), "out"): ["collect", "--out", ds],
        (("augment",), "out"): ["augment", ds, ds / "x"],
        (("merge",), "out"): ["merge", ds, ds, "--out", ds / "m"],
        (("view",), "rrd"): ["view", ds, "--rrd", ds / "meta" / "info.json"],
        (("query",), "out"): ["query", ds, "-q", "SELECT 1", "--format", "json", "--out", ds / "q"],
        (("eval", "sim"), "out"): ["eval", "sim", "--policy", "zero", "--dataset", ds, "--out"]
        + [ds / "run"],
        (("eval", "offline"), "out"): ["eval", "offline", "--policy", "zero", "--dataset", ds]
        + ["--out", ds / "run"],
        (("train",), "out"): ["train", ds, ds / "policy"],
        (("idm", "train"), "out"): ["idm", "train", ds, ds / "model"],
        (("label", "run"), "out"): ["label", ds, ds / "labeled", "--idm", ds],
        (("label", "score"), "out"): ["label", "score", ds, "--ground-truth", ds, "--out"]
        + [ds / "score"],
        (("track",), "out"): ["track", ds, ds / "tracks"],
        (("track",), "as_features"): ["track", ds, tmp_path / "t", "--as-features", ds / "f"],
        (("demo",), "out"): ["demo", "--out", mine],
    }


def test_every_command_that_writes_is_guarded(ds, tmp_path):
    import typer.main

    from demoforge.pipelines.cli import app

    commands = _commands(typer.main.get_command(app))
    outputs = set()
    for name, command in commands.items():
        params = _path_params(command)
        assert set(params) <= OUTPUT_PARAMS | INPUT_PARAMS, (name, params)
        outputs |= {(name, p) for p in params if p in OUTPUT_PARAMS}
    bad = _bad_invocations(ds, tmp_path)
    assert outputs == set(bad)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    before, mine_before = tree_hash(ds), tree_hash(tmp_path / "mine")
    for (name, param), argv in sorted(bad.items()):
        result = demoforge(*argv)
        line = assert_refused(result)
        assert any(
            reason in line
            for reason in ("inside the", "already exists", "not made by demoforge demo")
        ), (name, param, line)
    assert tree_hash(ds) == before and tree_hash(tmp_path / "mine") == mine_before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "mine"]
