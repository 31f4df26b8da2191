"""The CPU cores this process may use (standard library only: the API process imports it)."""

from __future__ import annotations

import os


def usable_cores() -> int:
    """Cores in this process's affinity mask (what taskset or a container allows), at least 1."""
    return max(1, len(os.sched_getaffinity(0)))
