"""Tests at four levels: pure math (hand-computed values), components, integration over real
sockets and processes (marker `integration`), and tiny-budget smoke runs of every CLI command."""

import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
# Recorded inputs that ship with the repository (tests/fixtures/README.md says what each one holds).
FIXTURES_DIR = REPO_ROOT / "tests" / "fixtures"
PX4_TLOG = FIXTURES_DIR / "px4_sih_companion.tlog"
sys.path.insert(0, str(REPO_ROOT))
