"""What the benchmark scripts share (imported as ``benchmarks.common`` with the repository
root on ``sys.path``, as each script puts it there)."""

from __future__ import annotations

import subprocess
from pathlib import Path


def code_version(root: Path) -> str:
    """``git describe --always --dirty`` of the tree at ``root``, for a report's header."""
    try:
        out = subprocess.run(["git", "-C", str(root), "describe", "--always", "--dirty"],
                             capture_output=True, text=True, timeout=10, check=True)
        return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown (not a git checkout)"
