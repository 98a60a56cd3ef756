"""The error taxonomy at the command line: a user error (``DemoforgeError``, an OS error about
a path) is one line and exit status 2; any other exception is a bug: exit status 1, one line,
and the traceback in a log file that the line names. Options are checked before any work, and
a broken video names its file, episode and frame. Real ``demoforge`` processes on real files
where the case allows; a bug is provoked in-process (CliRunner) by replacing one of our own
functions with one that fails as a bug would."""

from __future__ import annotations

import ast
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from demoforge.errors import DemoforgeError, VideoDecodeError, user_error_message
from demoforge.pipelines.cli import app
from demoforge.pipelines.machinery.dataset_io import open_dataset
from demoforge.pipelines.machinery.guard import OutputWriteError, guard_paths

DEMOFORGE = Path(sys.executable).with_name("demoforge")
ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def demoforge(
    *args: object, file_limit: int | None = None, timeout: float = 300, env: dict | None = None
) -> subprocess.CompletedProcess:
    # util-linux's prlimit sets the file-size limit, so that no preexec_fn makes Popen fork
    # (rather than vfork) this large test process
    limit = [] if file_limit is None else ["prlimit", f"--fsize={file_limit}:{file_limit}", "--"]
    return subprocess.run(
        [*limit, str(DEMOFORGE), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**(os.environ if env is None else env), "COLUMNS": "40"},
    )


PROGRESS = re.compile(r"\d+/(\d+|\?)\s+\d+:\d\d:\d\d")  # a progress bar's last state


def one_line(output: str) -> str:
    lines = [line for line in output.splitlines() if line.strip() and not PROGRESS.search(line)]
    assert len(lines) == 1 and lines[0].startswith("error: "), output
    return lines[0]


def refused(result: subprocess.CompletedProcess, *needles: str) -> str:
    """Exit status 2 and one ``error:`` line containing ``needles``."""
    output = result.stdout + result.stderr
    assert result.returncode == 2, output
    line = one_line(output)
    for needle in needles:
        assert needle in line, line
    assert "Traceback" not in output
    return line


@pytest.fixture
def ds(door_dataset: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "ds"
    shutil.copytree(door_dataset, copy)
    return copy


# --- bugs are bugs ------------------------------------------------------------------------


def _broadcast_bug(*args, **kwargs):
    return np.zeros(2) + np.zeros(3)


def _zip_bug(*args, **kwargs):
    return list(zip([1], [1, 2], strict=True))


def _logged_bug(result, log_dir: Path, *needles: str) -> str:
    """Exit status 1, one line naming the log file; the log holds the traceback."""
    assert result.exit_code == 1, result.output
    line = one_line(result.output)
    assert "internal error (a bug in demoforge, not a problem with your input)" in line
    log = Path(re.search(r"traceback in (\S+\.log)", line)[1])
    assert log.parent == log_dir
    text = log.read_text()
    assert "Traceback (most recent call last)" in text
    for needle in needles:
        assert needle in text, text
    return line


@pytest.mark.parametrize(
    "bug, message",
    [(_broadcast_bug, "operands could not be broadcast"), (_zip_bug, "zip() argument 2")],
)
def test_a_bug_exits_1_with_its_traceback_in_a_log_file(
    door_dataset, tmp_path, monkeypatch, bug, message
):
    from demoforge.pipelines import query as query_module

    monkeypatch.setenv("DEMOFORGE_LOG_DIR", str(tmp_path / "logs"))
    monkeypatch.setattr(query_module, "query", bug)
    result = runner.invoke(app, ["query", str(door_dataset), "-q", "SELECT 1"])
    line = _logged_bug(result, tmp_path / "logs", message, bug.__name__)
    assert "ValueError" in line and message in line


def test_a_user_error_is_exit_2_and_writes_no_log(tmp_path, monkeypatch):
    monkeypatch.setenv("DEMOFORGE_LOG_DIR", str(tmp_path / "logs"))
    result = runner.invoke(app, ["query", str(tmp_path / "missing"), "-q", "SELECT 1"])
    assert result.exit_code == 2, result.output
    assert str(tmp_path / "missing") in one_line(result.output)
    assert not (tmp_path / "logs").exists()


def test_a_bug_in_a_shard_is_a_bug_not_a_user_error(door_dataset, tmp_path, monkeypatch):
    from demoforge.pipelines import track as track_module

    monkeypatch.setenv("DEMOFORGE_LOG_DIR", str(tmp_path / "logs"))
    monkeypatch.setattr(track_module, "run_track_shard", _zip_bug)
    out = tmp_path / "tracks"
    args = ["track", str(door_dataset), str(out), "--episodes", "0", "--grid", "3"]
    result = runner.invoke(app, [*args, "--clip-seconds", "2", "--min-seconds", "1"])
    line = _logged_bug(result, tmp_path / "logs", "zip() argument 2", "_zip_bug")
    assert "shard-00000 (episodes 0)" in line
    assert not out.exists()


# --- OS errors name the path --------------------------------------------------------------


def test_an_output_under_a_file_names_the_file(ds, tmp_path):
    notes = tmp_path / "notes.txt"
    notes.write_text("mine")
    result = demoforge("augment", ds, notes / "out", "--no-videos")
    refused(result, str(notes / "out"), f"{notes} is a file, not a folder")
    result = demoforge("view", ds, "--rrd", notes / "episode.rrd")
    refused(result, f"{notes} is a file, not a folder")
    assert notes.read_text() == "mine"


def test_a_file_size_limit_names_the_file(door_dataset, tmp_path):
    csv = tmp_path / "frames.csv"
    sql = "SELECT * FROM frames"
    result = demoforge(
        "query", door_dataset, "-q", sql, "--format", "csv", "--out", csv, file_limit=1024
    )
    refused(result, f"{csv}: the file-size limit was reached (ulimit -f) (EFBIG)")
    assert not csv.exists()
    out = tmp_path / "augmented"
    result = demoforge("augment", door_dataset, out, "--no-videos", file_limit=30_000)
    refused(result, f"{out}.partial/shards/shard-00000: the file-size limit", "EFBIG")
    assert not out.exists()


def test_a_full_disk_names_the_output(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(OutputWriteError) as caught:
        with guard_paths([out], []):
            with open("/dev/full", "w") as full:  # a real ENOSPC, with no file name in it
                full.write("x" * 100_000)
    assert str(caught.value) == f"writing {out}: the disk is full (ENOSPC)"
    try:
        open(tmp_path / "missing" / "file")
    except OSError as exc:
        assert (
            user_error_message(exc)
            == f"{tmp_path / 'missing' / 'file'}: no such file or folder (ENOENT)"
        )


# --- options are checked before any work --------------------------------------------------


@pytest.mark.parametrize(
    "options, needle",
    [
        (["--backend", ","], "--backend: no tracker backend given; available: lk: "),
        (["--backend", "lk,nope"], "unknown tracker backend 'nope'; available: lk: "),
        (["--clip-seconds", "inf"], "--clip-seconds must be a finite number, got inf"),
        (["--clip-seconds", "nan"], "--clip-seconds must be a finite number, got nan"),
        (["--stride-seconds", "nan"], "--stride-seconds must be a finite number, got nan"),
        (["--jitter", "nan"], "--jitter must be in [0, 1), got nan"),
        (["--grid", "0"], "--grid must be at least 1, got 0"),
    ],
)
def test_track_options_are_checked_before_any_work(door_dataset, tmp_path, options, needle):
    out = tmp_path / "tracks"
    refused(demoforge("track", door_dataset, out, *options), needle)
    assert sorted(tmp_path.iterdir()) == []


def test_as_features_from_a_video_folder_is_refused_before_tracking(door_dataset, tmp_path):
    videos = tmp_path / "videos"
    videos.mkdir()
    path = open_dataset(door_dataset).episode(0).videos["observation.images.agentview"][0]
    shutil.copy(path, videos / "0.mp4")
    out, features = tmp_path / "tracks", tmp_path / "features"
    result = demoforge("track", videos, out, "--as-features", features)
    refused(result, f"{videos}: --as-features needs a LeRobot dataset, not a video folder")
    assert not out.exists() and not features.exists()


def test_idm_train_onto_an_existing_output_fails_before_training(door_dataset, tmp_path):
    out = tmp_path / "model"
    out.mkdir()
    (out / "mine.txt").write_text("mine")
    start = time.monotonic()  # a million steps: had it trained first, this would time out
    result = demoforge("idm", "train", door_dataset, out, "--steps", 1_000_000, timeout=120)
    line = refused(result, f"{out} already exists; choose another output")
    assert "--overwrite" not in line and time.monotonic() - start < 120
    assert [p.name for p in out.iterdir()] == ["mine.txt"]


def _cli_options() -> set[str]:
    """Every option name of every command (the CLI's registry)."""
    import typer.main

    names: set[str] = set()

    def walk(command) -> None:
        for param in getattr(command, "params", []):
            names.update(o for o in (*param.opts, *param.secondary_opts) if o.startswith("--"))
        for sub in getattr(command, "commands", {}).values():
            walk(sub)

    walk(typer.main.get_command(app))
    return names


def _options_in_raised_messages(path: Path) -> set[str]:
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Raise) and node.exc is not None:
            for const in ast.walk(node.exc):
                if isinstance(const, ast.Constant) and isinstance(const.value, str):
                    found.update(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", const.value))
    return found


def test_no_error_message_suggests_an_option_that_does_not_exist():
    known = _cli_options()
    sources = [
        p
        for package in ("demoforge", "pipelines", "extractors", "labelers", "evaluators")
        for p in (ROOT / package).rglob("*.py")
    ]
    unknown = {
        f"{p.relative_to(ROOT)}: {option}"
        for p in sources
        for option in _options_in_raised_messages(p) - known
    }
    assert "--overwrite" in known  # demo's: the test would see a missing one
    assert not unknown, sorted(unknown)


# --- a broken video names its file, episode and frame -------------------------------------


def test_a_corrupt_video_names_the_file_episode_and_frame(ds, tmp_path):
    path = open_dataset(ds).episode(1).videos["observation.images.agentview"][0]
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 2000] = np.random.default_rng(0).bytes(2000)
    path.write_bytes(bytes(data))
    pattern = re.compile(rf"error: {re.escape(str(path))}: episode 1, frame \d+: cannot decode")
    for args in (
        ["view", ds, "--episode", 1, "--rrd", tmp_path / "ep1.rrd"],
        ["idm", "train", ds, tmp_path / "idm", "--steps", 1],
    ):
        line = refused(demoforge(*args))
        assert pattern.match(line), line
        assert "avcodec" not in line


def test_user_errors_carry_their_place_through_a_worker():
    import pickle

    error = VideoDecodeError("cannot decode the video", file="a.mp4", episode=3, frame=7)
    again = pickle.loads(pickle.dumps(error))
    assert type(again) is VideoDecodeError and isinstance(again, DemoforgeError)
    assert str(again) == str(error) == "a.mp4: episode 3, frame 7: cannot decode the video"


# --- small things: plain messages ---------------------------------------------------------


def test_camera_options_on_a_dataset_without_cameras_say_it_has_none(door_dataset, tmp_path):
    from demoforge.pipelines.augment import AugmentConfig, augment

    states = tmp_path / "states"
    augment(AugmentConfig(source=door_dataset, out=states, videos=False))
    result = demoforge("idm", "train", states, tmp_path / "m1", "--steps", 1)
    refused(result, f"{states}: the dataset has no cameras (no video features)")
    result = demoforge("idm", "train", states, tmp_path / "m2", "--camera", "agentview")
    line = refused(result, "--camera agentview: the dataset has no cameras")
    assert "among []" not in line
    refused(demoforge("track", states, tmp_path / "t"), "the dataset has no video streams")


@pytest.fixture(scope="module")
def tiny_idm(door_dataset: Path, tmp_path_factory) -> Path:
    model = tmp_path_factory.mktemp("idm") / "idm"
    args = ["--steps", 2, "--val-every", 1, "--warmup", 0, "--image-size", 8]
    result = demoforge("idm", "train", door_dataset, model, *args)
    assert result.returncode == 0, result.stdout + result.stderr
    return model


@pytest.fixture
def videos(door_dataset: Path, tmp_path: Path) -> Path:
    """A folder with one 48x48 video (episode 0's)."""
    folder = tmp_path / "videos"
    folder.mkdir()
    path = open_dataset(door_dataset).episode(0).videos["observation.images.agentview"][0]
    shutil.copy(path, folder / "0.mp4")
    return folder


def _idm_with_image_size(tiny_idm: Path, folder: Path, size: int) -> Path:
    shutil.copytree(tiny_idm, folder)
    config = folder / "config.json"
    config.write_text(config.read_text().replace('"image_size": 8', f'"image_size": {size}'))
    return folder


def test_an_idm_config_below_idm_trains_minimum_is_refused_by_label(tiny_idm, videos, tmp_path):
    model = _idm_with_image_size(tiny_idm, tmp_path / "idm4", 4)
    result = demoforge("label", videos, tmp_path / "labeled", "--idm", model)
    config = model / "config.json"
    refused(result, f"{config}: invalid IDM config: image_size 4: must be an integer >= 8")
    assert not (tmp_path / "labeled").exists()


# --- memory is bounded before work --------------------------------------------------------


def test_an_idm_image_larger_than_the_video_is_refused(tiny_idm, videos, tmp_path):
    """The issue's config.json with image_size 4096 grew to 22 GB: now refused at once."""
    model = _idm_with_image_size(tiny_idm, tmp_path / "idm4096", 4096)
    result = demoforge("label", videos, tmp_path / "labeled", "--idm", model)
    refused(result, f"{model}: the IDM's image_size 4096 is larger than the video (48x48, ")
    assert not (tmp_path / "labeled").exists()


def test_label_above_the_memory_budget_is_refused_naming_the_figure(tiny_idm, videos, tmp_path):
    out = tmp_path / "labeled"
    result = demoforge("label", videos, out, "--idm", tiny_idm, "--max-memory", "100K")
    line = refused(result, "label: 1 worker(s), each with ", "above the budget of 100.0 KiB")
    assert re.search(r"would need about \d+\.\d MiB", line) and "raise --max-memory" in line
    assert not out.exists()
    result = demoforge("label", videos, out, "--idm", tiny_idm, "--max-memory", "1G")
    assert result.returncode == 0, result.stdout + result.stderr


def test_track_grid_with_more_points_than_pixels_is_refused(door_dataset, tmp_path):
    """The issue's --grid 10000 grew to 22 GB: 10^8 query points on a 48x48 video."""
    out = tmp_path / "tracks"
    line = refused(demoforge("track", door_dataset, out, "--grid", 10_000))
    assert "--grid 10000: 100000000 query points, more than the 2304 pixels of a 48x48" in line
    assert list(tmp_path.iterdir()) == []


def test_track_above_the_memory_budget_is_refused_naming_the_figure(door_dataset, tmp_path):
    out = tmp_path / "tracks"
    short = ["--clip-seconds", 2, "--min-seconds", 1, "--episodes", 0, "--grid", 40]
    line = refused(demoforge("track", door_dataset, out, *short, "--max-memory", "1M"))
    assert "track: 1 concurrent shard(s) (shard-00000 (episodes 0) holds 1600 points" in line
    assert re.search(r"would need about \d+\.\d MiB of memory at its peak", line)
    assert "lower --grid, --shard-size or --workers, or raise --max-memory" in line
    assert list(tmp_path.iterdir()) == []
    for bad in ("1X", "0", "-5G"):
        refused(demoforge("track", door_dataset, out, "--max-memory", bad), "--max-memory")


def test_card_check_on_a_zeroed_video_names_it(ds):
    path = open_dataset(ds).episode(0).videos["observation.images.agentview"][0]
    path.write_bytes(b"\0" * 64)
    refused(demoforge("card", "--check", ds), f"{path}: episode 0: cannot read the video")


def test_idm_train_beyond_the_video_or_the_budget_is_refused_before_decoding(
    door_dataset, tmp_path
):
    out = tmp_path / "idm"
    line = refused(demoforge("idm", "train", door_dataset, out, "--image-size", 4096))
    assert "--image-size 4096 is larger than the agentview video (48x48); choose at most 48" in line
    line = refused(demoforge("idm", "train", door_dataset, out, "--max-memory", "1M"))
    assert re.search(r"idm train: \d+ frames at 32x32, batches of 32 through 32 channels", line)
    assert "above the budget of 1.0 MiB (--max-memory); lower --image-size, --batch" in line
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("lr", ["nan", "inf", "0"])
def test_a_learning_rate_that_is_not_a_finite_positive_number_is_refused(
    door_dataset, tmp_path, lr
):
    out = tmp_path / "out"
    refused(demoforge("idm", "train", door_dataset, out, "--lr", lr), "--lr must be a finite")
    if lr == "inf":  # train's --lr: typer refuses nan (not >= 0); 0 is allowed
        refused(demoforge("train", door_dataset, out, "--lr", lr), "--lr must be a finite")
    assert list(tmp_path.iterdir()) == []


def test_the_command_lines_own_usage_errors_are_no_bugs(door_dataset, tmp_path, monkeypatch):
    """typer's parsing errors (its vendored click's) stay usage errors: exit 2, no log."""
    monkeypatch.setenv("DEMOFORGE_LOG_DIR", str(tmp_path / "logs"))
    for args in (
        ["augment", str(door_dataset), str(tmp_path / "out"), "--workers", "0"],
        ["train", str(door_dataset), str(tmp_path / "out"), "--lr", "nan"],
        ["track", str(door_dataset), str(tmp_path / "out"), "--no-such-option"],
    ):
        result = runner.invoke(app, args)
        assert result.exit_code == 2, result.output
        assert "internal error" not in result.output
        assert (
            result.output.startswith("error: ")
            and f"(see demoforge {args[0]} --help)" in result.output
        )
        assert len(result.output.strip().splitlines()) == 1, result.output  # one line, no box
    assert not (tmp_path / "logs").exists()
