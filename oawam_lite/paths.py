"""Where the kit keeps its files. Everything generated lives under `data/` (override: OAWAM_DATA)."""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def data_dir() -> Path:
    """Root of generated and shipped data (`data/` in the repo unless OAWAM_DATA is set)."""
    return Path(os.environ.get("OAWAM_DATA", REPO / "data"))


def demos_dir(preset: str, suite: str) -> Path:
    """hdf5 demonstrations of one suite (ignored by git)."""
    return data_dir() / "demos" / preset / suite


def cache_dir(preset: str) -> Path:
    """Cached perception (VQ codes, slot features) for one preset (ignored by git)."""
    return data_dir() / "cache" / preset


def checkpoints_dir() -> Path:
    """Where training writes checkpoints (under data_dir(), so tests can redirect it)."""
    return data_dir() / "checkpoints"


def shipped_checkpoints_dir() -> Path:
    """The small lite checkpoints committed with the kit (always the repo's own `data/checkpoints`)."""
    return REPO / "data" / "checkpoints"


def paper_tables_dir() -> Path:
    """The paper's figures as CSV (transcribed from the paper: data/paper_tables/README.md; labelled as such)."""
    return REPO / "data" / "paper_tables"


def results_dir() -> Path:
    """Result CSVs written by evaluation runs."""
    return data_dir() / "results"


def reports_dir(preset: str) -> Path:
    return REPO / "reports" / preset
