"""Atomic output files: a crash never leaves a half-written result that looks complete."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np


def _atomic(path: Path, write) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_text_atomic(text: str, path: Path) -> None:
    """Write text to ``path`` through a temporary file and a rename."""
    _atomic(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


def write_json_atomic(obj, path: Path) -> None:
    """Write JSON (indented) atomically."""
    write_text_atomic(json.dumps(obj, indent=2) + "\n", path)


def write_npz_atomic(path: Path, **arrays) -> None:
    """np.savez to ``path`` through a temporary file and a rename: the file is whole or absent."""

    def write(tmp):
        with open(tmp, "wb") as f:  # a file object: np.savez would append .npz to a name
            np.savez(f, **arrays)

    _atomic(path, write)


def write_csv_atomic(df, path: Path) -> None:
    """Write a DataFrame as CSV atomically (no index column)."""
    _atomic(path, lambda tmp: df.to_csv(tmp, index=False, float_format="%.7g"))


def save_figure_atomic(fig, path: Path, dpi: int = 120) -> None:
    """Save a matplotlib figure atomically and close it."""
    import matplotlib.pyplot as plt

    fmt = Path(path).suffix.lstrip(".") or "png"
    _atomic(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format=fmt))
    plt.close(fig)


def write_parquet_atomic(df, path: Path) -> None:
    """Write a DataFrame as parquet atomically (no index)."""
    _atomic(path, lambda tmp: df.to_parquet(tmp, index=False))

