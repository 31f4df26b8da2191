"""How big the commits since BASE are, as a submission counts them; exit 1 over a limit.

    python scripts/submission_size.py BASE [--max-diff-mib 256] [--max-pack-mib 512]

A submission is every commit after the last one that landed (BASE). It is refused whole
when its commits, packed as git sends them, pass 512 MiB, or when the diffs of all its
commits, added up as text, pass 256 MiB. A file added in one commit and removed in a
later one counts twice, and a binary file counts at its patch's size (`git diff
--binary`: compressed, then base85, about 1.1 to 1.2 bytes a byte of a checkpoint). A study's
carried checkpoints (docs/studies.md) are what can pass it: carry once a sitting, at its
end, and run this before stopping. It prints each commit's diff size, the largest files
of the range, the sums and the limits.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from collections import Counter
from pathlib import Path

MIB = 1024 * 1024


def _git(repo: Path, *args: str) -> bytes:
    return subprocess.run(["git", *args], cwd=repo, check=True, capture_output=True).stdout


def commits_since(repo: Path, base: str) -> list[str]:
    """The commits after BASE up to HEAD, oldest first."""
    out = _git(repo, "rev-list", "--reverse", f"{base}..HEAD").decode()
    return out.split()


def diff_bytes(repo: Path, commit: str) -> Counter[str]:
    """Bytes of `commit`'s binary patch against its first parent, per file path."""
    patch = _git(repo, "show", "--binary", "--format=", "--no-renames", commit)
    sizes: Counter[str] = Counter()
    path = ""
    for line in patch.splitlines(keepends=True):
        if line.startswith(b"diff --git "):
            path = line.decode(errors="replace").split(" b/", 1)[-1].strip()
        sizes[path] += len(line)
    return sizes


def pack_bytes(repo: Path, base: str) -> int:
    """Bytes of the range packed as git sends it (a bundle of BASE..HEAD)."""
    bundle = subprocess.run(
        ["git", "bundle", "create", "-", f"{base}..HEAD"],
        cwd=repo,
        check=True,
        capture_output=True,
    )
    return len(bundle.stdout)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("base", help="the last commit that landed (the submission's base)")
    p.add_argument("--max-diff-mib", type=float, default=256.0)
    p.add_argument("--max-pack-mib", type=float, default=512.0)
    p.add_argument("--repo", default=".", help="the repository (default: here)")
    args = p.parse_args(argv)
    repo = Path(args.repo)
    commits = commits_since(repo, args.base)
    if not commits:
        print(f"no commits after {args.base}")
        return 0
    per_file: Counter[str] = Counter()
    total = 0
    for commit in commits:
        sizes = diff_bytes(repo, commit)
        per_file.update(sizes)
        total += sum(sizes.values())
        subject = _git(repo, "log", "-1", "--format=%h %s", commit).decode().strip()
        print(f"{sum(sizes.values()) / MIB:9.2f} MiB  {subject[:90]}")
    print("largest files over the range:")
    for path, size in per_file.most_common(8):
        print(f"{size / MIB:9.2f} MiB  {path}")
    packed = pack_bytes(repo, args.base)
    print(f"diffs: {total / MIB:.2f} MiB of {args.max_diff_mib:g} MiB allowed")
    print(f"packed: {packed / MIB:.2f} MiB of {args.max_pack_mib:g} MiB allowed")
    over = total > args.max_diff_mib * MIB or packed > args.max_pack_mib * MIB
    if over:
        print("over a limit: this submission would be refused whole", file=sys.stderr)
    return 1 if over else 0


if __name__ == "__main__":
    sys.exit(main())
