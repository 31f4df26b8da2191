"""A `rolah train` run directory: config.json, metrics.jsonl, checkpoints/iter-NNNNNN.pt.

Standard library only, so the CLI can find checkpoints before it loads torch.
"""

from __future__ import annotations

from pathlib import Path


def checkpoint_path(run_dir: Path, iteration: int) -> Path:
    return run_dir / "checkpoints" / f"iter-{iteration:06d}.pt"


def latest_checkpoint_file(run_dir: Path) -> Path | None:
    """The run's newest checkpoint file (iterations are zero-padded, so names sort)."""
    found = sorted((run_dir / "checkpoints").glob("iter-*.pt"))
    return found[-1] if found else None
