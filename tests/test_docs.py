"""The documentation against the code: docs/benchmarks.md and README's results table are what bench/report.py
writes from bench/results now, README shows the commands CI runs, every `mavrl` command README names exists and
answers --help, every link points into the repository, and the project speaks of itself, not of its history."""

from __future__ import annotations

import importlib.util
import json
import re
import shutil
import sys
from pathlib import Path

import pytest
from conftest import REPO_ROOT

from mavrl_deploy.cli import build_parser


def _report():
    spec = importlib.util.spec_from_file_location("bench_report", REPO_ROOT / "bench" / "report.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module      # dataclasses looks its module up while the class is built
    spec.loader.exec_module(module)
    return module


def test_benchmarks_md_and_the_readme_table_are_what_bench_report_writes_now():
    stale = _report().stale(REPO_ROOT)
    assert not stale, f"{[str(p.relative_to(REPO_ROOT)) for p in stale]} out of date: run python bench/report.py"


def test_a_new_figure_makes_the_docs_stale_until_the_report_is_rerun(tmp_path):
    report = _report()
    for rel in ("README.md", "docs/benchmarks.md", "models/default/eval.json"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(REPO_ROOT / rel, tmp_path / rel)
    shutil.copytree(REPO_ROOT / "bench" / "results", tmp_path / "bench" / "results")
    assert report.stale(tmp_path) == []
    path = tmp_path / "bench" / "results" / "policy_latency.json"
    data = json.loads(path.read_text())
    data["figures"]["policy_tick_ms_p99"] = 9.876
    path.write_text(json.dumps(data))
    assert set(report.stale(tmp_path)) == {tmp_path / "README.md", tmp_path / "docs" / "benchmarks.md"}
    assert "9.876" in report.render_all(tmp_path)[tmp_path / "docs" / "benchmarks.md"]
    (tmp_path / "bench" / "results" / "new_bench.json").write_text(json.dumps({"figures": {"new_figure": 1.5}}))
    assert "| `new_figure` | 1.5 |" in report.render_all(tmp_path)[tmp_path / "docs" / "benchmarks.md"]


def test_readme_shows_the_install_and_test_commands_ci_runs():
    readme = (REPO_ROOT / "README.md").read_text(encoding="utf-8")
    ci = (REPO_ROOT / ".ci" / "run").read_text(encoding="utf-8")
    ci_steps = [line.strip() for line in ci.splitlines() if re.match(r"\s*(pip install|python -m pytest)", line)]
    assert any(s.startswith("python -m pytest") for s in ci_steps) and sum(s.startswith("pip") for s in ci_steps) == 2
    dev = next(line for line in readme.splitlines() if "pip install -e '.[dev]'" in line)
    shown = [part.strip() for part in dev.split("&&")]
    for step in ci_steps:
        as_readme = step.replace("pip install -q ", "pip install ")
        assert as_readme in shown, f".ci/run runs `{step}` but README.md shows {shown}"
    assert len(readme.splitlines()) <= 200


def _readme_commands() -> set[tuple[str, ...]]:
    readme = (REPO_ROOT / "README.md").read_text(encoding="utf-8")
    found = set()
    for code in re.findall(r"`([^`]*)`", readme):
        for m in re.finditer(r"(?:^|[\s/(])mavrl ([a-z][a-z-]*)(?: ([a-z][a-z-]*))?", code):
            found.add(tuple(x for x in m.groups() if x))
    return found


def _subcommands(parser) -> dict:
    for action in parser._actions:  # argparse keeps its subparsers here and nowhere public
        if action.__class__.__name__ == "_SubParsersAction":
            return action.choices
    return {}


def test_every_mavrl_command_readme_names_exists_and_answers_help(capsys):
    names = _readme_commands()
    assert {("dry-run",), ("fly",), ("sim",)} <= {n[:1] for n in names}
    top = _subcommands(build_parser())
    for words in sorted(names):
        assert words[0] in top, f"README names `mavrl {words[0]}`, which is not a command"
        sub = _subcommands(top[words[0]])
        path = list(words[:1]) + ([words[1]] if len(words) > 1 and words[1] in sub else [])
        assert not sub or len(path) == 2 or len(words) == 1, f"README names `mavrl {' '.join(words)}`: no such subcommand"
        with pytest.raises(SystemExit) as exc:
            build_parser().parse_args([*path, "--help"])
        assert exc.value.code == 0 and "usage: mavrl " + " ".join(path) in capsys.readouterr().out


def _doc_files() -> list[Path]:
    return [REPO_ROOT / "README.md", *sorted((REPO_ROOT / "docs").glob("*.md"))]


def test_every_link_in_the_docs_points_into_the_repository():
    for doc in _doc_files():
        text = doc.read_text(encoding="utf-8")
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text):
            assert not re.match(r"[a-z]+://", target), f"{doc.name}: external link {target}"
            resolved = (doc.parent / target).resolve()
            assert resolved.is_relative_to(REPO_ROOT) and resolved.exists(), f"{doc.name}: {target} does not exist"
        outside = re.search(r"\.\./shared|/work/|/tmp/(?!mavrl-sim-camera\.sock)", text)
        assert not outside, f"{doc.name} names a path outside the repository: {outside.group(0)}"


HISTORY = re.compile(r"session[ -][0-9]|issue[ -][0-9]|issue #[0-9]", re.IGNORECASE)


def test_the_project_speaks_of_itself_not_of_its_history():
    roots = ["README.md", "docs", "mavrl_deploy", "sim_bridge", "bench", "tests", "calibration", "systemd", "models"]
    hits = []
    for root in roots:
        path = REPO_ROOT / root
        files = [path] if path.is_file() else [p for p in path.rglob("*") if p.suffix in (".py", ".md", ".toml", ".service")]
        for f in files:
            for n, line in enumerate(f.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
                if HISTORY.search(line):
                    hits.append(f"{f.relative_to(REPO_ROOT)}:{n}: {line.strip()[:100]}")
    assert not hits, "\n".join(hits)
