"""The privileged expert (cost-to-go field, carrot, action) and the DAgger stage that warm-starts PPO from it."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from mavrl_deploy.learning.actor_critic import DeterministicActor
from mavrl_deploy.learning.expert import Expert, ExpertConfig, carrot, cell_costs, clearance_grid, expert_action, goal_field
from mavrl_deploy.learning.imitation import beta_for_round, fit_actor, round_radius_m
from mavrl_deploy.learning.train_config import ImitationConfig, from_dict, imitation_config, to_dict
from sim_bridge.env import ARRIVED, RUNNING, EnvConfig, KinematicBatch, make_map_info
from sim_bridge.world.generator import generate_world
from sim_bridge.world.model import World


def wall_with_gap(gap_x_m: float = 8.0) -> World:
    """A wall across the map at y = 15 m from x = -20 to 20, with a 3 m gap centred at gap_x_m."""
    boxes = []
    for x0, x1 in ((-20.0, gap_x_m - 1.5), (gap_x_m + 1.5, 20.0)):
        cx, hx = 0.5 * (x0 + x1), 0.5 * (x1 - x0)
        boxes.append([cx, 15.0, 3.0, hx, 0.3, 3.0, 0.0])  # cx, cy, cz, hx, hy, hz, yaw
    return World(np.zeros((0, 4)), np.array(boxes), np.zeros((0, 6)), (-20.0, 20.0, -2.0, 42.0), 6.0,
                 np.array([0.0, 5.0, 2.5]), np.array([0.0, 25.0, 2.5]))


def test_the_field_routes_through_the_gap_and_the_carrot_never_cuts_the_wall():
    world = wall_with_gap(8.0)
    cfg = ExpertConfig()
    grid = clearance_grid(world, cfg)
    field = goal_field(grid, cell_costs(grid, cfg), world.goal_enu_m)
    start = np.array([0.0, 5.0, 2.5])
    # The straight line to the goal is blocked; the path to it is longer than the straight distance and finite.
    i, j = grid.cell_of(start[:2])
    assert np.isfinite(field.dist[j * grid.clearance_m.shape[1] + i])
    assert field.dist[j * grid.clearance_m.shape[1] + i] > 20.0 * 1.05
    # Near the wall the carrot leads towards the gap (+x), and the segment to it keeps its clearance.
    near = np.array([0.0, 13.0, 2.5])
    target, least, winding = carrot(field, near, cfg.lookahead_m, cfg.inflate_m)
    assert target[0] > near[0] + 0.5
    assert winding >= 1.0 and least > 0.0
    a = expert_action(field, near, np.zeros(3), math.pi / 2, cfg)
    assert a.shape == (4,) and np.all(np.abs(a) <= 1.0)
    assert a[3] < 0.0  # facing +y (north), the gap lies to the right (east): yaw clockwise


def test_the_expert_flies_a_batch_through_the_wall_gap_and_a_forest():
    cfg = EnvConfig()
    for world in (wall_with_gap(-6.0), generate_world(912_345, poisson_radius_m=3.5)):
        m = make_map_info(world, cfg, map_id=world.seed, trav_m=10.0)
        batch = KinematicBatch(6, m, cfg, seed=3, render_fn=lambda *a, **k: None)
        expert = Expert()
        outcome = np.full(batch.n, RUNNING)
        for _ in range(cfg.max_steps):
            res = batch.step(expert.act(batch))
            new = (outcome == RUNNING) & (res["outcome"] != RUNNING)
            outcome[new] = res["outcome"][new]
            if np.all(outcome != RUNNING):
                break
        assert np.sum(outcome == ARRIVED) >= 5, outcome


def test_expert_config_is_checked():
    with pytest.raises(ValueError, match="inflate_m"):
        ExpertConfig(inflate_m=2.0, soft_clearance_m=1.5)
    with pytest.raises(ValueError, match="v_min"):
        ExpertConfig(v_min_m_s=3.0, v_max_m_s=2.0)


def test_beta_is_cloning_first_then_decays_to_the_student():
    ic = ImitationConfig(rounds=8, beta_decay_rounds=4, dense_rounds=0)
    assert [beta_for_round(r, ic) for r in range(6)] == [1.0, 0.75, 0.5, 0.25, 0.0, 0.0]


@pytest.mark.slow
def test_fit_actor_learns_a_labelled_mapping():
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(4000, 263)).astype(np.float32)
    labels = np.tanh(obs[:, :4] * 0.8)  # a mapping the MLP can represent
    torch.manual_seed(0)
    actor = DeterministicActor()
    with torch.no_grad():
        before = float(((actor(torch.from_numpy(obs)) - torch.from_numpy(labels)) ** 2).mean())
    after = fit_actor(actor, obs, labels, ImitationConfig(epochs=6, batch_size=256), seed=0)
    assert after < 0.25 * before


def test_the_recipe_round_trips_through_the_run_config():
    cfg = imitation_config()
    back = from_dict(json.loads(json.dumps(to_dict(cfg))))
    assert back == cfg
    assert back.recipe == "imitation" and back.ppo.warm_start == "imitation"
    with pytest.raises(ValueError, match="recipe"):
        from_dict({**to_dict(cfg), "recipe": "magic"})
    from mavrl_deploy.learning.train_config import PRESETS

    # `mavrl train all` trains the shipped model's recipe; the paper's stays one flag away.
    assert PRESETS["default"]() == cfg and PRESETS["paper"]().recipe == "paper"


@pytest.mark.slow
def test_tiny_imitation_run_seeds_encoders_dagger_then_ppo_from_its_actor(tmp_path):
    """`mavrl train all --preset tiny-imitation --encoders-from CKPT`: stages 1-4 seeded, DAgger rounds, PPO whose
    actor starts as the student; a second call resumes and changes nothing."""
    from mavrl_deploy.cli import main
    from mavrl_deploy.learning.checkpoint import load_checkpoint, make_random_checkpoint

    src = make_random_checkpoint(tmp_path / "src", seed=4)
    run = tmp_path / "run"
    assert main(["train", "all", "--preset", "tiny-imitation", "--run-dir", str(run), "--encoders-from", str(src),
                 "--no-eval"]) == 0
    for d in ("stage1_ppo_free", "stage2_collect", "stage3_vae", "stage4_memory", "stage5a_imitation", "stage5_ppo"):
        assert (run / d / "DONE").is_file(), d
    vae_src, mem_src, _, _ = load_checkpoint(src)
    vae_run, mem_run, _, _ = load_checkpoint(run / "stage5_ppo" / "ckpt")
    for a, b in zip(list(vae_src.state_dict().values()) + list(mem_src.state_dict().values()),
                    list(vae_run.state_dict().values()) + list(mem_run.state_dict().values()), strict=True):
        assert torch.equal(a, b)
    rows = (run / "stage5a_imitation" / "progress.csv").read_text().splitlines()
    assert len(rows) == 1 + 2  # header + two rounds
    log = (run / "train.log").read_text()
    assert "actor warm-started" in log
    # Publishing the imitation checkpoint takes its own curves, not stage 5's (which describe another actor).
    from mavrl_deploy.learning.pipeline import publish

    dest = tmp_path / "model" / "torch"
    written = {p.name for p in publish(run, dest, src=run / "stage5a_imitation" / "ckpt", eval_dir=tmp_path / "none")}
    assert "curves_stage5a_imitation.png" in written and "curves_stage5_ppo.png" not in written
    assert "stage5a_imitation/ckpt" in (dest / "config.json").read_text()
    written = {p.name for p in publish(run, tmp_path / "model2" / "torch", eval_dir=tmp_path / "none")}
    assert "curves_stage5_ppo.png" in written
    # The encoders cannot be seeded into an existing run.
    assert main(["train", "all", "--preset", "tiny-imitation", "--run-dir", str(run), "--encoders-from", str(src),
                 "--resume", "--no-eval"]) == 1


def test_the_imitation_config_refuses_an_inverted_or_empty_budget():
    with pytest.raises(ValueError, match="expert speed"):
        ImitationConfig(expert_v_min_m_s=3.0, expert_v_max_m_s=2.0)
    with pytest.raises(ValueError, match="expert speed"):
        ImitationConfig(expert_v_min_m_s=0.0)
    with pytest.raises(ValueError, match="rounds"):
        ImitationConfig(rounds=0, dense_rounds=0)
    assert ImitationConfig(expert_v_min_m_s=2.5, expert_v_max_m_s=2.5).expert_v_max_m_s == 2.5  # fixed speed
    with pytest.raises(ValueError, match="dense_rounds"):
        ImitationConfig(rounds=5, dense_rounds=6)


def test_the_density_curriculum_takes_the_last_rounds_maps_from_the_dense_range():
    ic = ImitationConfig(rounds=30, dense_rounds=10, radius_m=(2.0, 6.0), dense_radius_m=(2.0, 4.0))
    assert [round_radius_m(r, ic) for r in (0, 19, 20, 29)] == [(2.0, 6.0), (2.0, 6.0), (2.0, 4.0), (2.0, 4.0)]
    assert {round_radius_m(r, ImitationConfig(rounds=3, dense_rounds=0)) for r in range(3)} == {(2.0, 6.0)}


@pytest.mark.slow
def test_imitation_rounds_extend_a_finished_stage_and_expert_speed_is_saved(tmp_path):
    """`mavrl train imitation --resume --imitation-rounds 3` on a finished 2-round stage flies one more round (the
    saved rounds kept), and `--expert-speed` reaches the run's config (the fixed-speed baseline's recipe)."""
    from mavrl_deploy.cli import main
    from mavrl_deploy.learning.checkpoint import make_random_checkpoint

    src = make_random_checkpoint(tmp_path / "src", seed=5)
    run = tmp_path / "run"
    assert main(["train", "imitation", "--preset", "tiny-imitation", "--run-dir", str(run), "--encoders-from", str(src),
                 "--expert-speed", "2.0", "2.0"]) == 0
    stage = run / "stage5a_imitation"
    assert (stage / "DONE").is_file()
    first = (stage / "samples_01.npz").read_bytes()
    cfg = json.loads((run / "train_config.json").read_text())["imitation"]
    assert cfg["expert_v_min_m_s"] == cfg["expert_v_max_m_s"] == 2.0
    assert main(["train", "imitation", "--run-dir", str(run), "--resume", "--imitation-rounds", "3",
                 "--dense-rounds", "1"]) == 0
    assert json.loads((run / "train_config.json").read_text())["imitation"]["dense_rounds"] == 1
    rows = (stage / "progress.csv").read_text().splitlines()
    assert len(rows) == 1 + 3 and rows[-1].startswith("2,")
    assert (stage / "samples_01.npz").read_bytes() == first and (stage / "DONE").is_file()
    assert json.loads((stage / "state.json").read_text())["rounds_done"] == 3
    assert main(["train", "imitation", "--run-dir", str(run), "--resume", "--expert-speed", "3.0", "2.0"]) == 1
