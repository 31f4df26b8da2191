"""Files the service wrote, served by id only (docs/promises.md, promise 13).

A row's path is relative to the data dir; it must resolve inside it, with no
symlink anywhere on the way, to a regular file of the registered size and
sha256. Nothing from a request ever becomes a path.
"""

from __future__ import annotations

import hashlib
import os
import stat
from pathlib import Path


class UnsafePath(Exception):
    """The registered path leaves the data dir or crosses a symlink."""


class FileMismatch(Exception):
    """The file on disk is missing or differs from its row (size or sha256)."""


def sha256_file(path: str | os.PathLike[str], chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def resolve_inside(root: Path, relative: str) -> Path:
    """`root / relative`, refused if it escapes root or any component is a symlink."""
    root = root.resolve()
    if "\x00" in relative or os.path.isabs(relative):
        raise UnsafePath(f"refusing path {relative!r}")
    candidate = Path(os.path.normpath(root / relative))
    if not candidate.is_relative_to(root) or candidate == root:
        raise UnsafePath(f"path {relative!r} leaves the data dir")
    here = root
    for part in candidate.relative_to(root).parts:
        here = here / part
        try:
            mode = os.lstat(here).st_mode
        except FileNotFoundError as e:
            raise FileMismatch(f"{relative} is missing on disk") from e
        if stat.S_ISLNK(mode):
            raise UnsafePath(f"refusing symlink {relative!r}")
    if not stat.S_ISREG(os.lstat(candidate).st_mode):
        raise UnsafePath(f"{relative!r} is not a regular file")
    return candidate


def verified_file(root: Path, relative: str, size: int, sha256: str) -> Path:
    """The registered file, checked against its row; raises UnsafePath or FileMismatch."""
    path = resolve_inside(root, relative)
    if path.stat().st_size != size:
        raise FileMismatch(f"{relative}: size on disk differs from the registered {size} bytes")
    if sha256_file(path) != sha256:
        raise FileMismatch(f"{relative}: sha256 on disk differs from the registered one")
    return path
