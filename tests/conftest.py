"""Tests at four levels: pure math (hand-computed values), components, integration over real
sockets and processes (marker `integration`), and tiny-budget smoke runs of every CLI command."""

import os
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
SHARED_DIR = Path(os.environ.get("MAVRL_SHARED", REPO_ROOT.parent / "shared"))
sys.path.insert(0, str(REPO_ROOT))
