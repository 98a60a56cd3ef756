"""The command line: version, help on every subcommand, clear errors."""

from __future__ import annotations

from typer.testing import CliRunner

from pipelines import __version__
from pipelines.cli import app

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


def test_unknown_env_is_a_clear_error(tmp_path):
    result = runner.invoke(app, ["collect", "--env", "kitchen", "--out", str(tmp_path / "x")])
    assert result.exit_code == 2
    assert "unknown env 'kitchen'" in result.output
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
