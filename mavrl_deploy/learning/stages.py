"""Where the training stages keep what they made, and how a later stage loads it.

Stages 2-5 read the networks of the stages before them from the run directory: the random frozen VAE
and LSTM of stage 1 (seeded, so stage 2 sees the same ones), the VAE of stage 3, the LSTM of stage 4.
The RL stages (1, 5, 5a and the collection of stage 2) fly in the same VecEnv (`make_vec_env`).
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from mavrl_deploy.learning.encoder import FrozenEncoder
from mavrl_deploy.learning.memory import MemoryLSTM
from mavrl_deploy.learning.train_config import TrainConfig
from mavrl_deploy.learning.vae import VAE
from sim_bridge.env import EnvConfig, KinematicBatch, MapInfo, MavrlVecEnv

VAE_DIR = "stage3_vae"
MEMORY_DIR = "stage4_memory"
PPO_DIRS = {"ppo_free": "stage1_ppo_free", "ppo": "stage5_ppo"}


def load_trained_vae(run_dir: Path) -> VAE:
    path = run_dir / VAE_DIR / "vae.pt"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing; run stage 3 (`mavrl train vae`) first")
    vae = VAE()
    vae.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
    return vae.eval()


def load_trained_memory(run_dir: Path) -> MemoryLSTM:
    path = run_dir / MEMORY_DIR / "memory.pt"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing; run stage 4 (`mavrl train memory`) first")
    cfg_path = run_dir / MEMORY_DIR / "memory_config.json"
    mc = json.loads(cfg_path.read_text())
    mem = MemoryLSTM(state_dim=mc["state_dim"], recon_terms=tuple(mc["recon_terms"]), horizon_steps=mc["horizon_steps"])
    mem.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
    return mem.eval()


def stage_modules(run_dir: Path, stage: str, cfg: TrainConfig) -> tuple[VAE, MemoryLSTM]:
    """The frozen VAE and LSTM a PPO stage ("ppo_free": seeded random ones; "ppo": the trained ones) flies with."""
    mc = cfg.memory
    if stage == "ppo_free":
        # Random frozen VAE and LSTM (paper stage 1), seeded so collection (stage 2) sees the same ones.
        gen = torch.random.get_rng_state()
        torch.manual_seed(cfg.seed + 17)
        vae = VAE()
        memory = MemoryLSTM(state_dim=mc.state_dim, recon_terms=mc.recon_terms, horizon_steps=mc.horizon_steps)
        torch.random.set_rng_state(gen)
        return vae, memory
    return load_trained_vae(run_dir), load_trained_memory(run_dir)


def make_vec_env(vae: VAE, memory: MemoryLSTM, first_map: MapInfo, n_envs: int, seed: int,
                 env_cfg: EnvConfig | None = None, precision: str = "fp32", lanes: int = 1) -> MavrlVecEnv:
    """The training VecEnv: KinematicBatch (numpy) + FrozenEncoder (torch), observation [z_t, x_t]."""
    batch = KinematicBatch(n_envs, first_map, env_cfg or EnvConfig(), seed=seed)
    return MavrlVecEnv(batch, FrozenEncoder(vae, memory, n_envs, precision=precision), lanes=lanes)
