"""Where a result came from: the project checkout's commit (run folders' settings.json,
benchmark result files)."""

from __future__ import annotations

import subprocess
from pathlib import Path


def checkout_commit() -> str:
    """The project checkout's commit ("+changes" when its tracked files differ from it),
    or "unknown" outside a git checkout."""
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+changes" if dirty else "")
