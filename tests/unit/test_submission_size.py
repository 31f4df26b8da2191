"""scripts/submission_size.py counts a submission's diffs as the limit does: a binary file
at its patch's size, and a file added then removed twice."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))
import submission_size  # noqa: E402

BLOB = 300_000  # random bytes: deflate cannot shrink them, base85 adds a quarter


def _git(repo: Path, *args: str) -> str:
    env = {
        **os.environ,
        "GIT_AUTHOR_NAME": "t",
        "GIT_AUTHOR_EMAIL": "t@t",
        "GIT_COMMITTER_NAME": "t",
    }
    env["GIT_COMMITTER_EMAIL"] = "t@t"
    done = subprocess.run(["git", *args], cwd=repo, check=True, capture_output=True, env=env)
    return done.stdout.decode().strip()


def _repo(tmp_path: Path) -> tuple[Path, str]:
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    (repo / "README").write_text("base\n")
    _git(repo, "add", ".")
    _git(repo, "commit", "-qm", "base")
    base = _git(repo, "rev-parse", "HEAD")
    (repo / "ckpt.pt").write_bytes(os.urandom(BLOB))
    (repo / "notes.txt").write_text("a line\n" * 100)
    _git(repo, "add", ".")
    _git(repo, "commit", "-qm", "carry")
    (repo / "ckpt.pt").unlink()
    _git(repo, "commit", "-qam", "drop")
    return repo, base


def test_a_binary_file_added_then_removed_counts_twice_at_its_patch_size(tmp_path):
    repo, base = _repo(tmp_path)
    added, removed = (
        submission_size.diff_bytes(repo, c) for c in submission_size.commits_since(repo, base)
    )
    assert 1.2 * BLOB < added["ckpt.pt"] < 1.35 * BLOB
    assert 1.2 * BLOB < removed["ckpt.pt"] < 1.35 * BLOB
    assert 700 < added["notes.txt"] < 1200  # the text file's 100 added lines and header
    assert "notes.txt" not in removed


def test_the_limit_is_enforced_and_packed_size_counts_the_blob(tmp_path, capsys):
    repo, base = _repo(tmp_path)
    assert submission_size.pack_bytes(repo, base) > BLOB  # random bytes do not pack smaller
    mib = 3 * BLOB / submission_size.MIB
    assert submission_size.main([base, "--repo", str(repo), "--max-diff-mib", str(mib)]) == 0
    assert submission_size.main([base, "--repo", str(repo), "--max-diff-mib", str(mib / 2)]) == 1
    assert "would be refused" in capsys.readouterr().err
