"""Small helpers shared by the experiment scripts: atomic CSV and PNG output."""

from __future__ import annotations

import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

from bayes_rmab.core.files import atomic_path  # noqa: E402


def write_csv(path: Path, rows: list[dict]) -> Path:
    """Write dict rows to ``path`` atomically (replacing an earlier run's file)."""
    with atomic_path(path, overwrite=True) as temporary, open(temporary, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return path


def save_figure(figure, path: Path) -> Path:
    with atomic_path(path, overwrite=True) as temporary:
        figure.savefig(temporary, dpi=120, bbox_inches="tight", format="png")
    return path
