"""What `mavrl finetune` is configured by, and the error it raises for bad input."""

from __future__ import annotations

from dataclasses import dataclass

TORCH_FILES = ("vae.pt", "memory.pt", "policy.pt", "config.json")
FORMAT = "mavrl-finetune-v1"


class FinetuneError(ValueError):
    """Bad input to the fine-tuning (a log, the model folder, the output folder): the message names it."""


@dataclass(frozen=True)
class FinetuneConfig:
    """Budgets and hyper-parameters of `mavrl finetune` (defaults: ~5 minutes of logs in a few CPU minutes)."""

    held_out_fraction: float = 0.2   # of the flights (by flight, never by frame), at least one
    min_steps_per_log: int = 30      # usable policy ticks below which a log is rejected (3 x T = 3 s at 10 Hz)
    min_train_steps: int = 100       # policy ticks over all training flights below which nothing is trained
    gap_s: float = 0.35              # a pause in the policy ticks longer than this starts a new sequence
    align_tol_s: float = 0.05        # raw /depth frame to policy tick: at most this far apart (half a policy step)
    # stage 1: VAE (paper Eq. 1)
    vae_learning_rate: float = 1e-4  # a tenth of training's: the start is already a trained VAE
    vae_batch_size: int = 32
    vae_beta: float = 1.0
    vae_flip_prob: float = 0.5
    vae_eval_every_batches: int = 40
    vae_patience: int = 4
    vae_max_batches: int = 1200
    vae_max_minutes: float = 6.0
    vae_val_images: int = 400        # evenly spaced held-out images for the early-stopping loss
    autocast_bf16: bool = True       # VAE forward/backward convolutions in bf16 (train_vae does the same)
    # stage 2: memory LSTM (paper Eq. 2) with the new encoder frozen
    memory_learning_rate: float = 3e-4
    memory_batch_seqs: int = 4       # whole flights per batch
    memory_targets_per_seq: int = 16
    memory_eval_every_batches: int = 25
    memory_patience: int = 4
    memory_max_batches: int = 600
    memory_max_minutes: float = 4.0
    eval_max_targets: int = 1000     # Table II targets over the held-out flights (evenly spaced)
    seed: int = 0
    # One torch thread, as the training stages default to: on a loaded 2-core machine two threads made a VAE batch
    # ~10x slower (their barriers wait on descheduled threads); 0 = torch's default.
    torch_threads: int = 1

    def __post_init__(self) -> None:
        checks = {"held_out_fraction": 0.0 < self.held_out_fraction < 1.0, "min_steps_per_log": self.min_steps_per_log >= 2,
                  "min_train_steps": self.min_train_steps >= 1, "gap_s": self.gap_s > 0, "align_tol_s": self.align_tol_s >= 0,
                  "vae_batch_size": self.vae_batch_size >= 1, "vae_eval_every_batches": self.vae_eval_every_batches >= 1,
                  "memory_batch_seqs": self.memory_batch_seqs >= 1, "memory_targets_per_seq": self.memory_targets_per_seq >= 1,
                  "memory_eval_every_batches": self.memory_eval_every_batches >= 1,
                  "eval_max_targets": self.eval_max_targets >= 1,
                  "vae_max_batches": self.vae_max_batches >= 0, "memory_max_batches": self.memory_max_batches >= 0,
                  "torch_threads": self.torch_threads >= 0}
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise FinetuneError(f"FinetuneConfig: {bad[0]} = {getattr(self, bad[0])!r} is out of range")


TINY_CONFIG = FinetuneConfig(min_steps_per_log=12, min_train_steps=12, vae_batch_size=4, vae_eval_every_batches=2,
                             vae_patience=2, vae_max_batches=4, vae_val_images=16, memory_batch_seqs=2,
                             memory_targets_per_seq=4, memory_eval_every_batches=2, memory_patience=2,
                             memory_max_batches=4, eval_max_targets=24)
