"""The soak benchmark's short form: bench/soak.py's own code, two lockstep missions, its invariants (not timing).

Two missions (one warm-up) of the goal-seeking test model on the obstacle-free map, goal 3 m ahead, the small
camera: every mission arrives and lands, no failsafe fires, every message each log writer wrote reads back from
its MCAP file (log_messages_lost = 0, nothing dropped, every file complete), and the figures the benchmark
prints are all there and in its JSON. Memory growth and deadlines are figures for the full run, not asserted.
"""

from __future__ import annotations

import importlib.util
import json
import sys

import pytest
from test_faults_harness import build_models, mission_goal, small_config

from mavrl_deploy.config import PACKAGE_ROOT

pytestmark = pytest.mark.integration


@pytest.fixture(scope="session")
def flight_models(tmp_path_factory):
    return build_models(tmp_path_factory.getbasetemp() / "flight-models")


def load_soak():
    spec = importlib.util.spec_from_file_location("soak_bench", PACKAGE_ROOT / "bench" / "soak.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod        # dataclasses look their module up while the file executes
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_short_soak_loses_no_log_message_and_reports_every_figure(flight_models, tmp_path, capsys):
    soak = load_soak()
    results = tmp_path / "soak.json"
    report = soak.run_soak(0.01, cfg=small_config(), model_dir=flight_models["goal"], missions=2, warmup=1,
                           empty_world=True, goal_fn=lambda world, cfg: mission_goal(world, cfg, 3.0),
                           logs_dir=tmp_path / "logs", results_path=results)
    fig = report["figures"]
    assert fig["soak_missions"] == 2 and fig["soak_arrived"] == 2, report["missions"]
    assert fig["soak_failsafes"] == 0
    assert fig["log_messages_lost"] == 0 and fig["log_messages_dropped"] == 0 and fig["log_incomplete_files"] == 0
    assert all(m["log_read"] > 1000 and m["phase"] == "done" for m in report["missions"]), report["missions"]
    assert len(list((tmp_path / "logs").glob("*.mcap"))) == 2
    printed = capsys.readouterr().out
    for name in ("soak_missions", "soak_failsafes", "soak_deadline_misses", "rss_growth_pct", "log_messages_lost"):
        assert f"{name}=" in printed
    assert json.loads(results.read_text())["figures"] == fig


def test_soak_cli_refuses_bad_arguments(capsys):
    soak = load_soak()
    with pytest.raises(SystemExit) as info:
        soak.main(["--minutes", "0"])
    assert info.value.code == 2 and "--minutes must be > 0" in capsys.readouterr().err
