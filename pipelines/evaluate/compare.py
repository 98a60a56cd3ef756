"""``eval compare``: two runs paired on the seeds (sim) or episodes (offline) they share:
Newcombe's interval and the exact McNemar p, or per-dimension error differences."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from demoforge.evaluators.stats import (
    mcnemar_exact,
    paired_counts,
    paired_difference_interval,
)
from demoforge.pipelines.evaluate.sim import EvalError

RUN_COLUMNS = {"sim": ("seed", "success"), "offline": ("episode",)}  # what pairing reads


def _load_run(path: Path) -> tuple[dict, pa.Table]:
    """An eval run's summary and episode rows, checked for what ``compare_runs`` reads."""
    path = Path(path)
    summary_path, rows_path = path / "summary.json", path / "episodes.parquet"
    if not summary_path.exists() or not rows_path.exists():
        raise EvalError(f"{path}: not an eval run (summary.json and episodes.parquet expected)")
    try:
        summary = json.loads(summary_path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise EvalError(f"{summary_path}: not valid JSON ({exc})") from exc
    if not isinstance(summary, dict) or summary.get("kind") not in RUN_COLUMNS:
        raise EvalError(f"{summary_path}: no eval run summary (its kind is not sim or offline)")
    try:
        table = pq.read_table(rows_path)
    except (pa.ArrowException, OSError) as exc:
        raise EvalError(f"{rows_path}: cannot read the episode rows ({exc})") from exc
    missing = [c for c in RUN_COLUMNS[summary["kind"]] if c not in table.column_names]
    if missing:
        raise EvalError(f"{rows_path}: a {summary['kind']} run without columns {missing}")
    return summary, table


def compare_runs(run_a: Path, run_b: Path) -> dict:
    """Paired comparison of two runs on what they share: seeds (sim) or episodes (offline)."""
    summary_a, table_a = _load_run(run_a)
    summary_b, table_b = _load_run(run_b)
    if summary_a["kind"] != summary_b["kind"]:
        raise EvalError(f"cannot compare a {summary_a['kind']} run with a {summary_b['kind']} run")
    out = {
        "kind": summary_a["kind"],
        "a": str(run_a),
        "b": str(run_b),
        "policy_a": summary_a.get("policy"),
        "policy_b": summary_b.get("policy"),
    }
    if summary_a["kind"] == "sim":
        a = {r["seed"]: r["success"] for r in table_a.to_pylist()}
        b = {r["seed"]: r["success"] for r in table_b.to_pylist()}
        shared = sorted(set(a) & set(b))
        if not shared:
            raise EvalError("the runs share no seeds")
        counts = paired_counts([a[s] for s in shared], [b[s] for s in shared])
        diff = paired_difference_interval(counts)
        out.update(
            shared_seeds=len(shared),
            success_rate_a=(counts.both + counts.only_a) / counts.n,
            success_rate_b=(counts.both + counts.only_b) / counts.n,
            difference=diff.estimate,
            difference_newcombe95=[diff.low, diff.high],
            discordant={"only_a": counts.only_a, "only_b": counts.only_b},
            mcnemar_exact_p=mcnemar_exact(counts.only_a, counts.only_b),
        )
        return out
    rows_a = {r["episode"]: r for r in table_a.to_pylist()}
    rows_b = {r["episode"]: r for r in table_b.to_pylist()}
    shared = sorted(set(rows_a) & set(rows_b))
    if not shared:
        raise EvalError("the runs share no episodes")
    first_a, first_b = rows_a[shared[0]], rows_b[shared[0]]
    keys = [
        k
        for k in first_a
        if k.startswith("one_step/")
        and ("/mse/" in k or "/nmse" in k or "/l1/" in k or k.endswith("arm_mse_mean"))
        and isinstance(first_a[k], float)
        and isinstance(first_b.get(k), float)
    ]
    out["shared_episodes"] = len(shared)
    out["difference_a_minus_b"] = {
        k: float(np.mean([rows_a[e][k] - rows_b[e][k] for e in shared])) for k in keys
    }
    return out


def compare_rows(result: dict) -> list[tuple[str, str]]:
    """``compare_runs``' result as (figure, value) rows for a table."""
    rows = [
        (
            "runs",
            f"A = {result['a']} ({result['policy_a']}); B = {result['b']} ({result['policy_b']})",
        )
    ]
    if result["kind"] == "sim":
        low, high = result["difference_newcombe95"]
        rows += [
            ("shared seeds", str(result["shared_seeds"])),
            ("success rate A", f"{result['success_rate_a']:.1%}"),
            ("success rate B", f"{result['success_rate_b']:.1%}"),
            ("A - B (Newcombe 95%)", f"{result['difference']:+.1%} [{low:+.1%}, {high:+.1%}]"),
            (
                "discordant (only A / only B)",
                f"{result['discordant']['only_a']} / {result['discordant']['only_b']}",
            ),
            ("exact McNemar p", f"{result['mcnemar_exact_p']:.3g}"),
        ]
        return rows
    rows.append(("shared episodes", str(result["shared_episodes"])))
    rows += [(f"A - B {k}", f"{v:+.4g}") for k, v in result["difference_a_minus_b"].items()]
    return rows
