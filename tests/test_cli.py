"""The command line: version, help on every subcommand, clear errors."""

from __future__ import annotations

from typer.testing import CliRunner

from demoforge.pipelines import __version__
from demoforge.pipelines.cli import app

CRC_FILES = ("states.npz", "model.xml.gz")  # episode files that carry a CRC-32

runner = CliRunner()


def test_version():
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0
    assert __version__ in result.stdout


def test_every_subcommand_has_help():
    import typer.main

    group = typer.main.get_command(app)
    names = list(group.commands)
    assert {"collect", "demo"} <= set(names)
    assert {"augment", "view", "query", "card", "eval", "train"} <= set(names)
    commands = [[name] for name in names] + [["eval", sub] for sub in ("sim", "offline", "compare")]
    for command in commands:
        result = runner.invoke(app, [*command, "--help"])
        assert result.exit_code == 0, command
        assert "Usage" in result.stdout


def _commands(group, prefix=()):
    for name, command in group.commands.items():
        yield (*prefix, name), command
        if hasattr(command, "commands"):
            yield from _commands(command, (*prefix, name))


def test_help_reads_well():
    """Each command's summary in the command list is its help's first paragraph: one short
    line; --version shows as a flag."""
    import typer.main

    for name, command in _commands(typer.main.get_command(app)):
        summary = (command.help or "").split("\n\n")[0].strip()
        assert summary and "\n" not in summary and len(summary) <= 90, (name, summary)
    result = runner.invoke(app, ["--help"], env={"COLUMNS": "100"})
    assert result.exit_code == 0
    version_row = next(line for line in result.output.splitlines() if "--version" in line)
    assert "<bool>" not in version_row and "Print the version and exit." in version_row


def test_messages_stay_one_line_whatever_the_terminal_width(door_dataset, tmp_path):
    """Output that is not a terminal is never wrapped by rich: a message after a long path
    stays one line, so nothing that reads it depends on the terminal's width."""
    import shutil

    deep = tmp_path / ("a-long-folder-name-" * 5) / "ds"
    shutil.copytree(door_dataset, deep)
    for columns in ("40", "200"):
        result = runner.invoke(app, ["card", "--check", str(deep)], env={"COLUMNS": columns})
        assert result.exit_code == 0, result.output
        line = f"{deep / 'README.md'} matches the data (figures recomputed from the data)"
        assert line in result.output.splitlines(), result.output
        refused = runner.invoke(
            app, ["augment", str(deep), str(deep / "sub")], env={"COLUMNS": columns}
        )
        assert refused.exit_code == 2
        assert [line for line in refused.output.splitlines() if line.strip()] == [
            f"error: {deep / 'sub'}: the output lies inside the input {deep}; choose a folder outside it"
        ], refused.output


def test_unknown_env_is_a_clear_error(tmp_path):
    result = runner.invoke(app, ["collect", "--env", "kitchen", "--out", str(tmp_path / "x")])
    assert result.exit_code == 2
    assert "'kitchen' is not one of 'door', 'cabinet'" in " ".join(result.output.split())
    assert not (tmp_path / "x").exists()


def test_card_check_passes_then_fails_on_an_edited_card(door_dataset, tmp_path):
    import shutil

    copy = tmp_path / "ds"
    shutil.copytree(door_dataset, copy)
    assert runner.invoke(app, ["card", "--check", str(copy)]).exit_code == 0
    card = copy / "README.md"
    card.write_text(card.read_text().replace("| episodes | 3 |", "| episodes | 4 |"))
    result = runner.invoke(app, ["card", "--check", str(copy)])
    assert result.exit_code == 1
    assert "episodes | 4" in result.output
    assert runner.invoke(app, ["card", str(copy)]).exit_code == 0
    assert runner.invoke(app, ["card", "--check", str(copy)]).exit_code == 0


def test_card_front_matter_and_figures_match_the_data(door_dataset):
    import json

    import yaml

    card = (door_dataset / "README.md").read_text()
    _, front, body = card.split("---\n", 2)
    meta = yaml.safe_load(front)
    assert meta["license"] == "apache-2.0"
    assert meta["task_categories"] == ["robotics"]
    assert meta["tags"] == ["LeRobot", "demoforge"]
    assert meta["configs"][0]["data_files"] == "data/*/*.parquet"
    info = json.loads((door_dataset / "meta" / "info.json").read_text())
    assert f"| episodes | {info['total_episodes']} |" in body
    assert f"| frames | {info['total_frames']} |" in body
    assert f"| fps | {info['fps']} |" in body
    provenance = json.loads((door_dataset / "meta" / "demoforge.json").read_text())["provenance"]
    assert [step["step"] for step in provenance] == ["collect"]
    assert {"lerobot", "robosuite", "mujoco"} <= set(provenance[0]["versions"])


def test_errors_are_one_plain_line_even_for_names_with_markup(tmp_path):
    weird = tmp_path / "[/red]ds"
    result = runner.invoke(app, ["augment", str(weird), str(tmp_path / "out")])
    assert result.exit_code == 2
    assert "error:" in result.output and str(weird) in result.output
    assert "Traceback" not in result.output


def test_bad_episode_specs_are_clear_errors(door_dataset, tmp_path):
    # the last one would be expanded into more numbers than memory holds
    for spec in ("3-1", "abc", "-1", "1-", "1-3-5", "0-99999999999999999999"):
        result = runner.invoke(
            app, ["augment", str(door_dataset), str(tmp_path / "out"), "--episodes", spec]
        )
        assert result.exit_code == 2, spec
        assert "bad episode spec" in result.output, spec
        assert not (tmp_path / "out").exists()
    result = runner.invoke(
        app, ["augment", str(door_dataset), str(tmp_path / "out"), "--episodes", "0-1000000"]
    )
    assert result.exit_code == 2 and "episodes 3-1000000 do not exist" in result.output


def test_output_inside_the_input_is_refused_by_the_cli(door_dataset, tmp_path):
    result = runner.invoke(app, ["augment", str(door_dataset), str(door_dataset / "sub")])
    assert result.exit_code == 2
    assert "lies inside the input" in result.output
    assert not (door_dataset / "sub").exists()


def test_progress_prints_lines_where_the_output_is_a_log(monkeypatch):
    """rich draws no live bar into a file; a log still gets a line at each tenth."""
    import io

    from rich.console import Console

    from demoforge.pipelines.machinery import progress

    log = io.StringIO()
    monkeypatch.setattr(progress, "console", Console(file=log, width=200))
    with progress.progress_bar() as bar:
        task = bar.add_task("work", total=50, status="")
        for _ in range(50):
            bar.update(task, advance=1, status="ok")
    lines = [line for line in log.getvalue().splitlines() if line.startswith("work: ")]
    assert [line.split(",")[0] for line in lines] == [f"work: {5 * i}/50" for i in range(1, 11)]


def test_a_closed_output_pipe_is_no_bug(tmp_path, monkeypatch):
    # `demoforge collect --help | head -3`: head leaves while demoforge still writes
    import os
    import sys

    import pytest
    import typer

    from demoforge.pipelines.cli import user_errors

    monkeypatch.setenv("DEMOFORGE_LOG_DIR", str(tmp_path / "logs"))
    read_end, write_end = os.pipe()
    os.close(read_end)
    monkeypatch.setattr(sys, "stdout", os.fdopen(write_end, "w"))
    with pytest.raises(typer.Exit) as exit_info, user_errors():
        print("usage " * 20_000, flush=True)
    assert exit_info.value.exit_code == 1
    assert not (tmp_path / "logs").exists()  # no bug report
    with pytest.raises(typer.Exit), user_errors():  # a broken pipe elsewhere is still a bug
        raise BrokenPipeError("a worker's pipe")
    assert len(list((tmp_path / "logs").iterdir())) == 1


def test_a_flipped_byte_in_a_data_page_fails_card_check(door_dataset, tmp_path):
    """demoforge's parquet writer puts a CRC-32 in each page header; card --check verifies."""
    import pyarrow.parquet as pq

    out = tmp_path / "handles"
    assert (
        runner.invoke(app, ["augment", str(door_dataset), str(out), "--no-videos"]).exit_code == 0
    )
    assert runner.invoke(app, ["card", "--check", str(out)]).exit_code == 0
    data = next((out / "data").rglob("*.parquet"))
    chunk = pq.read_metadata(data).row_group(0).column(0)
    where = chunk.data_page_offset + chunk.total_compressed_size // 2
    good = data.read_bytes()
    data.unlink()  # written anew: the file may be a hard link
    data.write_bytes(good[:where] + bytes([good[where] ^ 0x10]) + good[where + 1 :])
    result = runner.invoke(app, ["card", "--check", str(out)])
    assert result.exit_code == 1 and f"{data}: damaged" in result.output, result.output
    assert "CRC" in result.output


def test_damaged_eval_runs_and_card_files_are_named_not_bugs(door_dataset, tmp_path):
    import json
    import shutil

    import pyarrow as pa
    import pyarrow.parquet as pq

    good = tmp_path / "good"
    good.mkdir()
    (good / "summary.json").write_text(json.dumps({"kind": "sim", "policy": "zero"}))
    pq.write_table(pa.table({"seed": [1, 2], "success": [True, False]}), good / "episodes.parquet")
    damage = {
        "truncated.json": lambda r: (r / "summary.json").write_text('{"kind": "si'),
        "a list": lambda r: (r / "summary.json").write_text("[]"),
        "no kind": lambda r: (r / "summary.json").write_text('{"policy": "zero"}'),
        "truncated rows": lambda r: (r / "episodes.parquet").write_bytes(b"PAR1\x00"),
        "no seed": lambda r: pq.write_table(pa.table({"x": [1]}), r / "episodes.parquet"),
    }
    for name, spoil in damage.items():
        run = tmp_path / name.replace(" ", "_")
        shutil.copytree(good, run)
        spoil(run)
        result = runner.invoke(app, ["eval", "compare", str(good), str(run)])
        assert result.exit_code == 2, (name, result.output)
        assert "internal error" not in result.output and str(run) in result.output, name
    copy = tmp_path / "ds"
    shutil.copytree(door_dataset, copy)
    (copy / "README.md").write_bytes(b"\xff\xfe not utf-8")
    result = runner.invoke(app, ["card", "--check", str(copy)])
    assert result.exit_code == 1 and "not UTF-8" in result.output
    (copy / "README.md").unlink()
    assert runner.invoke(app, ["card", str(copy)]).exit_code == 0
    assert runner.invoke(app, ["card", "--check", str(copy)]).exit_code == 0
    for damaged in (copy / "meta" / "stats.json", copy / "extras" / "dataset_meta.json"):
        text = damaged.read_text()
        damaged.write_text(text[: len(text) // 2])
        result = runner.invoke(app, ["card", "--check", str(copy)])
        assert result.exit_code == 1 and "not valid JSON" in result.output, damaged
        damaged.write_text(text)
    for damaged in (copy / "extras" / "episode_000000" / name for name in CRC_FILES):
        data = damaged.read_bytes()  # one bit flipped inside the compressed contents
        damaged.write_bytes(data[:200] + bytes([data[200] ^ 1]) + data[201:])
        result = runner.invoke(app, ["card", "--check", str(copy)])
        assert result.exit_code == 1 and f"{damaged}: damaged" in result.output, damaged
        damaged.write_bytes(data)
    meta = copy / "meta" / "demoforge.json"
    meta.write_text(meta.read_text()[:40])
    for args in (["card", "--check", str(copy)], ["card", str(copy)]):
        result = runner.invoke(app, args)
        assert result.exit_code == 2 and "not a demoforge card file" in result.output, args
