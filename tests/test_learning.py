"""The networks' shapes and contracts, checkpoint round trips, and a tiny-budget end-to-end run of every training stage."""

import json

import numpy as np
import pytest
import torch

from mavrl_deploy.learning.actor_critic import ACT_MAX, OBS_DIM, DeterministicActor
from mavrl_deploy.learning.checkpoint import CheckpointError, load_checkpoint, make_random_checkpoint, save_checkpoint
from mavrl_deploy.learning.memory import MemoryLSTM
from mavrl_deploy.learning.vae import VAE, vae_loss


def test_vae_shapes_range_and_loss():
    torch.manual_seed(0)
    vae = VAE().eval()
    img = torch.rand(3, 1, 256, 256)
    mu, logvar = vae.encode(img)
    assert mu.shape == (3, 64) and logvar.shape == (3, 64)
    recon = vae.decode(mu)
    assert recon.shape == (3, 1, 256, 256)
    assert float(recon.min()) >= 0.0 and float(recon.max()) <= 1.0
    # Six k4 s2 convs without padding: 256 -> 2x2x256.
    assert vae.encoder(img).shape == (3, 256, 2, 2)
    total, rec, kl = vae_loss(recon, img, mu, logvar)
    assert float(total) == pytest.approx(float(rec) + float(kl), rel=1e-6)
    # KL of a standard normal posterior is zero; of a shifted one, 1/2 mu^2 summed.
    zero = torch.zeros(2, 64)
    assert float(vae_loss(img[:2], img[:2], zero, zero)[0]) == pytest.approx(0.0, abs=1e-6)
    assert float(vae_loss(img[:2], img[:2], torch.ones(2, 64), zero)[2]) == pytest.approx(32.0)
    with pytest.raises(ValueError, match=r"\(B, 1, 256, 256\)"):
        vae.encode(torch.rand(1, 1, 128, 128))


def test_memory_step_matches_forward_and_state_dim_zero():
    torch.manual_seed(1)
    mem = MemoryLSTM().eval()
    z = torch.randn(2, 5, 64)
    x = torch.randn(2, 5, 7)
    out, (h, c) = mem(z, x)
    assert out.shape == (2, 5, 256) and h.shape == (1, 2, 256) and c.shape == (1, 2, 256)
    h1, c1 = mem.initial_state(2)
    for t in range(5):
        zt, h1, c1 = mem.step(z[:, t], x[:, t], h1, c1)
        torch.testing.assert_close(zt, out[:, t], rtol=1e-5, atol=1e-6)
    assert mem.reconstruct_latents(out).shape == (2, 5, 3, 64)
    assert mem.recon_head.in_features == 256 and mem.recon_head.out_features == 192
    blind = MemoryLSTM(state_dim=0)
    assert blind(z)[0].shape == (2, 5, 256)
    with pytest.raises(ValueError, match="7 features"):
        mem.step(z[:, 0], None, h1, c1)


def test_checkpoint_round_trip_and_errors(tmp_path):
    make_random_checkpoint(tmp_path / "a", seed=4)
    vae, mem, actor, cfg = load_checkpoint(tmp_path / "a")
    assert cfg["act_max"] == list(ACT_MAX) and cfg["policy_period_s"] == 0.1
    assert cfg["recon_terms"] == {"past": True, "current": True, "future": False}
    assert cfg["x_t"]["version"] and cfg["depth_preprocessing"]["size_px"] == 256
    from mavrl_deploy.depth import DEFAULT_SPEC, DepthPreprocessSpec

    assert DepthPreprocessSpec.from_dict(cfg["depth_preprocessing"]) == DEFAULT_SPEC  # the record export reads back
    obs = torch.randn(4, OBS_DIM)
    act = actor(obs)
    assert act.shape == (4, 4) and float(act.abs().max()) <= 1.0
    # Same seed, same weights; another seed, other weights.
    make_random_checkpoint(tmp_path / "b", seed=4)
    make_random_checkpoint(tmp_path / "c", seed=5)
    _, _, actor_b, _ = load_checkpoint(tmp_path / "b")
    _, _, actor_c, _ = load_checkpoint(tmp_path / "c")
    torch.testing.assert_close(actor_b(obs), act)
    assert not torch.allclose(actor_c(obs), act)
    # Resave through save_checkpoint with a training table.
    save_checkpoint(tmp_path / "d", vae, mem, actor, {"training": {"stage": "test"}})
    assert json.loads((tmp_path / "d" / "config.json").read_text())["training"] == {"stage": "test"}
    (tmp_path / "d" / "memory.pt").unlink()
    with pytest.raises(CheckpointError, match="memory.pt"):
        load_checkpoint(tmp_path / "d")
    with pytest.raises(CheckpointError, match="config.json"):
        load_checkpoint(tmp_path / "nothing")


def test_frozen_encoder_state_reset_and_bf16_agree():
    from mavrl_deploy.learning.encoder import FrozenEncoder

    torch.manual_seed(3)
    vae, mem = VAE(), MemoryLSTM()
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (3, 256, 256), dtype=np.uint8)
    x = rng.normal(size=(3, 7)).astype(np.float32)
    enc = FrozenEncoder(vae, mem, 3)
    z1 = enc(images, x)
    z2 = enc(images, x)  # the LSTM state carries: same input, another output
    assert z1.shape == (3, 256) and not np.allclose(z1, z2)
    enc.reset([1])
    z3 = enc(images[1:2], x[1:2], idx=np.array([1]))
    np.testing.assert_allclose(z3[0], z1[1], rtol=1e-5, atol=1e-6)  # env 1 restarted from a zero state
    with torch.no_grad():
        mu_ref = vae.encode(torch.from_numpy(images).unsqueeze(1).float() / 255.0)[0].numpy()
    mu_bf16 = FrozenEncoder(vae, mem, 3, precision="bf16").encode_images(images).numpy()
    assert np.abs(mu_bf16 - mu_ref).max() <= 0.05 * np.abs(mu_ref).max()
    with pytest.raises(ValueError, match="precision"):
        FrozenEncoder(vae, mem, 3, precision="fp16")


def test_sb3_policy_tanh_mean_and_deterministic_actor_agree():
    from gymnasium import spaces

    from mavrl_deploy.learning.actor_critic import MavrlActorCriticPolicy

    obs_space = spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
    act_space = spaces.Box(-1.0, 1.0, (4,), np.float32)
    policy = MavrlActorCriticPolicy(obs_space, act_space, lambda _: 1e-4)
    assert [m.out_features for m in policy.mlp_extractor.value_net if isinstance(m, torch.nn.Linear)] == [512, 512]
    assert float(policy.log_std.detach().mean()) == pytest.approx(-0.5)
    obs = torch.randn(6, OBS_DIM) * 3.0
    with torch.no_grad():
        det, _, _ = policy(obs, deterministic=True)
        actor = DeterministicActor.from_policy(policy)
        torch.testing.assert_close(actor(obs), det)
        torch.testing.assert_close(policy.actor_mean(obs), det)
    assert float(det.abs().max()) <= 1.0


def test_published_from_names_the_run_never_a_machine_path(tmp_path):
    from mavrl_deploy.learning.pipeline import published_from

    run = tmp_path / "runs" / "default"
    assert published_from(run, run / "stage5_ppo" / "ckpt") == "default/stage5_ppo/ckpt"
    assert published_from(run, run / "snapshot_1014800") == "default/snapshot_1014800"
    assert published_from(run, tmp_path / "elsewhere" / "ckpt_1298800") == "ckpt_1298800"


@pytest.mark.slow
def test_tiny_pipeline_end_to_end_resume_and_publish(tmp_path, capsys):
    """Every stage at a tiny budget through the CLI (real worlds, camera, depth preprocessing, SB3 PPO)."""
    from mavrl_deploy.cli import main
    from mavrl_deploy.learning.runio import read_csv

    run = tmp_path / "run"
    assert main(["train", "all", "--preset", "tiny", "--run-dir", str(run)]) == 0
    out = capsys.readouterr().out
    for stage in ("stage1_ppo_free", "stage2_collect", "stage3_vae", "stage4_memory", "stage5_ppo"):
        assert (run / stage / "DONE").is_file(), stage
    # Stage 2: 500-step-style sequence files with images, x_t and episode starts.
    with np.load(run / "stage2_collect" / "seq_00000.npz") as d:
        assert d["images"].shape == (2, 30, 256, 256) and d["images"].dtype == np.uint8
        assert d["x_t"].shape == (2, 30, 7) and d["starts"][:, 0].all()
        assert 0 < d["images"].mean() < 255  # real depth: ground and obstacles, not a blank frame
    # Stage 4 prints the Table II figures (grey levels) for the trained terms (I_t-T and I_t).
    assert "lstm_err_past_grey=" in out and "lstm_err_current_grey=" in out and "lstm_err_future_grey=" not in out
    assert "not trained" in (run / "stage4_memory" / "table2.md").read_text()
    # Stage 5: a loadable fp32 checkpoint whose VAE is the stage-3 one, and per-iteration curves.
    vae, mem, actor, cfg = load_checkpoint(run / "stage5_ppo" / "ckpt")
    trained_vae = torch.load(run / "stage3_vae" / "vae.pt", weights_only=True)
    torch.testing.assert_close(vae.state_dict()["fc_mu.weight"], trained_vae["fc_mu.weight"])
    assert cfg["training"]["stage"] == "ppo" and cfg["training"]["num_timesteps"] == 200
    rows = read_csv(run / "stage5_ppo" / "progress.csv")
    assert [r["timesteps"] for r in rows] == [100.0, 200.0] and (run / "stage5_ppo" / "curves.png").stat().st_size > 0
    # The evaluation's headline lines and files.
    for key in ("success_sparse=", "success_dense=", "speed_sparse_m_s=", "speed_dense_m_s="):
        assert key in out
    ev = json.loads((run / "eval" / "eval.json").read_text())
    assert set(ev["groups"]) == {"sparse", "dense"} and ev["groups"]["dense"]["episodes"] == 2
    # The table names the checkpoint as RUN/STAGE/ckpt, never the machine's absolute path.
    assert ev["checkpoint"] == "run/stage5_ppo/ckpt"
    assert (run / "eval" / "eval.md").read_text().startswith("Evaluation of run/stage5_ppo/ckpt (200 PPO steps)")
    # An existing run is refused without --resume; with it, stage 5 extends to the new budget.
    assert main(["train", "ppo", "--run-dir", str(run)]) == 1
    assert "--resume" in capsys.readouterr().err
    assert main(["train", "ppo", "--run-dir", str(run), "--resume", "--ppo-steps", "300"]) == 0
    assert load_checkpoint(run / "stage5_ppo" / "ckpt")[3]["training"]["num_timesteps"] == 300
    # Publish copies the fp32 weights (what export reads) and refuses nothing here.
    dest = tmp_path / "models" / "default" / "torch"
    assert main(["train", "publish", "--run-dir", str(run), "--dest", str(dest)]) == 0
    assert {p.name for p in dest.iterdir()} == {"vae.pt", "memory.pt", "policy.pt", "config.json"}
    assert load_checkpoint(dest)[3]["training"]["published_from"] == "run/stage5_ppo/ckpt"
    (dest.parent / "manifest.json").write_text("{}")  # an exported model folder: publish refuses to break it
    assert main(["train", "publish", "--run-dir", str(run), "--dest", str(dest)]) == 1
    assert "manifest.json" in capsys.readouterr().err
    _, _, actor2, _ = load_checkpoint(dest)
    obs = torch.randn(2, OBS_DIM)
    torch.testing.assert_close(actor2(obs), load_checkpoint(run / "stage5_ppo" / "ckpt")[2](obs))
