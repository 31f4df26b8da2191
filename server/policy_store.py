"""Outside policies stored under DATA_DIR/policies/, content-addressed, without a table.

A policy is its file, `policies/<sha256>.<zip|onnx>`, and a JSON sidecar beside it,
`policies/<sha256>.json` (format, env_id, size, sha256, what the loader read of it).
Both are written only after the file has been validated (worker/rl/outside_policy.py),
each atomically (temp file, fsync, os.replace); the sidecar comes last, so a policy
exists exactly when its sidecar does. Its id is the file's sha256. No database row:
an evaluate job names the id (`policy_id`), and the worker checks the file against the
sidecar's sha256 before it loads it.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
import time
from pathlib import Path
from typing import Any

from server.files import FileMismatch, UnsafePath, resolve_inside, verified_file

FOLDER = "policies"
ID_PATTERN = r"^[0-9a-f]{64}$"
SUFFIX = {"sb3": ".zip", "onnx": ".onnx"}


class PolicyConflict(ValueError):
    """The same file is already stored for another env or format."""


def _write_atomic(folder: Path, name: str, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, folder / name)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def read_meta(root: Path, policy_id: str) -> dict[str, Any] | None:
    """The sidecar of a stored policy, or None when there is none (or the id is malformed)."""
    if not re.fullmatch(ID_PATTERN, policy_id):
        return None
    try:
        path = resolve_inside(root, f"{FOLDER}/{policy_id}.json")
        meta: dict[str, Any] = json.loads(path.read_text())
    except (FileNotFoundError, UnsafePath, FileMismatch, ValueError):
        return None
    return meta


def store(
    root: Path, data: bytes, fmt: str, env_id: str, info: dict[str, Any]
) -> tuple[dict, bool]:
    """Store a validated policy file; (its sidecar, True if new). PolicyConflict when the
    same bytes are stored for another env or format."""
    import hashlib

    digest = hashlib.sha256(data).hexdigest()
    old = read_meta(root, digest)
    if old is not None:
        if (old["format"], old["env_id"]) != (fmt, env_id):
            raise PolicyConflict(
                f"this file is already stored as policy {digest} ({old['format']}, {old['env_id']})"
            )
        return old, False
    folder = root / FOLDER
    folder.mkdir(exist_ok=True)
    name = digest + SUFFIX[fmt]
    _write_atomic(folder, name, data)
    meta = {
        "id": digest,
        "format": fmt,
        "env_id": env_id,
        "size": len(data),
        "sha256": digest,
        "file": f"{FOLDER}/{name}",
        "created_at": time.time(),
        "info": info,
    }
    _write_atomic(folder, f"{digest}.json", json.dumps(meta, indent=1).encode())
    return meta, True


def list_meta(root: Path) -> list[dict[str, Any]]:
    """Every stored policy's sidecar, newest first."""
    folder = root / FOLDER
    found = [read_meta(root, p.stem) for p in folder.glob("*.json")] if folder.is_dir() else []
    return sorted((m for m in found if m), key=lambda m: -float(m["created_at"]))


def load_stored(root: Path, policy_id: str) -> tuple[Path, Any]:
    """(file, OutsidePolicy) of a stored policy, its file checked against the sidecar first.
    RuntimeError when it is gone or altered."""
    from worker.rl.outside_policy import load_policy

    meta = read_meta(root, policy_id)
    if meta is None:
        raise RuntimeError(f"policy {policy_id} no longer exists")
    try:
        path = verified_file(root, meta["file"], int(meta["size"]), meta["sha256"])
    except (UnsafePath, FileMismatch, FileNotFoundError) as e:
        raise RuntimeError(f"policy {policy_id}: {e}") from e
    return path, load_policy(path.read_bytes(), meta["format"], meta["env_id"])
