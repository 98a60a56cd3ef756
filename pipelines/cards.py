"""Writing and checking the data card of a dataset on disk."""

from __future__ import annotations

from pathlib import Path

from data_cards.card import CardMeta, read_card_meta, render_card, write_card_meta
from pipelines.atomic import write_text_atomic
from pipelines.dataset_io import open_dataset


def card_text(root: Path, meta: CardMeta | None = None) -> str:
    """Render the card of the dataset at ``root`` from its files (and ``meta`` if given)."""
    view = open_dataset(root)
    meta = meta or read_card_meta(root) or CardMeta(title=Path(root).name, description="")
    return render_card(view.info, sorted(view.tasks.values()), meta)


def write_card(root: Path, meta: CardMeta | None = None) -> Path:
    """Store ``meta`` (when given) and (re)write README.md at the dataset root."""
    root = Path(root)
    if meta is not None:
        write_card_meta(root, meta)
    path = root / "README.md"
    write_text_atomic(path, card_text(root, meta))
    return path


def check_card(root: Path) -> list[str]:
    """Lines where README.md differs from the card the data renders; empty when it matches."""
    import difflib

    path = Path(root) / "README.md"
    if not path.exists():
        return [f"{path}: no data card"]
    expected = card_text(root).splitlines()
    actual = path.read_text(encoding="utf-8").splitlines()
    return [
        line
        for line in difflib.unified_diff(
            actual, expected, "README.md", "rendered from data", lineterm="", n=0
        )
        if not line.startswith("@@")
    ]
