"""Typed, frozen training configuration (every stage's budget and hyper-parameters), with the tiny and default presets."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class PPOConfig:
    """One PPO stage (stage 1: obstacle-free maps; stage 5: the curriculum). The reference's PPO settings."""

    total_steps: int = 8_000_000  # env steps of this stage (the reference trained ~8 M)
    n_envs: int = 40  # drones simulated together (one batched render + encoder call per step)
    n_steps: int = 100  # per env per iteration: n_envs x n_steps = 4,000 steps per iteration (reference)
    batch_size: int = 500  # minibatch: 8 per epoch, 80 gradient steps per iteration
    n_epochs: int = 10
    learning_rate: float = 1e-4  # decays linearly to 0 at total_steps
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    vf_coef: float = 0.2
    max_grad_norm: float = 0.5
    ent_coef: float = 0.0
    warmup_iters: int = 50  # stage 5: iterations at the warm-up radius before the dense curriculum
    warmup_radius_m: tuple[float, float] = (10.0, 12.0)  # paper: warm-up at Poisson radius ~12 m
    radius_m: tuple[float, float] = (3.0, 5.4)  # paper: then r = 3.0 + 2.4 u
    checkpoint_every_s: float = 300.0  # wall-clock period of the resumable checkpoint
    obstacle_free: bool = False  # stage 1
    v_max_m_s: float = 3.0  # Eq. 5's lambda_v applies above this horizontal speed (EnvConfig.v_max_m_s)
    warm_start: str = "none"  # stage 5: "none" (a fresh actor, the paper) or "imitation" (stage 5a's actor)
    critic_warmup_iters: int = 0  # with a warm-started actor: iterations that train only the critic
    log_std_init: float = -0.5  # exploration noise at the start (a warm-started actor needs less)


@dataclass(frozen=True)
class CollectConfig:
    """Stage 2: depth sequences flown by the stage-1 policy (stochastic), on maps of every density."""

    n_files: int = 8  # one file per chunk: n_envs sequences of seq_len steps
    n_envs: int = 10
    seq_len: int = 500  # the reference's 500-step sequences
    radius_m: tuple[float, float] = (3.0, 12.0)
    deterministic: bool = False


@dataclass(frozen=True)
class VAEConfig:
    """Stage 3: the VAE (paper Eq. 1, beta 1, Adam), early stopping on a held-out split, horizontal flips."""

    batch_size: int = 32
    learning_rate: float = 1e-3
    beta: float = 1.0
    val_fraction: float = 0.1  # of the data files, held out
    eval_every_batches: int = 250  # one validation + resumable checkpoint per this many batches
    patience: int = 4  # validations without improvement before stopping
    max_batches: int = 4000
    max_minutes: float = 20.0
    flip_prob: float = 0.5
    autocast_bf16: bool = True  # forward + backward convolutions in bf16 (AMX CPUs: ~1.8x), weights and loss fp32


@dataclass(frozen=True)
class MemoryConfig:
    """Stage 4: the LSTM with the VAE frozen (paper Eq. 2), Table II errors on the held-out split."""

    recon_terms: tuple[bool, bool, bool] = (True, True, False)  # past, current, future (the paper's best: I_t & I_t-T)
    horizon_steps: int = 10  # T
    state_dim: int = 7
    batch_seqs: int = 8  # sequences per batch (each its full length, LSTM reset at episode starts)
    targets_per_seq: int = 8  # time steps per sequence whose images enter the loss (unbiased subsample of Eq. 2)
    learning_rate: float = 1e-3
    val_fraction: float = 0.1
    eval_every_batches: int = 100
    patience: int = 4
    max_batches: int = 1500
    max_minutes: float = 10.0


@dataclass(frozen=True)
class ImitationConfig:
    """Stage 5a (our recipe, learning.imitation): DAgger from the privileged expert before PPO."""

    def __post_init__(self) -> None:
        if not (0.0 < self.expert_v_min_m_s <= self.expert_v_max_m_s <= 10.0):
            raise ValueError(f"imitation: expert speed {self.expert_v_min_m_s}-{self.expert_v_max_m_s} m/s; expected "
                             "0 < min <= max <= 10")
        if not (0 <= self.dense_rounds <= self.rounds) or not (0.5 <= self.dense_radius_m[0] <= self.dense_radius_m[1]):
            raise ValueError(f"imitation: dense_rounds {self.dense_rounds} within 0..rounds {self.rounds} and "
                             f"0.5 <= dense_radius_m {self.dense_radius_m} ascending expected")
        if self.rounds < 1 or self.steps_per_round < self.n_envs or self.max_samples < 1:
            raise ValueError(f"imitation: rounds {self.rounds} >= 1, steps_per_round {self.steps_per_round} >= n_envs "
                             f"{self.n_envs} and max_samples {self.max_samples} >= 1 expected")

    rounds: int = 30
    steps_per_round: int = 40_000  # env steps collected per round (all envs together)
    n_envs: int = 40
    steps_per_map: int = 100  # per env: a new map every 4,000 steps, as PPO's iterations
    beta_decay_rounds: int = 5  # the expert's share of episodes falls from 1 (round 0) to 0 at this round
    radius_m: tuple[float, float] = (2.0, 6.0)  # Poisson radius U(lo, hi): down to the benchmark's densest 2.1 m
    dense_rounds: int = 10  # the last this many rounds draw their maps from dense_radius_m (a density curriculum)
    dense_radius_m: tuple[float, float] = (2.0, 4.0)
    free_map_share: float = 0.05  # maps without obstacles
    expert_v_min_m_s: float = 1.5  # the expert's speed in the tightest clutter ...
    expert_v_max_m_s: float = 5.0  # ... and in the open; equal values make the fixed-speed baseline (paper §V-B)
    epochs: int = 4
    batch_size: int = 1024
    learning_rate: float = 1e-3
    max_samples: int = 1_000_000
    action_weights: tuple[float, float, float, float] = (1.0, 1.0, 0.5, 1.0)


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation over seeded maps the training never saw (map seeds from 10^6 up)."""

    episodes_per_group: int = 100
    maps_per_group: int = 10
    n_envs: int = 20
    groups: tuple[tuple[str, float, float], ...] = (("sparse", 10.0, 12.0), ("dense", 3.0, 5.4))
    seed: int = 1_000_000
    max_episode_s: float = 100.0  # the training timeout


@dataclass(frozen=True)
class TrainConfig:
    """The whole pipeline."""

    seed: int = 0
    torch_threads: int = 1  # on this shared 2-core machine 1 thread beats 2 (oversubscription stalls the latter)
    encoder_precision: str = "bf16"  # the frozen encoder in the training env: "fp32" or "bf16" (FrozenEncoder)
    env_lanes: int = 2  # threads that each render + encode a share of the batch (MavrlVecEnv): one per core
    recipe: str = "paper"  # "paper": stages 1-5 as published; "imitation": stage 5a (DAgger) warm-starts stage 5
    ppo_free: PPOConfig = field(default_factory=lambda: PPOConfig(total_steps=200_000, obstacle_free=True, warmup_iters=0))
    collect: CollectConfig = field(default_factory=CollectConfig)
    vae: VAEConfig = field(default_factory=VAEConfig)
    memory: MemoryConfig = field(default_factory=MemoryConfig)
    imitation: ImitationConfig = field(default_factory=ImitationConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    evaluate: EvalConfig = field(default_factory=EvalConfig)

    def __post_init__(self) -> None:
        if self.recipe not in RECIPES:
            raise ValueError(f"training config: recipe {self.recipe!r}; expected one of {RECIPES}")
        if self.ppo.warm_start not in ("none", "imitation"):
            raise ValueError(f"training config: ppo.warm_start {self.ppo.warm_start!r}; expected 'none' or 'imitation'")


RECIPES = ("paper", "imitation")


def imitation_config(seed: int = 0) -> TrainConfig:
    """Our recipe: the paper's stages 1-4, DAgger from the privileged expert (stage 5a), then PPO from that actor
    over maps as dense as the benchmark's densest (r 2.0-6.0 m), with room for speed (lambda_v above 5 m/s)."""
    ppo = PPOConfig(warm_start="imitation", warmup_iters=0, radius_m=(2.0, 6.0), v_max_m_s=5.0, critic_warmup_iters=10,
                    log_std_init=-1.2)
    return TrainConfig(seed=seed, recipe="imitation", ppo=ppo)


def tiny_config(seed: int = 0) -> TrainConfig:
    """A few hundred steps per stage: the CI end-to-end run."""
    ppo_small = {"n_envs": 4, "n_steps": 25, "batch_size": 50, "n_epochs": 2, "checkpoint_every_s": 0.0}
    return TrainConfig(
        seed=seed,
        ppo_free=PPOConfig(total_steps=200, obstacle_free=True, warmup_iters=0, **ppo_small),
        collect=CollectConfig(n_files=2, n_envs=2, seq_len=30),
        vae=VAEConfig(batch_size=8, eval_every_batches=2, max_batches=4, patience=2, max_minutes=5.0, val_fraction=0.5),
        memory=MemoryConfig(batch_seqs=2, targets_per_seq=4, eval_every_batches=2, max_batches=4, max_minutes=5.0,
                            val_fraction=0.5),
        ppo=PPOConfig(total_steps=200, warmup_iters=1, **ppo_small),
        evaluate=EvalConfig(episodes_per_group=2, maps_per_group=1, n_envs=2, max_episode_s=3.0),
    )


def tiny_imitation_config(seed: int = 0) -> TrainConfig:
    """tiny_config with our recipe: two short DAgger rounds, then PPO from their actor."""
    base = tiny_config(seed)
    return dataclasses.replace(
        base, recipe="imitation",
        imitation=ImitationConfig(rounds=2, steps_per_round=80, n_envs=4, steps_per_map=10, beta_decay_rounds=1,
                                  epochs=2, batch_size=32, dense_rounds=1),
        ppo=dataclasses.replace(base.ppo, warm_start="imitation", critic_warmup_iters=1, log_std_init=-1.2))


# `default` is the recipe the shipped model was trained with (ours); `paper` stays the published one.
PRESETS = {"default": imitation_config, "paper": TrainConfig, "imitation": imitation_config, "tiny": tiny_config,
           "tiny-imitation": tiny_imitation_config}


def to_dict(cfg: Any) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


_SECTIONS = {"ppo_free": PPOConfig, "ppo": PPOConfig, "collect": CollectConfig, "vae": VAEConfig, "memory": MemoryConfig,
             "imitation": ImitationConfig, "evaluate": EvalConfig}


def _from(cls: type, data: dict[str, Any]) -> Any:
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(names)
    if unknown:
        raise ValueError(f"training config: unknown keys {sorted(unknown)} for {cls.__name__}; expected {sorted(names)}")
    kwargs: dict[str, Any] = {}
    for k, v in data.items():
        sub = _SECTIONS.get(k) if cls is TrainConfig else None
        if sub is not None:
            kwargs[k] = _from(sub, v)
        elif isinstance(v, list):
            kwargs[k] = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        else:
            kwargs[k] = v
    return cls(**kwargs)


def from_dict(data: dict[str, Any]) -> TrainConfig:
    """Inverse of to_dict (the run directory's train_config.json)."""
    return _from(TrainConfig, data)


def replace(cfg: Any, **changes: Any) -> Any:
    return dataclasses.replace(cfg, **changes)
