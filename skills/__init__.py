"""Reusable skill behaviours (canonicalize-align, keypoints, folds, ironing) and policies."""

from __future__ import annotations

import os
from pathlib import Path

CHECKPOINTS = Path(__file__).parent / "checkpoints"
"""Where the shipped checkpoints live (``funnel_shirt.pt``, ``keypoints_{category}.pt``)."""


def resolve_checkpoint_path(path: str | os.PathLike[str]) -> Path:
    """``path`` as given (relative to the working directory), else the shipped checkpoint
    of that name: a tree can name ``funnel_shirt.pt`` and run from any directory."""
    p = Path(path).expanduser()
    if p.is_file() or p.is_absolute():
        return p
    shipped = CHECKPOINTS / p
    return shipped if shipped.is_file() else p
