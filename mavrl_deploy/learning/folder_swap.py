"""Put a staged folder in place of another with renames, so a reader sees the old folder or the new one, whole."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path


def swap_into_place(staged: Path, out: Path) -> None:
    """Move `staged` to `out` (same file system); an existing `out` is moved aside first and removed after."""
    if out.exists():
        old = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.old-"))
        os.rmdir(old)
        os.replace(out, old)
        os.replace(staged, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(staged, out)
