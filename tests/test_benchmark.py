"""`mavrl bench`: metrics against hand-computed cases, the permutation test against exact values, the reactive planner,
the fixed-speed reward, and tiny kinematic and full runs writing the CSV/JSON/PNGs."""

import csv
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from mavrl_deploy.benchmark.metrics import (
    astar_length_m,
    energy_per_m,
    first_goal_index,
    occupancy_grid,
    reference_length_m,
    score_trajectory,
)
from mavrl_deploy.benchmark.plots import pareto_front
from mavrl_deploy.benchmark.reactive import ACT_MAX, ReactiveConfig, ReactivePolicy, column_obstacles, plan, primitive_free_length
from mavrl_deploy.benchmark.stats import exact_permutation_p, permutation_test
from mavrl_deploy.benchmark.trial import BenchConfig, StackSpec, build_trials, seed_radius_m, select_maps
from mavrl_deploy.benchmark.variants import FixedSpeedBatch, default_velocity_term, fixed_speed_velocity_term
from mavrl_deploy.config import PACKAGE_ROOT

MODEL = PACKAGE_ROOT / "models" / "default"


# --- A* reference -----------------------------------------------------------------------------------


def test_astar_free_grid_is_the_straight_line():
    blocked = np.zeros((60, 60), dtype=bool)
    # 3-4-5 triangle on a 0.1 m grid: string pulling turns the 45-degree staircase into the straight segment.
    assert astar_length_m(blocked, 0.0, 0.0, 0.1, (0.0, 0.0), (4.0, 3.0)) == pytest.approx(5.0, abs=1e-9)


def test_astar_goes_around_a_wall_through_its_gap():
    blocked = np.zeros((50, 50), dtype=bool)
    blocked[:45, 25] = True  # wall at x = 2.5 m from y = 0 to 4.4 m; the gap is y >= 4.5 m
    length = astar_length_m(blocked, 0.0, 0.0, 0.1, (0.0, 0.0), (4.9, 0.0))
    ideal = math.hypot(2.5, 4.5) + math.hypot(2.4, 4.5)  # via the gap's corner cell (2.5, 4.5)
    assert ideal - 1e-9 <= length <= ideal * 1.02
    blocked[:, 25] = True
    assert math.isinf(astar_length_m(blocked, 0.0, 0.0, 0.1, (0.0, 0.0), (4.9, 0.0)))


def test_reference_on_an_empty_world_and_inflation():
    from sim_bridge.world.generator import generate_world
    from sim_bridge.world.model import World

    w = generate_world(3, obstacle_free=True)
    straight = float(np.linalg.norm((w.goal_enu_m - w.start_enu_m)[:2]))
    assert reference_length_m(w, w.start_enu_m, w.goal_enu_m, 0.2, 0.15) == pytest.approx(straight, abs=0.15)
    # One tree of radius 0.5 m at (0, 0): with a 0.2 m half-width, centres closer than 0.7 m are blocked.
    tree = World(np.array([[0.0, 0.0, 0.5, 8.0]]), np.zeros((0, 7)), np.zeros((0, 6)), (-2.0, 2.0, -2.0, 2.0), 6.0,
                 np.array([0.0, -1.5, 2.0]), np.array([0.0, 1.5, 2.0]))
    blocked, x0, y0 = occupancy_grid(tree, 2.0, 0.2, 0.1)
    xs, ys = x0 + 0.1 * np.arange(blocked.shape[1]), y0 + 0.1 * np.arange(blocked.shape[0])
    r = np.hypot(*np.meshgrid(xs, ys))
    clear_cut = np.abs(r - 0.7) > 1e-6
    assert np.array_equal(blocked[clear_cut], (r < 0.7)[clear_cut])
    # Around the 0.7 m inflated disc from 1.5 m on either side: two tangents and the arc between them. The grid
    # path hugs blocked cells (centres >= 0.7 m), so it is a few cells longer on this tight detour (3.52 m at 0.1 m).
    tangent = math.sqrt(1.5 ** 2 - 0.7 ** 2)
    arc = 0.7 * (math.pi - 2 * math.acos(0.7 / 1.5))
    detour = reference_length_m(tree, tree.start_enu_m, tree.goal_enu_m, 0.2, 0.1)
    assert 2 * tangent + arc - 0.02 < detour < (2 * tangent + arc) * 1.08


# --- trial metrics ----------------------------------------------------------------------------------


def _straight_flight(speed=2.0, n=60):
    t = np.arange(n) * 0.1
    p = np.column_stack([speed * t, np.zeros(n), np.full(n, 2.0)])
    v = np.tile([speed, 0.0, 0.0], (n, 1))
    return t, p, v


def test_score_success_hand_computed():
    t, p, v = _straight_flight()
    m = score_trajectory(t, p, v, goal_enu_m=(10.0, 0.0, 2.0), start_enu_m=(0.0, 0.0, 2.0), ref_length_m=10.0,
                         collision_index=None, end_reason="timeout", goal_tolerance_m=0.8)
    # x = 0.2 k reaches 9.2 m (0.8 m from the goal) at k = 46, t = 4.6 s.
    assert m.outcome == "success" and m.success and not m.collision
    assert m.mission_time_s == pytest.approx(4.6)
    assert m.path_length_m == pytest.approx(9.2)
    assert m.agv_m_s == pytest.approx(10.0 / 4.6)
    assert m.path_excess == pytest.approx(0.92)
    assert m.energy_per_m == pytest.approx(0.0, abs=1e-9)
    assert m.rel_end_distance == pytest.approx(0.08)
    assert m.mean_speed_m_s == pytest.approx(2.0)


def test_score_collision_and_timeout():
    t, p, v = _straight_flight()
    m = score_trajectory(t, p, v, (10.0, 0.0, 2.0), (0.0, 0.0, 2.0), 10.0, collision_index=10, end_reason="timeout")
    assert m.outcome == "collision" and m.collision and not m.success
    assert m.mission_time_s == pytest.approx(1.0) and m.path_length_m == pytest.approx(2.0)
    assert math.isnan(m.agv_m_s) and math.isnan(m.path_excess)
    assert m.rel_end_distance == pytest.approx(0.8)
    m = score_trajectory(t, p, v, (50.0, 0.0, 2.0), (0.0, 0.0, 2.0), 50.0, collision_index=None, end_reason="timeout")
    assert m.outcome == "timeout" and m.timeout and m.rel_end_distance == pytest.approx((50.0 - 11.8) / 50.0)
    # A collision after the goal was reached does not undo the success.
    m = score_trajectory(t, p, v, (4.0, 0.0, 2.0), (0.0, 0.0, 2.0), 4.0, collision_index=40, end_reason="timeout")
    assert m.success


def test_energy_and_goal_crossing_hand_computed():
    t = np.arange(4) * 0.1
    v = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.0, 0, 0], [1.0, 0, 0]])
    # a = 10, -10, 10 m/s^2 -> |da| = 20 + 20 over a 10 m reference.
    assert energy_per_m(t, v, 10.0) == pytest.approx(4.0)
    # A segment that passes the goal between samples counts (closest approach, not the samples).
    p = np.array([[0.0, -2.0, 0.0], [0.0, 2.0, 0.0]])
    assert first_goal_index(p, (0.5, 0.0, 0.0), 0.8) == 1
    assert first_goal_index(p, (1.0, 0.0, 0.0), 0.8) is None


# --- statistics -------------------------------------------------------------------------------------


def test_permutation_test_against_the_exact_value():
    a, b = [1, 1, 1], [0, 0, 0]
    # C(6, 3) = 20 relabellings; |diff| = 1 for exactly 2 of them.
    assert exact_permutation_p(a, b) == pytest.approx(0.1)
    diff, p = permutation_test(a, b, 10_000, seed=0)
    assert diff == pytest.approx(1.0)
    assert p == pytest.approx(0.1, abs=0.01)
    a, b = [1, 1, 1, 1, 0, 1, 1, 0], [0, 1, 0, 0, 1, 0, 0, 0]
    assert permutation_test(a, b, 10_000, seed=3)[1] == pytest.approx(exact_permutation_p(a, b), abs=0.01)
    assert permutation_test([1, 0, 1], [1, 0, 1], 1000)[1] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="at least one"):
        permutation_test([], [1])


def test_pareto_front():
    pts = [(1.0, 0.9), (2.0, 0.8), (1.5, 0.7), (0.5, 0.95), (2.0, 0.5)]
    assert pareto_front(pts) == [3, 0, 1]


# --- the reactive planner -----------------------------------------------------------------------------


def test_primitive_free_length_hand_computed():
    # One obstacle point 3 m straight ahead: along bearing 0 the 0.5 m disc touches it after 2.5 m;
    # along a bearing whose lateral offset at the point exceeds 0.5 m it never does.
    d = np.array([3.0])
    b = np.array([0.0])
    free = primitive_free_length(d, b, np.array([0.0, math.atan2(0.6, 3.0)]), 0.5, 12.0)
    assert free[0] == pytest.approx(2.5)
    assert free[1] == pytest.approx(12.0)


def test_column_obstacles_band():
    img = np.full((256, 256), 255, np.uint8)
    img[:, 120:136] = 64  # a pole ~3 m ahead in the middle columns, floor to ceiling
    col, bearing = column_obstacles(img, 12.0, 70.0, 0.6)
    assert col[128] == pytest.approx(64 * 12.0 / 255, abs=1e-5)
    assert col[0] == pytest.approx(12.0) and bearing[0] > 0 > bearing[-1]


def test_plan_goes_to_the_goal_and_around_a_pole():
    cfg = ReactiveConfig()
    free_img = np.full((256, 256), 255, np.uint8)
    x_t = np.array([math.log(21.0), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # goal 20 m straight ahead, hovering
    a, r, _, _ = plan(free_img, x_t, cfg, 12.0, 70.0, None)
    assert a[0] > 0.5 and abs(a[1]) < 1e-9 and abs(r) < 1e-9
    pole = free_img.copy()
    pole[:, 118:138] = 43  # ~2 m ahead, centred
    a, r, direction, free = plan(pole, x_t, cfg, 12.0, 70.0, None)
    assert abs(direction) > 0.1 and free >= cfg.min_free_m
    assert np.all(np.abs(a) <= ACT_MAX[:3] + 1e-12) and abs(r) <= ACT_MAX[3]
    wall = np.full((256, 256), 20, np.uint8)  # ~0.9 m everywhere: brake
    a, _, _, _ = plan(wall, np.array([math.log(21.0), 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]), cfg, 12.0, 70.0, None)
    assert a[0] < 0.0


def test_reactive_policy_interface():
    from mavrl_deploy.policy import PolicyInputError

    pol = ReactivePolicy()
    assert pol.depth_spec.size_px == 256 and not pol.has_decoder
    step = pol.step(np.full((256, 256), 255, np.uint8), np.array([2.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0]))
    assert step.action_raw.shape == (4,) and np.all(np.abs(step.action_raw) <= 1.0) and step.z_t.shape == (256,)
    assert step.action.yaw_rate_rad_s > 0.0  # goal 0.3 rad to the left
    with pytest.raises(PolicyInputError, match="uint8"):
        pol.step(np.zeros((10, 10)), np.zeros(7))
    pol.reset()


# --- fixed-speed reward ---------------------------------------------------------------------------------


def test_fixed_speed_reward_terms():
    from sim_bridge.env import EnvConfig

    cfg = EnvConfig()
    assert fixed_speed_velocity_term(np.array([2.5]), 1.7, -0.05)[0] == pytest.approx(-0.04)
    assert default_velocity_term(np.array([2.5, 4.0]), cfg).tolist() == pytest.approx([0.0, -0.04])


def test_fixed_speed_batch_replaces_the_velocity_term():
    from sim_bridge.env import RUNNING, EnvConfig, KinematicBatch, make_map_info
    from sim_bridge.world.generator import generate_world

    cfg = EnvConfig()
    m = make_map_info(generate_world(1, obstacle_free=True), cfg, 1, trav_m=math.inf)
    plain = KinematicBatch(3, m, cfg, seed=5)
    fixed = FixedSpeedBatch(3, m, cfg, seed=5, v_desire_m_s=1.0, lambda_v=-0.1)
    act = np.tile([0.5, 0.0, 0.0, 0.0], (3, 1))
    for _ in range(5):
        r0, r1 = plain.step(act), fixed.step(act)
    v = r1["x_t"][:, 1].astype(float)
    run = r1["outcome"] == RUNNING
    expect = r0["reward"][run] + (-0.1 * np.abs(v - 1.0) - default_velocity_term(v, cfg))[run]
    assert np.allclose(r1["reward"][run], expect, atol=1e-6)


# --- trials and runs ------------------------------------------------------------------------------------


def test_map_selection_groups_by_radius_and_replays():
    from sim_bridge.world.generator import generate_world

    cfg = BenchConfig(groups=3, maps=2, trials=2)
    maps = select_maps(cfg)
    assert [m.group for m in maps] == [0, 0, 1, 1, 2, 2]
    for m in maps:
        lo = 2.1 + 3.2 / 3 * m.group
        assert lo <= m.radius_m <= lo + 3.2 / 3 + 1e-9
        assert generate_world(m.seed).poisson_radius_m == pytest.approx(seed_radius_m(m.seed))
    stacks = [StackSpec("a", "reactive"), StackSpec("b", "reactive")]
    trials = build_trials(cfg, stacks, maps[:1])
    assert len(trials) == 4 and trials[0].goal_enu_m == trials[1].goal_enu_m != trials[2].goal_enu_m
    assert trials[0].replay_command().startswith(f"mavrl dry-run --world {maps[0].seed} --goal ")
    with pytest.raises(ValueError, match="mode"):
        BenchConfig(mode="fast")


def _cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "mavrl_deploy.cli", "bench", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=PACKAGE_ROOT)


def _check_outputs(out, n_trials, stacks):
    rows = list(csv.DictReader((out / "trials.csv").open()))
    assert len(rows) == n_trials and {r["stack"] for r in rows} == set(stacks)
    assert all(r["replay"].startswith("mavrl dry-run --world ") for r in rows)
    data = json.loads((out / "trials.json").read_text(), parse_constant=lambda c: pytest.fail(f"non-strict JSON {c}"))
    assert len(data["trials"]) == n_trials and data["meta"]["map_seeds"]
    summary = json.loads((out / "summary.json").read_text(), parse_constant=lambda c: pytest.fail(f"non-strict JSON {c}"))
    assert set(summary["stacks"]) == set(stacks) and summary["pvalues"]
    for name in ("groups.png", "pareto.png"):
        assert (out / name).stat().st_size > 1000
    assert list(out.glob("trajectory_*.png"))
    assert "permutation" in (out / "summary.md").read_text()


@pytest.mark.slow
@pytest.mark.integration
def test_tiny_kinematic_bench_on_two_processes(tmp_path):
    out = tmp_path / "kin"
    r = _cli("--mode", "kinematic", "--model", str(MODEL), "--maps", "2", "--groups", "2", "--trials", "1",
             "--stacks", "default,reactive", "--timeout-s", "8", "--workers", "2", "--permutations", "500",
             "--trajectories", "1", "--out", str(out))
    assert r.returncode == 0, r.stderr[-3000:]
    assert "kinematic_default_success=" in r.stdout and "kinematic_p_default_vs_reactive=" in r.stdout
    assert "2 local processes" in r.stdout
    _check_outputs(out, 4, ["default", "reactive"])


@pytest.mark.slow
@pytest.mark.integration
def test_tiny_full_bench(tmp_path):
    out = tmp_path / "full"
    r = _cli("--mode", "full", "--model", str(MODEL), "--maps", "1", "--groups", "1", "--trials", "1",
             "--stacks", "default,reactive", "--timeout-s", "3", "--workers", "1", "--permutations", "200",
             "--trajectories", "1", "--out", str(out))
    assert r.returncode == 0, r.stderr[-3000:]
    assert "full_reactive_tick_ms_p50=" in r.stdout
    _check_outputs(out, 2, ["default", "reactive"])
    rows = list(csv.DictReader((out / "trials.csv").open()))
    # 3 s of avoid phase flown in the lockstep stack: a real trajectory, timed ticks.
    assert all(float(r["tick_ms_p50"]) > 0 and float(r["path_length_m"]) > 0.5 for r in rows)


def test_ray_missing_is_a_clear_error(tmp_path, monkeypatch):
    import builtins

    from mavrl_deploy.benchmark.run import RAY_MISSING, Backend, BenchError

    real_import = builtins.__import__

    def no_ray(name, *a, **k):
        if name == "ray":
            raise ImportError("No module named 'ray'")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(BenchError, match="pip install ray"):
        with Backend(1, "local"):
            pass
    assert "pip install ray" in RAY_MISSING


def _row(stack, seed, trial, success, mode="kinematic"):
    return {"stack": stack, "kind": "reactive", "model_dir": "", "mode": mode, "group": 0, "group_label": "g0",
            "radius_m": 3.0, "map_seed": seed, "trial": trial, "start_e_m": 0.0, "start_n_m": 0.0, "start_u_m": 2.0,
            "start_yaw_enu_rad": 0.0, "goal_e_m": 0.0, "goal_n_m": 30.0, "goal_u_m": 2.0, "outcome": "success" if success
            else "collision", "success": success, "collision": not success, "timeout": False, "mission_time_s": 15.0,
            "path_length_m": 31.0, "reference_length_m": 30.0, "straight_length_m": 30.0, "agv_m_s": 2.0 if success
            else math.nan, "mean_speed_m_s": 2.0, "path_excess": 31 / 30 if success else math.nan, "energy_per_m": 0.5,
            "rel_end_distance": 0.0 if success else 0.5, "tick_ms_p50": 1.0, "tick_ms_p99": 2.0, "wall_s": 1.0,
            "replay": f"mavrl dry-run --world {seed} --goal 0 30 2"}


def test_merge_summary_and_gap_from_rows(tmp_path):
    from mavrl_deploy.benchmark import report
    from mavrl_deploy.benchmark.run import success_gap_lines

    meta = {"mode": "kinematic", "map_seeds": [1, 2], "config": {"trials": 2}}
    a = [_row("a", s, k, True) for s in (1, 2) for k in (0, 1)]
    b = [_row("b", s, k, k == 0) for s in (1, 2) for k in (0, 1)]
    report.write_rows(tmp_path / "a", a, meta, 200)
    report.write_rows(tmp_path / "b", b, meta, 200)
    rows, merged = report.merge_runs([tmp_path / "a", tmp_path / "b"])
    summary = report.summarise(rows, 2000)
    assert summary["table"]["a"]["all"]["success"] == 1.0 and summary["table"]["b"]["all"]["success"] == 0.5
    assert summary["table"]["b"]["all"]["agv_m_s"] == pytest.approx(2.0)  # over successful trials only
    p = next(x for x in summary["pvalues"] if x["group"] == "all")
    assert p["diff"] == pytest.approx(0.5) and p["p"] == pytest.approx(exact_permutation_p([1] * 4, [1, 0, 1, 0]), abs=0.03)
    with pytest.raises(ValueError, match="twice"):
        report.merge_runs([tmp_path / "a", tmp_path / "a"])
    full = [dict(_row("a", 1, 0, False), mode="full"), dict(_row("a", 2, 0, True), mode="full")]
    lines = success_gap_lines(full, a)
    assert "gap_a_trials=2" in lines and "gap_full_minus_kinematic_a_success_points=-50.0" in lines


def test_one_sided_permutation_test_against_scipy_and_its_direction():
    """The one-sided p against scipy.stats.permutation_test (the same statistic, 20k resamples each), and the
    direction: a clearly better a gives a small p for "greater" and a large one for "less"."""
    from scipy import stats as sps

    rng = np.random.default_rng(5)
    a = (rng.random(60) < 0.8).astype(float)
    b = (rng.random(60) < 0.6).astype(float)
    ours = permutation_test(a, b, 20_000, seed=1, alternative="greater")[1]
    ref = sps.permutation_test((a, b), lambda x, y, axis: np.mean(x, axis=axis) - np.mean(y, axis=axis),
                               permutation_type="independent", n_resamples=20_000, alternative="greater",
                               vectorized=True, random_state=2).pvalue
    assert ours == pytest.approx(ref, abs=0.01)
    assert ours < 0.05 < permutation_test(a, b, 5_000, seed=1, alternative="less")[1]
    two = permutation_test(a, b, 20_000, seed=1)[1]
    assert ours < two  # the directed test spends its whole level on one side
    with pytest.raises(ValueError, match="alternative"):
        permutation_test(a, b, 10, alternative="bigger")


def test_holm_adjustment():
    from mavrl_deploy.benchmark.stats import holm

    # Holm's step-down by hand: sorted 0.01, 0.02, 0.04, 0.30 -> x4, x3, x2, x1 with a running maximum.
    assert holm([0.04, 0.01, 0.30, 0.02]) == pytest.approx([0.08, 0.04, 0.30, 0.06])
    assert holm([0.5, 0.6]) == pytest.approx([1.0, 1.0])
    assert holm([]) == []
    with pytest.raises(ValueError, match="holm"):
        holm([0.1, 1.5])


def test_claims_are_one_sided_and_every_group_is_holm_adjusted():
    from mavrl_deploy.benchmark import report

    # The model under test (first stack) wins 10/10 against current_only's 4/10 and the reactive planner's 5/10.
    rows = ([_row("model", s, k, True) for s in (1, 2) for k in range(5)]
            + [_row("current_only", s, k, k < 2) for s in (1, 2) for k in range(5)]
            + [_row("reactive", s, k, k < 3 or (s == 1 and k == 3)) for s in (1, 2) for k in range(5)])
    summary = report.summarise(rows, 4000)
    by = {(p["a"], p["b"]): p for p in summary["pvalues"] if p["group"] == "all"}
    mc, mr, cr = by[("model", "current_only")], by[("model", "reactive")], by[("current_only", "reactive")]
    assert mc["claim"] and mr["claim"] and cr["claim"] is None and "p_one_sided" not in cr
    assert mc["p_one_sided"] < mc["p"]  # directed, and in the claimed direction
    family = [mc["p_one_sided"], mr["p_one_sided"], cr["p"]]
    from mavrl_deploy.benchmark.stats import holm

    assert [mc["p_holm"], mr["p_holm"], cr["p_holm"]] == pytest.approx(holm(family))
    lines = report.figure_lines(summary, "kinematic")
    assert any(line.startswith("kinematic_p_model_gt_current_only=") for line in lines)
    assert any(line.startswith("kinematic_p_holm_model_gt_reactive=") for line in lines)
    assert any(line.startswith("kinematic_p_holm_current_only_vs_reactive=") for line in lines)
    md = "\n".join(report.markdown_tables(summary, "kinematic"))
    assert "p(>)=" in md and "Holm" in md


def test_a_full_mode_trial_flies_on_through_a_brake_and_ends_in_a_landing_failsafe():
    """The proximity guard brakes and the supervisor resumes: a brake is flying, not the trial's end; a landing,
    hover or release is (the outcome names it)."""
    from mavrl_deploy.benchmark.runners import phase_end
    from mavrl_deploy.records import Phase

    for phase in (Phase.PREFLIGHT, Phase.ARM, Phase.TAKEOFF, Phase.AVOID, Phase.BRAKE):
        assert phase_end(phase) is None, phase
    assert phase_end(Phase.LAND) == "failsafe:land" and phase_end(Phase.RELEASED) == "failsafe:released"
    assert phase_end(Phase.HOVER) == "failsafe:hover"
