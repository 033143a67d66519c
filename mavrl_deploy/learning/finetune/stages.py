"""The two fine-tuning stages (VAE, then LSTM with the encoder frozen), resumable (learning/resumable.py)."""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mavrl_deploy.learning.finetune.config import FinetuneConfig, FinetuneError
from mavrl_deploy.learning.finetune.packing import Packed, encode_images, image_batch, padded_batch, target_mask
from mavrl_deploy.learning.finetune.table2 import eval_targets, table2, vae_heldout_loss
from mavrl_deploy.learning.memory import MemoryLSTM
from mavrl_deploy.learning.recon_errors import TERM_NAMES
from mavrl_deploy.learning.resumable import budget_stop, load_train_state, save_train_state, save_weights
from mavrl_deploy.learning.runio import append_csv, plot_curves, read_json, write_json
from mavrl_deploy.learning.train_memory import recon_loss, run_lstm
from mavrl_deploy.learning.vae import VAE, vae_loss


def finetune_vae(vae: VAE, train: Packed, val_images: np.ndarray, cfg: FinetuneConfig, stage_dir: Path,
                 log: Callable[[str], None] = print, progress: bool = False) -> dict[str, Any]:
    """Stage 1 (paper Eq. 1) from `vae`'s weights; the best held-out weights end in `vae` and stage_dir/vae.pt."""
    from tqdm import tqdm

    stage_dir.mkdir(parents=True, exist_ok=True)
    best_path = stage_dir / "vae.pt"
    if (stage_dir / "DONE").is_file():
        vae.load_state_dict(torch.load(best_path, map_location="cpu", weights_only=True))
        return read_json(stage_dir / "DONE")
    opt = torch.optim.Adam(vae.parameters(), lr=cfg.vae_learning_rate)
    rng = np.random.default_rng([cfg.seed, 1])
    st: dict[str, Any] = {"batches": 0, "bad": 0, "elapsed_s": 0.0}
    if (saved_st := load_train_state(stage_dir, vae, opt, rng)) is not None:
        st = saved_st
        log(f"finetune: VAE resumed at batch {st['batches']} (best held-out loss {st['best_val']:.1f})")
    else:
        ev = vae_heldout_loss(vae, val_images)
        st.update(best_val=ev["loss"], parent_val=ev["loss"], parent_mae_grey=ev["mae_grey"], best_mae_grey=ev["mae_grey"],
                  best_batch=0)
        save_weights(vae, best_path, fp32=True)
        save_train_state(stage_dir, vae, opt, st, rng)
        log(f"finetune: VAE parent held-out loss {ev['loss']:.1f} (|err| {ev['mae_grey']:.2f} grey)")
    t0, e0 = time.monotonic(), st["elapsed_s"]
    bar = tqdm(total=cfg.vae_max_batches, initial=st["batches"], desc="stage 1 VAE", unit="batch", disable=not progress,
               file=sys.stderr)
    run_loss: list[float] = []
    while not (stop := budget_stop(st, cfg.vae_max_batches, cfg.vae_max_minutes, cfg.vae_patience, e0 + time.monotonic() - t0)):
        vae.train()
        idx = rng.integers(0, len(train.images), cfg.vae_batch_size)
        x = image_batch(train.images, idx)
        flip = torch.from_numpy(rng.uniform(size=cfg.vae_batch_size) < cfg.vae_flip_prob)
        if flip.any():
            x[flip] = torch.flip(x[flip], dims=[3])   # as stage 3: a mirrored view is as plausible as the original
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.autocast_bf16):
            recon, mu, logvar = vae(x)
        loss = vae_loss(recon.float(), x, mu.float(), logvar.float(), cfg.vae_beta)[0]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        run_loss.append(float(loss.detach()))
        st["batches"] += 1
        bar.update(1)
        if st["batches"] % cfg.vae_eval_every_batches == 0:
            ev = vae_heldout_loss(vae, val_images)
            improved = ev["loss"] < st["best_val"]
            if improved:
                st.update(best_val=ev["loss"], best_mae_grey=ev["mae_grey"], best_batch=st["batches"], bad=0)
                save_weights(vae, best_path, fp32=True)
            else:
                st["bad"] += 1
            st["elapsed_s"] = e0 + time.monotonic() - t0
            save_train_state(stage_dir, vae, opt, st, rng)
            append_csv(stage_dir / "progress.csv", {"batches": st["batches"], "train_loss": float(np.mean(run_loss)),
                                                    "val_loss": ev["loss"], "val_mae_grey": ev["mae_grey"],
                                                    "elapsed_s": st["elapsed_s"]})
            plot_curves(stage_dir / "progress.csv", stage_dir / "curves.png", "batches",
                        ["train_loss", "val_loss", "val_mae_grey"], "fine-tune stage 1: VAE (paper Eq. 1)")
            bar.set_postfix(val=f"{ev['loss']:.0f}", err=f"{ev['mae_grey']:.2f}", best=st["best_batch"])
            run_loss = []
    bar.close()
    st["elapsed_s"] = e0 + time.monotonic() - t0
    vae.load_state_dict(torch.load(best_path, map_location="cpu", weights_only=True))
    summary = {"stop": stop, "batches": st["batches"], "best_batch": st["best_batch"], "parent_val_loss": st["parent_val"],
               "best_val_loss": st["best_val"], "parent_mae_grey": st["parent_mae_grey"], "best_mae_grey": st["best_mae_grey"],
               "elapsed_s": st["elapsed_s"]}
    write_json(stage_dir / "DONE", summary)
    log(f"finetune: VAE done ({stop}) after {st['batches']} batches; held-out loss {st['parent_val']:.1f} -> "
        f"{st['best_val']:.1f} (|err| {st['parent_mae_grey']:.2f} -> {st['best_mae_grey']:.2f} grey), best at batch "
        f"{st['best_batch']}")
    return summary


def finetune_memory(memory: MemoryLSTM, vae: VAE, train: Packed, val: Packed, cfg: FinetuneConfig, stage_dir: Path,
                    log: Callable[[str], None] = print, progress: bool = False) -> dict[str, Any]:
    """Stage 2 (paper Eq. 2) from `memory`'s weights, `vae` frozen; best held-out weights end in `memory`."""
    from tqdm import tqdm

    stage_dir.mkdir(parents=True, exist_ok=True)
    best_path = stage_dir / "memory.pt"
    if (stage_dir / "DONE").is_file():
        memory.load_state_dict(torch.load(best_path, map_location="cpu", weights_only=True))
        return read_json(stage_dir / "DONE")
    for prm in vae.parameters():
        prm.requires_grad_(False)
    vae.eval()
    terms, horizon = memory.recon_terms, memory.horizon_steps
    lat_path = stage_dir / "latents.npz"
    if lat_path.is_file():
        with np.load(lat_path) as d:
            lat_train, lat_val = d["train"], d["val"]
    else:
        lat_train, lat_val = encode_images(vae, train.images), encode_images(vae, val.images)
        np.savez(stage_dir / ".latents.tmp.npz", train=lat_train, val=lat_val)
        (stage_dir / ".latents.tmp.npz").replace(lat_path)
    valid = target_mask(train, terms, horizon)
    val_targets = eval_targets(val, terms, horizon, min(400, cfg.eval_max_targets))
    trainable = [i for i in range(train.n_flights) if valid[train.flight(i)].any()]
    if not trainable:
        raise FinetuneError(f"no training flight has a tick with its t-{horizon} image in the same sequence; the flights "
                            "are too short for the model's horizon T")
    opt = torch.optim.Adam(memory.parameters(), lr=cfg.memory_learning_rate)
    rng = np.random.default_rng([cfg.seed, 2])
    st: dict[str, Any] = {"batches": 0, "bad": 0, "elapsed_s": 0.0}
    if (saved_st := load_train_state(stage_dir, memory, opt, rng)) is not None:
        st = saved_st
        log(f"finetune: LSTM resumed at batch {st['batches']}")
    else:
        ev = table2(vae, memory, val, val_targets, lat_val)
        st.update(best_val=ev["loss"], parent_val=ev["loss"], best_batch=0)
        save_weights(memory, best_path, fp32=True)
        save_train_state(stage_dir, memory, opt, st, rng)
        log(f"finetune: LSTM (parent weights, new encoder) held-out Eq. 2 loss {ev['loss']:.5f}")
    t0, e0 = time.monotonic(), st["elapsed_s"]
    bar = tqdm(total=cfg.memory_max_batches, initial=st["batches"], desc="stage 2 LSTM", unit="batch",
               disable=not progress, file=sys.stderr)
    run_loss: list[float] = []
    while not (stop := budget_stop(st, cfg.memory_max_batches, cfg.memory_max_minutes, cfg.memory_patience,
                                    e0 + time.monotonic() - t0)):
        memory.train()
        flights = rng.choice(trainable, size=min(cfg.memory_batch_seqs, len(trainable)), replace=False)
        bi, ti = [], []
        for r, i in enumerate(flights):
            cand = np.flatnonzero(valid[train.flight(int(i))])
            pick = rng.choice(cand, size=min(cfg.memory_targets_per_seq, len(cand)), replace=False)
            bi += [r] * len(pick)
            ti += pick.tolist()
        bi_t, ti_t = torch.tensor(bi), torch.tensor(ti)
        z, x, starts = padded_batch(train, lat_train, flights)
        zt = run_lstm(memory, z, x, starts)
        rec_lat = memory.reconstruct_latents(zt[bi_t, ti_t])
        glob = train.offsets[flights[np.asarray(bi)]] + np.asarray(ti)
        loss = recon_loss(vae, rec_lat, terms, lambda i, g=glob: image_batch(train.images, g + (i - 1) * horizon))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(memory.parameters(), 1.0)
        opt.step()
        run_loss.append(float(loss.detach()))
        st["batches"] += 1
        bar.update(1)
        if st["batches"] % cfg.memory_eval_every_batches == 0:
            ev = table2(vae, memory, val, val_targets, lat_val)
            improved = ev["loss"] < st["best_val"]
            if improved:
                st.update(best_val=ev["loss"], best_batch=st["batches"], bad=0)
                save_weights(memory, best_path, fp32=True)
            else:
                st["bad"] += 1
            st["elapsed_s"] = e0 + time.monotonic() - t0
            save_train_state(stage_dir, memory, opt, st, rng)
            row = {"batches": st["batches"], "train_loss": float(np.mean(run_loss)), "val_loss": ev["loss"],
                   "elapsed_s": st["elapsed_s"]}
            row.update({f"val_err_{n}_grey": ev["table"].get(n, (math.nan, 0.0))[0] for n in TERM_NAMES})
            append_csv(stage_dir / "progress.csv", row)
            plot_curves(stage_dir / "progress.csv", stage_dir / "curves.png", "batches",
                        ["train_loss", "val_loss"] + [f"val_err_{n}_grey" for n in TERM_NAMES],
                        "fine-tune stage 2: memory LSTM (paper Eq. 2)")
            bar.set_postfix(val=f"{ev['loss']:.5f}", best=st["best_batch"])
            run_loss = []
    bar.close()
    st["elapsed_s"] = e0 + time.monotonic() - t0
    memory.load_state_dict(torch.load(best_path, map_location="cpu", weights_only=True))
    summary = {"stop": stop, "batches": st["batches"], "best_batch": st["best_batch"], "parent_val_loss": st["parent_val"],
               "best_val_loss": st["best_val"], "elapsed_s": st["elapsed_s"]}
    write_json(stage_dir / "DONE", summary)
    log(f"finetune: LSTM done ({stop}) after {st['batches']} batches; held-out Eq. 2 loss {st['parent_val']:.5f} -> "
        f"{st['best_val']:.5f}, best at batch {st['best_batch']}")
    return summary
