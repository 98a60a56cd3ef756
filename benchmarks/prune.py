"""Would pruning the kinematic copy to the chains the features read pay? (issue 19, item 1)

For each model: its bodies, those on the kinematic chains the handle features need (world ->
every door's hinge and handle, world -> eef, world -> the finger bodies), and, with the others
deleted from the ``kinematic_spec`` by ``MjSpec.delete``, the compile time (cut + delete +
compile, best of ``--repeats``) and ``trace_kinematics`` per frame (best of 3), against the
unpruned copy, with the largest difference of the traced frames. An upper bound on what
pruning could gain: the chains are found on the compiled unpruned model here, which a pruning
loader would also have to do (or find them by name in the text).

    python benchmarks/prune.py [--door DATASET] [--write-result]

The RoboCasa-layout fixture (``tests/robocasa_layout.py``) is always measured; ``--door`` adds
episode 0 of a collected Door dataset.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.results import write_result  # noqa: E402
from demoforge.extractors.doors import discover_doors, find_eef, frame_body  # noqa: E402
from demoforge.extractors.replay import trace_kinematics  # noqa: E402
from demoforge.extractors.scene import kinematic_spec, read_model_xml  # noqa: E402
from demoforge.extractors.target_door import finger_bodies  # noqa: E402
from demoforge.pipelines.machinery.dataset_io import open_dataset  # noqa: E402

TRACED = ("eef_pos", "handle_pos", "handle_rot", "hinge_anchor", "hinge_axis", "finger_pos")


def chain_bodies(model: mujoco.MjModel) -> set[int]:
    """Bodies on the paths world -> each door's hinge body and handle body, world -> eef and
    world -> each finger body (body ids; the world, 0, not included)."""
    doors = discover_doors(model, None, None, "auto")
    eef_body = frame_body(model, find_eef(model, None))
    ends = [eef_body, *(int(b) for b in finger_bodies(model, eef_body))]
    ends += [b for d in doors for b in (d.handle_body, int(model.jnt_bodyid[d.joint_id]))]
    keep: set[int] = set()
    for body in ends:
        while body > 0:
            keep.add(int(body))
            body = int(model.body_parentid[body])
    return keep


def pruned_model(xml: str, off: list[str]) -> mujoco.MjModel:
    """The kinematic copy of ``xml`` without the bodies named ``off`` (and their subtrees)."""
    spec = kinematic_spec(xml)
    for name in off:
        body = spec.body(name)
        if body is not None:
            spec.delete(body)
    return spec.compile()


def best_seconds(run, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - start)
    return best


def trace(model: mujoco.MjModel, states: np.ndarray):
    doors = discover_doors(model, None, None, "auto")
    eef = find_eef(model, None)
    return trace_kinematics(model, states, doors, eef, finger_bodies(model, frame_body(model, eef)))


def measure(label: str, root: Path, repeats: int) -> list[str]:
    """One model's line: bodies, off-chain bodies, compile ms and trace us/frame both ways."""
    xml = read_model_xml(root / "extras" / "episode_000000" / "model.xml.gz")
    full = kinematic_spec(xml).compile()
    keep = chain_bodies(full)
    names = [mujoco.mj_id2name(full, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(full.nbody)]
    off = [names[i] for i in range(1, full.nbody) if i not in keep]
    line = f"| {label} | {full.nbody} | {len(off)} |"
    compile_full = best_seconds(lambda: kinematic_spec(xml).compile(), repeats) * 1e3
    if not off:
        return [line + f" {compile_full:.2f} | - | - | - | nothing to prune |"]
    pruned = pruned_model(xml, off)
    compile_pruned = best_seconds(lambda: pruned_model(xml, off), repeats) * 1e3
    states = open_dataset(root).extras(0).states
    states = np.concatenate([states] * max(1, 5000 // len(states)))
    per_frame = {}
    for name, model in (("full", full), ("pruned", pruned)):
        per_frame[name] = best_seconds(lambda m=model: trace(m, states), 3) / len(states) * 1e6
    a, b = trace(full, states), trace(pruned, states)
    diff = max(float(np.abs(getattr(a, k) - getattr(b, k)).max()) for k in TRACED)
    return [
        line + f" {compile_full:.2f} | {compile_pruned:.2f} | {per_frame['full']:.2f} | "
        f"{per_frame['pruned']:.2f} | max diff {diff:.1e}; off: {', '.join(off)} |"
    ]


def main() -> None:
    from tests.robocasa_layout import write_robocasa_dataset

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--door", type=Path, help="a collected Door dataset (episode 0)")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--write-result", action="store_true", help="docs/results/prune.md")
    args = parser.parse_args()
    lines = [
        "| model | bodies | off the chains | compile ms | pruned compile ms | trace us/frame "
        "| pruned trace us/frame | |",
        "|---|---|---|---|---|---|---|---|",
    ]
    with tempfile.TemporaryDirectory() as tmp:
        fixture = write_robocasa_dataset(Path(tmp) / "robocasa")
        lines += measure("RoboCasa-layout fixture", fixture, args.repeats)
    if args.door:
        lines += measure(f"Door ({args.door.name})", args.door, args.repeats)
    print("\n".join(lines))
    if args.write_result:
        print(f"written to {write_result('prune', lines)}")


if __name__ == "__main__":
    main()
