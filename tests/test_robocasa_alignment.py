"""Which saved state rows are an episode's frames (first T or last T of T + 1), decided from the
recorded end effector; the frame of the worst replay error (issue 9, item 6)."""

from __future__ import annotations

import shutil
from pathlib import Path

import mujoco
import numpy as np
import pytest

from demoforge.extractors.alignment import (
    RULE_DEFAULT,
    RULE_ONE_ROW_PER_FRAME,
    RULE_RECORDED_EEF,
    StateAlignment,
    StateAlignmentError,
    dataset_state_alignment,
)
from demoforge.extractors.episode_features import (
    EpisodeFeatures,
    ReplayFidelityError,
    check_replay_fidelity,
    episode_features,
)
from demoforge.extractors.scene import load_model
from demoforge.pipelines.machinery.dataset_io import DatasetView, open_dataset

EEF_NAMES = ["eef_pos_x", "eef_pos_y", "eef_pos_z"]


def recorded_eef(view: DatasetView, episode: int) -> np.ndarray:
    names = view.features["observation.state"]["names"]
    return view.column(episode, "observation.state")[:, [names.index(n) for n in EEF_NAMES]]


def features_of(view: DatasetView, episode: int, **kwargs) -> EpisodeFeatures:
    """The extractor as a pipeline calls it: every saved row, the frame count, the recording."""
    extras = view.extras(episode)
    kwargs.setdefault("recorded_eef", recorded_eef(view, episode))
    return episode_features(
        episode, extras.model_path, extras.saved_states, num_frames=extras.num_frames, **kwargs
    )


def arm_qpos_columns(model: mujoco.MjModel) -> list[int]:
    """Columns of the flattened state ``[time, qpos, qvel]`` holding the Panda's arm joints."""
    columns = []
    for j in range(model.njnt):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or ""
        if name.startswith("robot0_joint"):
            columns.append(1 + int(model.jnt_qposadr[j]))
    assert len(columns) == 7
    return columns


def rewrite_states(root: Path, episode: int, change) -> None:
    path = root / "extras" / f"episode_{episode:06d}" / "states.npz"
    with np.load(path) as npz:
        states = npz["states"]
    np.savez_compressed(path, states=change(states))


@pytest.fixture(scope="module")
def shifted(door_dataset, tmp_path_factory) -> Path:
    """A copy of the demo dataset whose states.npz rows are the frames' rows preceded by an
    initial state (the arm 0.2 rad off on every joint) instead of followed by the final one."""
    copy = tmp_path_factory.mktemp("shifted") / "door"
    shutil.copytree(door_dataset, copy)
    view = open_dataset(copy)
    for ep in view.episodes:
        columns = arm_qpos_columns(load_model(view.extras(ep.index).model_path))

        def lead(states: np.ndarray, columns=columns) -> np.ndarray:
            initial = states[0].copy()
            initial[columns] += 0.2
            return np.concatenate([initial[None], states[:-1]])

        rewrite_states(copy, ep.index, lead)
    return copy


def test_demo_states_are_the_first_rows(door_dataset):
    view = open_dataset(door_dataset)
    for ep in view.episodes:
        assert len(view.extras(ep.index).saved_states) == ep.length + 1
        result = features_of(view, ep.index)
        assert (result.state_alignment, result.state_alignment_rule) == ("first", RULE_RECORDED_EEF)
        errors = result.state_alignment_errors
        assert errors["first"] < 1e-5 < 1e-3 < errors["last"]
        # the expert closes the Panda's fingers on the bar once, after its approach
        assert 10 < result.grasp_frame < ep.length - 10
        closing = view.column(ep.index, "action")[:, -1] > 0
        assert abs(result.grasp_frame - int(np.argmax(closing))) <= 5


def test_shifted_states_are_read_as_the_last_rows_with_the_same_features(door_dataset, shifted):
    original, moved = open_dataset(door_dataset), open_dataset(shifted)
    choices = {}
    for ep in original.episodes:
        before = features_of(original, ep.index)
        after = features_of(moved, ep.index)
        assert after.state_alignment == "last"
        choices[ep.index] = after.alignment
        assert after.alignment.decisive
        for key in ("handle", "openness_all", "eef_pos", "hinge_anchor", "hinge_axis"):
            np.testing.assert_array_equal(getattr(after, key), getattr(before, key), err_msg=key)
        assert (after.target_door, after.target_rule) == (before.target_door, before.target_rule)
        assert (after.eef_error, after.eef_error_frame) == (
            before.eef_error,
            before.eef_error_frame,
        )
    assert dataset_state_alignment(choices) == "last"
    # the rows a caller that does not decide gets are the first T: not the frames here
    extras = moved.extras(0)
    np.testing.assert_array_equal(
        extras.frame_states("last"), open_dataset(door_dataset).extras(0).states
    )


def test_states_reproducing_neither_alignment_are_refused(door_dataset, tmp_path):
    copy = tmp_path / "door"
    shutil.copytree(door_dataset, copy)
    view = open_dataset(copy)
    columns = arm_qpos_columns(load_model(view.extras(1).model_path))

    def bend(states: np.ndarray) -> np.ndarray:
        states = states.copy()
        states[:, columns[1]] += 0.05  # the shoulder 0.05 rad off: cm at the hand, every row
        return states

    rewrite_states(copy, 1, bend)
    with pytest.raises(StateAlignmentError, match=r"episode 1: states have \d+ rows.*neither"):
        features_of(view, 1)


def test_without_a_recorded_eef_the_first_rows_are_taken_and_said_so(door_dataset):
    view = open_dataset(door_dataset)
    result = features_of(view, 0, recorded_eef=None)
    assert (result.state_alignment, result.state_alignment_rule) == ("first", RULE_DEFAULT)
    assert result.eef_error is None and result.eef_error_frame is None
    assert len(result.handle) == view.episode(0).length


def test_worst_replay_error_names_its_frame(door_dataset, tmp_path):
    copy = tmp_path / "door"
    shutil.copytree(door_dataset, copy)
    view = open_dataset(copy)
    columns = arm_qpos_columns(load_model(view.extras(2).model_path))
    bad_frame = 17

    def nudge(states: np.ndarray) -> np.ndarray:
        states = states.copy()
        states[bad_frame, columns[3]] += 0.01  # the elbow: a few mm at the hand, one frame
        return states

    rewrite_states(copy, 2, nudge)
    result = features_of(view, 2)
    assert result.state_alignment == "first"
    assert result.eef_error_frame == bad_frame
    assert 1e-3 < result.eef_error < 1e-2
    # with one state row per frame (no decision to make) the check is the same
    extras = view.extras(2)
    exact = episode_features(
        2, extras.model_path, extras.states, recorded_eef=recorded_eef(view, 2)
    )
    assert exact.state_alignment_rule == RULE_ONE_ROW_PER_FRAME
    assert (exact.eef_error, exact.eef_error_frame) == (result.eef_error, bad_frame)
    check_replay_fidelity(result)  # a few mm: under the 1 cm hard limit
    with pytest.raises(ReplayFidelityError, match=rf"^ds: episode 2: frame {bad_frame}: .* m from"):
        check_replay_fidelity(result, limit_m=1e-3, where="ds")


def test_episodes_that_decide_must_agree():
    first = StateAlignment("first", RULE_RECORDED_EEF, {"first": 1e-6, "last": 0.01})
    last = StateAlignment("last", RULE_RECORDED_EEF, {"first": 0.01, "last": 1e-6})
    still = StateAlignment("first", RULE_RECORDED_EEF, {"first": 1e-8, "last": 5e-8})
    assert not still.decisive  # five times larger, but both at float precision
    assert first.decisive and last.decisive
    assert dataset_state_alignment({0: last, 1: still, 2: last}) == "last"
    with pytest.raises(
        StateAlignmentError, match=r"first T rows: episodes \[0\]; last T rows: episodes \[2, 5\]"
    ):
        dataset_state_alignment({0: first, 2: last, 5: last})
