"""Which saved state rows belong to an episode's frames.

``states.npz`` holds one row per frame, or one more: the first T rows are the frames (and
the last row the state after the last action, as demoforge's collector and most RoboCasa
recorders save), or the last T are (the first row an initial state, as some RoboCasa replay
scripts assume). The choice is made from the end-effector position the dataset recorded:
the alignment whose replay reproduces it, within ``REPRODUCE_LIMIT_M``, wins; when neither
does the episode is refused. Without a recorded position the first T rows are taken, and
the choice says so.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from demoforge.errors import OptionError
from demoforge.extractors.replay import StateError

ALIGNMENTS = ("first", "last")
REPRODUCE_LIMIT_M = 0.01  # max eef distance between replay and recording that "reproduces"
# the other alignment's error must be this many times larger, and larger by this much, to
# decide (an arm that barely moves fits both alignments to float precision)
DECISIVE_RATIO = 2.0
DECISIVE_MARGIN_M = 1e-4

RULE_ONE_ROW_PER_FRAME = "one state row per frame"
RULE_RECORDED_EEF = "replay reproduces the recorded eef position"
RULE_DEFAULT = "no recorded eef position: first T rows by default"
RULE_GIVEN = "given by the caller"


class StateAlignmentError(StateError):
    """Neither the first nor the last T state rows reproduce the recorded end effector, or the
    episodes of one dataset disagree on which do."""


@dataclass(frozen=True)
class StateAlignment:
    """How an episode's state rows map to its frames.

    alignment: ``"first"`` (row t is frame t) or ``"last"`` (row t + 1 is frame t).
    rule: why (``RULE_*``, categorical).
    errors: median |replayed - recorded| eef distance in metres per candidate alignment, when
        the choice was made from the recorded eef; empty otherwise.
    """

    alignment: str
    rule: str
    errors: dict[str, float] = field(default_factory=dict)

    @property
    def decisive(self) -> bool:
        """True when the recorded eef clearly tells the two alignments apart (an episode whose
        arm barely moves fits both)."""
        if len(self.errors) < 2:
            return False
        chosen = self.errors[self.alignment]
        other = max(v for k, v in self.errors.items() if k != self.alignment)
        return other > max(DECISIVE_RATIO * chosen, chosen + DECISIVE_MARGIN_M)


def frame_rows(num_rows: int, num_frames: int, alignment: str) -> slice:
    """The rows (a slice) of ``num_rows`` saved states that are the ``num_frames`` frames."""
    if alignment not in ALIGNMENTS:
        raise OptionError(f"unknown state alignment {alignment!r}; expected one of {ALIGNMENTS}")
    start = num_rows - num_frames if alignment == "last" else 0
    return slice(start, start + num_frames)


def _median_error(replayed: np.ndarray, recorded: np.ndarray) -> float:
    """Median eef distance (m) over frames; replayed, recorded: (T, 3) world metres. The
    median, so that one corrupt frame does not decide the alignment: the fidelity check
    (max over frames) reports that frame afterwards."""
    return float(np.median(np.linalg.norm(replayed - recorded, axis=1)))


def choose_alignment(
    replayed_eef: np.ndarray, num_frames: int, recorded_eef: np.ndarray | None, where: str
) -> StateAlignment:
    """Decide which ``num_frames`` of the R replayed rows are the frames.

    replayed_eef: (R, 3) end-effector position replayed from every saved row, world metres,
        R = num_frames or num_frames + 1.
    recorded_eef: (num_frames, 3) the position the dataset recorded per frame, world metres,
        or None.
    Raises ``StateError`` for any other R and ``StateAlignmentError`` (naming ``where``, the
    episode) when neither alignment reproduces ``recorded_eef``.
    """
    rows = len(replayed_eef)
    if rows == num_frames:
        return StateAlignment("first", RULE_ONE_ROW_PER_FRAME)
    if rows != num_frames + 1:
        raise StateError(
            f"{where}: {rows} state rows for {num_frames} frames "
            f"(expected {num_frames} or {num_frames + 1})"
        )
    if recorded_eef is None:
        return StateAlignment("first", RULE_DEFAULT)
    errors = {
        a: _median_error(replayed_eef[frame_rows(rows, num_frames, a)], recorded_eef)
        for a in ALIGNMENTS
    }
    best = min(ALIGNMENTS, key=lambda a: errors[a])
    if errors[best] > REPRODUCE_LIMIT_M:
        raise StateAlignmentError(
            f"{where}: states have {rows} rows for {num_frames} frames and neither the first "
            f"nor the last {num_frames} reproduce the recorded eef position (median error "
            f"{errors['first']:.3g} m and {errors['last']:.3g} m, limit {REPRODUCE_LIMIT_M} m)"
        )
    return StateAlignment(best, RULE_RECORDED_EEF, errors)


def dataset_state_alignment(alignments: dict[int, StateAlignment]) -> str:
    """The one alignment of a dataset's episodes (``{episode_index: StateAlignment}``).

    Episodes that decide (``StateAlignment.decisive``) must agree; the others follow them.
    Raises ``StateAlignmentError`` naming the episodes of each side when they disagree.
    """
    sides: dict[str, list[int]] = {}
    for episode, choice in sorted(alignments.items()):
        if choice.decisive:
            sides.setdefault(choice.alignment, []).append(episode)
    if len(sides) > 1:
        raise StateAlignmentError(
            "episodes disagree on which state rows are the frames: "
            + "; ".join(f"{a} T rows: episodes {eps}" for a, eps in sorted(sides.items()))
        )
    if sides:
        return next(iter(sides))
    chosen = {c.alignment for c in alignments.values()}
    return chosen.pop() if len(chosen) == 1 else "first"
