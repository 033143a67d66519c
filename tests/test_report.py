"""`mavrl log report`: the after-flight page of a dry-run log and of a lockstep flight with a failsafe, opened in
headless Chromium (Debian's `chromium`): every section rendered, no broken image, no console error; a screenshot."""

from __future__ import annotations

import subprocess
import sys

import pytest
from chromium_cdp import Chromium, chromium_binary
from test_dryrun import env
from test_failsafes import FreezableDepth, fly_with_fault
from test_flight import build_models, mission_goal, small_config

from mavrl_deploy.dryrun import config_to_toml
from mavrl_deploy.report.page import SECTIONS, ReportError, write_report

pytestmark = pytest.mark.integration
# The page as the browser lays it out: each section's height, the widest plot in it, its images' state.
PAGE_STATE_JS = """(() => {
  const sections = {};
  for (const s of document.querySelectorAll('section')) {
    const svgs = Array.from(s.querySelectorAll('svg')).map(e => e.getBoundingClientRect());
    sections[s.id] = {height: s.getBoundingClientRect().height, text: s.innerText.length,
                      svg_width: Math.max(0, ...svgs.map(r => r.width)), svg_height: Math.max(0, ...svgs.map(r => r.height)),
                      images: s.querySelectorAll('img').length};
  }
  const broken = Array.from(document.images).filter(i => !i.complete || i.naturalWidth === 0).map(i => i.alt);
  return {sections, broken, images: document.images.length, title: document.title,
          verdict: (document.querySelector('.verdict') || {}).innerText || '',
          faults: Array.from(document.querySelectorAll('tr.fault td.code')).map(td => td.innerText)};
})()"""


@pytest.fixture(scope="session")
def flight_models(tmp_path_factory):
    return build_models(tmp_path_factory.getbasetemp() / "flight-models")


@pytest.fixture(scope="module")
def browser():
    binary = chromium_binary()
    if binary is None:
        pytest.skip("headless Chromium is not installed (Debian: apt-get install chromium; .ci/run installs it where "
                    "the package can be installed): the report's browser checks need it")
    c = Chromium(binary)
    yield c
    c.close()


@pytest.fixture(scope="module")
def dry_run_report(flight_models, tmp_path_factory):
    """`mavrl dry-run --lockstep` through a sparse forest: the command writes flight.html beside flight.mcap."""
    from sim_bridge.world.generator import generate_world

    base = tmp_path_factory.mktemp("report-dry")
    cfg = small_config()
    world = generate_world(3, poisson_radius_m=8.0)
    (base / "small.toml").write_text(config_to_toml(cfg))
    world.save(base / "world.json")
    goal = mission_goal(world, cfg, 3.0)
    out = base / "out"
    r = subprocess.run([sys.executable, "-m", "mavrl_deploy.cli", "dry-run", "--lockstep", "--world", str(base / "world.json"),
                        "--config", str(base / "small.toml"), "--model", str(flight_models["goal"]), "--out", str(out),
                        "--goal", *(f"{g:.3f}" for g in goal)], capture_output=True, text=True, env=env(), timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"report {out / 'flight.html'}" in r.stdout, r.stdout
    return out / "flight.html"


@pytest.fixture(scope="module")
def failsafe_report(flight_models, tmp_path_factory):
    """A lockstep flight whose camera stalls in the avoid phase (depth_stale: brake, then land), reported by the CLI."""
    from sim_bridge.world.generator import generate_world

    tmp = tmp_path_factory.mktemp("report-failsafe")
    holder = {}

    def factory(sim):
        holder["d"] = FreezableDepth(sim)
        return holder["d"]

    def inject(loop, sim, t):
        holder["d"].frozen = True

    f = fly_with_fault(small_config(brake_timeout_s=2.0), generate_world(1, obstacle_free=True), flight_models["goal"], tmp,
                       inject, depth_factory=factory)
    assert "depth_stale" in f.result.event_codes()
    out = tmp / "report.html"
    r = subprocess.run([sys.executable, "-m", "mavrl_deploy.cli", "log", "report", str(f.log_path), "--out", str(out)],
                       capture_output=True, text=True, env=env(), timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "failsafe (depth_stale" in r.stdout, r.stdout
    return out


def check_page(browser, page, tmp_path) -> dict:
    browser.events.clear()
    browser.open(page.resolve().as_uri())
    state = browser.evaluate(PAGE_STATE_JS)
    shot = browser.screenshot(tmp_path / f"{page.stem}.png")
    assert shot.stat().st_size > 50_000 and shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert browser.console_errors() == []
    assert state["broken"] == [] and state["images"] > 0, state["broken"]
    assert list(state["sections"]) == [sid for sid, _ in SECTIONS]
    for sid, sec in state["sections"].items():
        assert sec["height"] > 60 and sec["text"] > 20, (sid, sec)
        if sid != "summary":                       # every other section holds a plot, laid out at a readable size
            assert sec["svg_width"] > 500 and sec["svg_height"] > 100, (sid, sec)
    return state


def test_dry_run_report_renders_every_section(browser, dry_run_report, tmp_path):
    state = check_page(browser, dry_run_report, tmp_path)
    assert state["verdict"].startswith("Arrived at the goal"), state["verdict"]
    assert state["faults"] == []
    assert state["sections"]["events"]["images"] >= 3     # the depth the network saw at the events while flying


def test_failsafe_report_renders_every_section_and_names_the_failsafe(browser, failsafe_report, tmp_path):
    state = check_page(browser, failsafe_report, tmp_path)
    assert state["verdict"].startswith("A failsafe ended the mission") and "depth_stale" in state["verdict"]
    assert "depth_stale" in state["faults"] and "brake_timeout" in state["faults"], state["faults"]


def test_report_never_overwrites_a_file_it_did_not_write(failsafe_report, tmp_path):
    mine = tmp_path / "notes.html"
    mine.write_text("<html>the pilot's own notes</html>")
    with pytest.raises(ReportError, match="not a flight report"):
        write_report(failsafe_report.with_name("flight.mcap"), mine)
    assert mine.read_text() == "<html>the pilot's own notes</html>"
    again = write_report(failsafe_report.with_name("flight.mcap"), failsafe_report)   # an earlier report: rewritten
    assert again.path == failsafe_report and again.summary.outcome == "failsafe"
