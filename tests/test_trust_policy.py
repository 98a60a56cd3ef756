"""Policies from untrusted checkpoints (issue 9, items 4, 5 and 7; issue 10, items 4e/4f),
with a real ACT checkpoint written by ``lerobot-train`` and loaded by lerobot: a processor
step naming ``os.system`` does not run, broken files are one error naming the file, the
state order comes from the training dataset's names, and an input the model ignores is
reported."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from demoforge.evaluators.policies.base import (
    Policy,
    as_chunking,
    declared_observation_spec,
    lerobot_config,
    needs_sim,
)
from demoforge.evaluators.policies.lerobot_policy import CheckpointError, InputNotConsumedWarning
from demoforge.evaluators.policies.registry import PolicySpecError, make_policy, spec_usage
from demoforge.pipelines.cli import app
from demoforge.pipelines.evaluate import OfflineEvalConfig, eval_offline
from demoforge.pipelines.machinery.dataset_io import open_dataset
from demoforge.pipelines.machinery.policy_io import read_recorded_episode
from demoforge.pipelines.train import TrainConfig, train_policy


@pytest.fixture(scope="module")
def checkpoint(door_dataset, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("trust_act") / "ckpt"
    return train_policy(
        TrainConfig(dataset=door_dataset, out=out, steps=2, batch_size=4, episodes=[0, 1])
    )


@pytest.fixture()
def copy(checkpoint, tmp_path) -> Path:
    out = tmp_path / "ckpt"
    shutil.copytree(checkpoint, out)
    return out


def _edit_json(path: Path, edit) -> None:
    value = json.loads(path.read_text())
    edit(value)
    path.write_text(json.dumps(value, indent=2))


def test_processor_step_naming_os_system_does_not_run(copy, tmp_path):
    marker = tmp_path / "pwned"

    def inject(processor):
        processor["steps"][0] = {"class": "os.system", "config": {"command": f"touch {marker}"}}

    _edit_json(copy / "policy_preprocessor.json", inject)
    with pytest.raises(CheckpointError, match=r"'os.system'.*--trust-remote-code"):
        make_policy(f"lerobot:{copy}")
    assert not marker.exists()
    result = CliRunner().invoke(
        app,
        ["eval", "sim", "--policy", f"lerobot:{copy}", "--out", str(tmp_path / "run")],
    )
    assert result.exit_code == 2 and "--trust-remote-code" in result.output
    assert not marker.exists() and not (tmp_path / "run").exists()
    # what the gate prevents: lerobot itself imports and calls what the step names
    with pytest.raises(CheckpointError, match="cannot load the processors"):
        make_policy(f"lerobot:{copy}", trust_remote_code=True)
    assert marker.exists()


def test_state_file_outside_the_checkpoint_is_refused(copy):
    def escape(processor):
        processor["steps"][-1]["state_file"] = "../../model.safetensors"

    _edit_json(copy / "policy_preprocessor.json", escape)
    with pytest.raises(CheckpointError, match="state_file '../../model.safetensors' is not a file"):
        make_policy(f"lerobot:{copy}")


@pytest.mark.parametrize(
    "name",
    ["config.json", "policy_preprocessor.json", "policy_postprocessor.json", "train_config.json"],
)
def test_bad_json_names_the_file(copy, name):
    (copy / name).write_text('{"type": "act",')
    with pytest.raises(CheckpointError, match=rf"{name}: cannot read JSON"):
        make_policy(f"lerobot:{copy}")


@pytest.mark.parametrize("damage", ["truncated", "random"])
def test_broken_weights_are_one_error_naming_the_file(copy, tmp_path, damage):
    weights = copy / "model.safetensors"
    data = weights.read_bytes()
    rng = np.random.default_rng(0)
    weights.write_bytes(data[: len(data) // 2] if damage == "truncated" else rng.bytes(len(data)))
    with pytest.raises(CheckpointError, match="model.safetensors"):
        make_policy(f"lerobot:{copy}")
    result = CliRunner().invoke(
        app,
        ["eval", "sim", "--policy", f"lerobot:{copy}", "--out", str(tmp_path / "run")],
    )
    said = "".join(result.output.split())  # rich wraps long paths anywhere
    assert result.exit_code == 2 and "model.safetensors" in said and "Traceback" not in said


def _permuted_copy(dataset: Path, out: Path, order: np.ndarray) -> list[str]:
    """``dataset`` with its observation.state columns (and their names) in ``order``."""
    shutil.copytree(dataset, out)
    for path in (out / "data").glob("*/*.parquet"):
        table = pq.read_table(path)
        state = np.asarray(table["observation.state"].to_pylist(), dtype=np.float32)
        column = table.schema.field("observation.state")
        import pyarrow as pa

        permuted = pa.FixedSizeListArray.from_arrays(
            pa.array(state[:, order].reshape(-1), pa.float32()), state.shape[1]
        ).cast(column.type)
        table = table.set_column(table.schema.get_field_index(column.name), column, permuted)
        pq.write_table(table, path)
    names: list[str] = []

    def reorder(info):
        feature = info["features"]["observation.state"]
        feature["names"] = [feature["names"][i] for i in order]
        names.extend(feature["names"])

    _edit_json(out / "meta" / "info.json", reorder)

    def reorder_stats(stats):
        for key, value in stats["observation.state"].items():
            if key != "count":
                stats["observation.state"][key] = [value[i] for i in order]

    _edit_json(out / "meta" / "stats.json", reorder_stats)
    return names


def _permute_normalizer(checkpoint: Path, order: np.ndarray) -> None:
    """Rewrite a checkpoint's normaliser stats as if it had been trained on permuted data."""
    from safetensors.numpy import load_file, save_file

    for path in checkpoint.glob("policy_preprocessor_step_*_normalizer_processor.safetensors"):
        state = load_file(str(path))
        for key, value in state.items():
            if key.startswith("observation.state.") and not key.endswith(".count"):
                state[key] = np.ascontiguousarray(value[order])
        save_file(state, str(path))


def test_state_order_comes_from_the_training_dataset(checkpoint, copy, door_dataset, tmp_path):
    order = np.random.default_rng(1).permutation(16)
    permuted = tmp_path / "permuted"
    names = _permuted_copy(door_dataset, permuted, order)
    policy = make_policy(f"lerobot:{checkpoint}")
    assert (
        list(policy.observation_spec().state_names)
        == open_dataset(door_dataset).features["observation.state"]["names"]
    )
    # the dataset at the recorded path was rewritten with its columns in another order
    # since training: the checkpoint's normaliser tells, and the policy is refused
    _edit_json(copy / "train_config.json", lambda c: c["dataset"].update(root=str(permuted)))
    with pytest.raises(CheckpointError, match="columns were reordered"):
        make_policy(f"lerobot:{copy}")
    # a checkpoint trained on the permuted dataset expects the permuted order (not a guess
    # from the state's length, which would give the 16 names in their default order)
    _permute_normalizer(copy, order)
    assert list(make_policy(f"lerobot:{copy}").observation_spec().state_names) == names
    # scored on a dataset whose columns are in another order, the policy sees the same inputs
    runs = {}
    for label, dataset in (("original", door_dataset), ("permuted", permuted)):
        runs[label] = eval_offline(
            OfflineEvalConfig(
                policy=f"lerobot:{checkpoint}",
                dataset=dataset,
                out=tmp_path / f"run_{label}",
                episodes=[2],
            )
        )
    assert runs["permuted"]["errors"] == runs["original"]["errors"]


def test_unmatched_training_names_are_refused(copy, door_dataset, tmp_path):
    _edit_json(
        copy / "train_config.json", lambda c: c["dataset"].update(root=str(tmp_path / "gone"))
    )
    with pytest.raises(CheckpointError, match="not on disk"):
        make_policy(f"lerobot:{copy}")
    short = tmp_path / "short"
    shutil.copytree(door_dataset, short)
    _edit_json(
        short / "meta" / "info.json",
        lambda i: i["features"]["observation.state"].update(names=["a", "b"]),
    )
    _edit_json(copy / "train_config.json", lambda c: c["dataset"].update(root=str(short)))
    with pytest.raises(
        CheckpointError, match="names 2 observation.state columns but the policy takes 16"
    ):
        make_policy(f"lerobot:{copy}")
    (copy / "train_config.json").unlink()
    with pytest.raises(CheckpointError, match="train_config.json: missing"):
        make_policy(f"lerobot:{copy}")


def test_declared_input_the_model_ignores_is_reported(checkpoint, copy, recwarn, capfd):
    assert make_policy(f"lerobot:{checkpoint}").unconsumed_inputs == []
    assert "Loading weights" not in capfd.readouterr().out  # lerobot's print, kept quiet
    assert not [w for w in recwarn if issubclass(w.category, InputNotConsumedWarning)]

    def declare(config):
        config["input_features"]["observation.handle_pos"] = {"type": "STATE", "shape": [3]}

    _edit_json(copy / "config.json", declare)
    with pytest.warns(InputNotConsumedWarning, match="observation.handle_pos"):
        policy = make_policy(f"lerobot:{copy}")
    assert policy.unconsumed_inputs == ["observation.handle_pos"]


def test_policies_declare_their_capabilities(checkpoint, door_dataset):
    expert, zero = make_policy("expert"), make_policy("zero")
    replay = make_policy(f"replay:{door_dataset}:1", read_episode=read_recorded_episode)
    act = make_policy(f"lerobot:{checkpoint}")
    for policy in (expert, zero, replay, act):
        assert isinstance(policy, Policy)
    assert [needs_sim(p) for p in (expert, zero, replay, act)] == [True, False, True, False]
    assert as_chunking(act) is act and as_chunking(expert) is None
    assert lerobot_config(act) is act.config and lerobot_config(zero) is None
    assert declared_observation_spec(zero) is None
    assert declared_observation_spec(act).cameras == ("agentview",)
    recorded = read_recorded_episode(door_dataset, 1)
    np.testing.assert_array_equal(replay.actions, open_dataset(door_dataset).column(1, "action"))
    assert recorded.model_xml.lstrip().startswith("<")


def test_policy_lists_come_from_the_registry():
    with pytest.raises(PolicySpecError) as raised:
        make_policy("genius")
    assert spec_usage() in str(raised.value)
    for usage in ("replay:DATASET[:EPISODE]", "lerobot:PATH", "python:module:factory"):
        assert usage in spec_usage()
    help_text = CliRunner().invoke(app, ["eval", "sim", "--help"], env={"COLUMNS": "250"}).output
    help_text = re.sub(r"[\s│]", "", help_text)  # rich wraps the help in a box
    assert "".join(spec_usage().split()) in help_text
