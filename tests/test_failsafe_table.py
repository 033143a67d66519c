"""The supervisor's failsafe table is complete, docs/faults.md holds it, and the flight loop's code keeps to its ports.

- every EventCode has one row in safety.FAILSAFE_TABLE, and every one is raised somewhere in the supervisor or the
  loop (no dead rows); every code the loop's code names is in the table and in docs/faults.md;
- docs/faults.md holds the table exactly as safety.failsafe_table_markdown() renders it;
- no module compares an event code against a bare string (they match EventCode members);
- the flight package probes nothing (no hasattr / getattr) and reads no other object's private attribute.
"""

from __future__ import annotations

import ast
from pathlib import Path

from mavrl_deploy.records import EventCode
from mavrl_deploy.safety import FAILSAFE_TABLE, failsafe_table_markdown

ROOT = Path(__file__).resolve().parent.parent
FLIGHT = sorted((ROOT / "mavrl_deploy" / "flight").glob("*.py"))
LOOP_SOURCES = [ROOT / "mavrl_deploy" / "safety.py", ROOT / "mavrl_deploy" / "pilot_goals.py", *FLIGHT]
FAULTS_MD = ROOT / "docs" / "faults.md"


def _trees(paths):
    return [(p, ast.parse(p.read_text(encoding="utf-8"), filename=str(p))) for p in paths]


def codes_raised(paths) -> set[EventCode]:
    """Every `EventCode.NAME` the sources name outside the table's own `Failsafe(...)` rows: what they can emit."""
    out = set()
    for _, tree in _trees(paths):
        in_rows = {id(n) for row in ast.walk(tree) if isinstance(row, ast.Call) and isinstance(row.func, ast.Name)
                   and row.func.id == "Failsafe" for n in ast.walk(row)}
        out |= {EventCode[n.attr] for n in ast.walk(tree) if isinstance(n, ast.Attribute) and id(n) not in in_rows
                and isinstance(n.value, ast.Name) and n.value.id == "EventCode"}
    return out


def test_every_code_has_one_row_and_is_raised():
    rows = [f.code for f in FAILSAFE_TABLE]
    assert len(rows) == len(set(rows)), "a code with two rows"
    raised = codes_raised(LOOP_SOURCES)
    assert raised <= set(rows), f"codes the loop can emit that the table lacks: {raised - set(rows)}"
    assert set(rows) == set(EventCode), set(EventCode) ^ set(rows)
    assert raised == set(rows), f"rows that nothing raises: {set(rows) - raised}"


def test_docs_faults_holds_the_table_and_every_code():
    text = FAULTS_MD.read_text(encoding="utf-8")
    assert failsafe_table_markdown() in text, ("docs/faults.md's failsafe table differs from safety.FAILSAFE_TABLE: "
                                               "paste safety.failsafe_table_markdown() over it")
    for code in codes_raised(LOOP_SOURCES):
        assert f"`{code}`" in text, code


def test_no_code_is_matched_as_a_bare_string():
    values = {c.value for c in EventCode}
    hits = []
    for path, tree in _trees(sorted((ROOT / "mavrl_deploy").rglob("*.py")) + sorted((ROOT / "bench").glob("*.py"))):
        for node in ast.walk(tree):
            if isinstance(node, ast.Compare):
                parts = [node.left, *node.comparators]
                for part in parts:
                    elts = part.elts if isinstance(part, (ast.Tuple, ast.List, ast.Set)) else [part]
                    hits += [f"{path.relative_to(ROOT)}:{node.lineno}: {e.value!r}" for e in elts
                             if isinstance(e, ast.Constant) and e.value in values
                             and any("code" in ast.unparse(p) for p in parts)]
    assert not hits, hits


def test_the_flight_package_probes_nothing_and_reads_no_private_attribute():
    bad = []
    for path, tree in _trees(FLIGHT):
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("hasattr", "getattr"):
                bad.append(f"{path.name}:{node.lineno}: {node.func.id}")
            if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__") \
                    and not (isinstance(node.value, ast.Name) and node.value.id in ("self", "cls")):
                bad.append(f"{path.name}:{node.lineno}: {ast.unparse(node)}")
    assert not bad, bad


def test_the_flight_package_imports_neither_the_simulator_nor_torch():
    import subprocess
    import sys

    code = ("import sys, mavrl_deploy.flight.stack; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'sim_bridge'}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]", out.stdout
