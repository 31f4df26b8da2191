"""Each iteration's metrics as TensorBoard scalars and as CSV rows, beside metrics.jsonl.

`MetricsSinks(csv_path, tb_dir, start)` writes, for every record `write(record)`
gets (an `IterationMetrics.to_dict()`), its numeric fields flattened by
`scalars()`: nested dicts and lists joined with '/' (`herd/spread`,
`adversary_returns/0`), booleans as 0/1, strings and None left out. Each is a
TensorBoard scalar (torch's SummaryWriter, event files in `tb_dir`, step =
iteration) and a CSV cell (column = the same tag). The CSV's columns are the
union of the keys seen, in first-seen order with `iteration` first; a row with
a key the header lacks rewrites the file with the wider header.

A resumed run passes `start`, the iteration it resumes from: CSV rows past it
are dropped, and the new event file's purge_step hides the old files' events
past it, so each iteration appears once in both (a fresh run over an old
directory passes 0). Part of the RL core: no server, no viser.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

CSV_NAME = "metrics.csv"
EVENTS_GLOB = "events.out.tfevents.*"


def scalars(record: Mapping[str, Any], prefix: str = "") -> dict[str, float]:
    """The numeric fields of a record, nested keys and list indices joined with '/'."""
    out: dict[str, float] = {}
    for key, value in record.items():
        out.update(_flatten(f"{prefix}{key}", value))
    return out


def _flatten(tag: str, value: Any) -> Iterator[tuple[str, float]]:
    if isinstance(value, Mapping):
        yield from scalars(value, tag + "/").items()
    elif isinstance(value, list | tuple):
        for i, item in enumerate(value):
            yield from _flatten(f"{tag}/{i}", item)
    elif isinstance(value, int | float):  # a bool is an int: 0 or 1
        yield tag, float(value)


def _cell(value: float | None) -> str:
    if value is None:
        return ""
    return str(int(value)) if value.is_integer() and math.isfinite(value) else repr(value)


def read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    """The header and rows of a metrics CSV ([], [] when there is none)."""
    if not path.exists():
        return [], []
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        return list(reader.fieldnames or []), rows


def write_csv(path: Path, columns: list[str], rows: list[dict[str, str]]) -> None:
    """Rewrite the CSV whole (through a temp file, renamed over it)."""
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns, restval="")
        writer.writeheader()
        writer.writerows(rows)
    tmp.replace(path)


def trim_csv(path: Path, last_iteration: int) -> list[str]:
    """Drop the rows past `last_iteration` (the checkpoint a run resumes from); the header
    kept (none, and no file, when no row is left)."""
    columns, rows = read_csv(path)
    kept = [r for r in rows if float(r["iteration"]) <= last_iteration]
    if not kept:  # a fresh start: the header of the new rows, not the old file's
        path.unlink(missing_ok=True)
        return []
    write_csv(path, columns, kept)
    return columns


class MetricsSinks:
    """The CSV and the TensorBoard event file of one run, from iteration `start` on."""

    def __init__(self, csv_path: Path, tb_dir: Path, start: int = 0) -> None:
        from torch.utils.tensorboard import SummaryWriter  # imports tensorboard: slow

        tb_dir.mkdir(parents=True, exist_ok=True)
        self.csv_path = csv_path
        self.columns = trim_csv(csv_path, start)
        earlier = any(tb_dir.glob(EVENTS_GLOB))
        self.writer = SummaryWriter(str(tb_dir), purge_step=start + 1 if earlier else None)

    def write(self, record: Mapping[str, Any]) -> None:
        """One iteration: its scalars to the event file (flushed) and a row to the CSV."""
        values = scalars(record)
        step = int(record["iteration"])
        for tag, value in values.items():
            if tag != "iteration":
                self.writer.add_scalar(tag, value, global_step=step)
        self.writer.flush()
        self._append_row(values)

    def _append_row(self, values: dict[str, float]) -> None:
        row = {tag: _cell(value) for tag, value in values.items()}
        new = [tag for tag in values if tag not in self.columns]
        if not new:
            with open(self.csv_path, "a", newline="") as f:
                csv.DictWriter(f, fieldnames=self.columns, restval="").writerow(row)
            return
        fresh = not self.columns
        _, rows = read_csv(self.csv_path)
        self.columns = self.columns + new if not fresh else _iteration_first(new)
        write_csv(self.csv_path, self.columns, [*rows, row])

    def close(self) -> None:
        self.writer.close()

    def __enter__(self) -> MetricsSinks:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _iteration_first(columns: list[str]) -> list[str]:
    return ["iteration", *[c for c in columns if c != "iteration"]]
