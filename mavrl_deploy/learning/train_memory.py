"""Stage 4: train the memory LSTM with the VAE frozen (paper Eq. 2) and print its Table II reconstruction errors.

The frozen encoder's mu of every collected image is computed once (latents.npy). A batch is `batch_seqs`
whole sequences; the LSTM runs over each with its state zeroed at every episode start, and
`targets_per_seq` time steps per sequence, drawn among those whose t-T / t+T (for the enabled terms) lie
in the same episode, enter the loss: sum over enabled terms of MSE(I_t+iT, decoder(head(z_t))_i), the
decoder frozen. Resumable and early-stopped on the held-out files like stage 3.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from mavrl_deploy.learning.collect import load_sequences, sequence_files
from mavrl_deploy.learning.memory import MemoryLSTM
from mavrl_deploy.learning.recon_errors import TERM_NAMES, reconstruction_errors
from mavrl_deploy.learning.resumable import budget_stop, load_train_state, save_train_state, save_weights, state_path
from mavrl_deploy.learning.runio import LOG, append_csv, mark_done, plot_curves, write_json
from mavrl_deploy.learning.stages import MEMORY_DIR, VAE_DIR, load_trained_memory, load_trained_vae
from mavrl_deploy.learning.train_config import MemoryConfig, TrainConfig
from mavrl_deploy.learning.train_vae import split_files
from mavrl_deploy.learning.vae import VAE

# The frozen decoder's forward + backward in the training loss runs under bf16 autocast: 1.8x less CPU on this
# machine (AMX), gradients within ~1% of fp32; the loss, the LSTM, the head and the evaluation stay fp32.
TRAIN_DECODER_AUTOCAST = torch.bfloat16


def encode_all(vae: VAE, images: np.ndarray, batch: int = 128) -> np.ndarray:
    """mu (S, L, 64) float32 of images (S, L, 256, 256) uint8 with the frozen encoder."""
    flat = images.reshape(-1, 256, 256)
    out = np.empty((len(flat), vae.latent_dim), dtype=np.float32)
    with torch.inference_mode():
        for s in range(0, len(flat), batch):
            x = torch.from_numpy(flat[s:s + batch]).unsqueeze(1).float().div_(255.0)
            out[s:s + batch] = vae.encode(x)[0].numpy()
    return out.reshape(images.shape[0], images.shape[1], -1)


def valid_targets(starts: np.ndarray, terms: tuple[bool, bool, bool], horizon: int) -> np.ndarray:
    """(S, L) bool: t can be a target (t-T and/or t+T, for the enabled terms, in t's episode)."""
    ep = np.cumsum(starts, axis=1)
    s, length = starts.shape
    ok = np.ones((s, length), dtype=bool)
    if terms[0]:
        past_ok = np.zeros((s, length), dtype=bool)
        past_ok[:, horizon:] = ep[:, horizon:] == ep[:, :-horizon]
        ok &= past_ok
    if terms[2]:
        fut_ok = np.zeros((s, length), dtype=bool)
        fut_ok[:, :-horizon] = ep[:, :-horizon] == ep[:, horizon:]
        ok &= fut_ok
    return ok


def run_lstm(memory: MemoryLSTM, lat: torch.Tensor, x: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
    """z_t (B, L, 256) with (h, c) zeroed where an episode starts: one LSTM call per stretch between any row's starts."""
    b, length, _ = lat.shape
    h, c = memory.initial_state(b)
    reset_steps = sorted({int(t) for t in torch.nonzero(starts.any(dim=0)).flatten().tolist()} | {0})
    bounds = reset_steps + [length]
    outs = []
    for t0, t1 in zip(bounds[:-1], bounds[1:], strict=True):
        keep = (~starts[:, t0]).float().view(1, b, 1)
        h, c = h * keep, c * keep
        out, (h, c) = memory(lat[:, t0:t1], x[:, t0:t1] if memory.state_dim else None, h, c)
        outs.append(out)
    return torch.cat(outs, dim=1)


def _targets(valid: np.ndarray, rows: np.ndarray, k: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    bi, ti = [], []
    for j, r in enumerate(rows):
        cand = np.flatnonzero(valid[r])
        if len(cand) == 0:
            continue
        pick = rng.choice(cand, size=min(k, len(cand)), replace=False)
        bi += [j] * len(pick)
        ti += pick.tolist()
    return np.asarray(bi, dtype=np.int64), np.asarray(ti, dtype=np.int64)


def _term_images(images: np.ndarray, rows: np.ndarray, bi: np.ndarray, ti: np.ndarray, shift: int) -> torch.Tensor:
    return torch.from_numpy(images[rows[bi], ti + shift]).unsqueeze(1).float().div_(255.0)


def evaluate_memory(memory: MemoryLSTM, vae: VAE, data: dict[str, np.ndarray], lat: np.ndarray, mc: MemoryConfig,
                    max_targets: int = 400, seed: int = 0) -> dict[str, Any]:
    """Held-out Eq. 2 loss and, per enabled term, the per-image mean absolute error in grey levels (mean, std): Table II."""
    memory.eval()
    rng = np.random.default_rng(seed)
    valid = valid_targets(data["starts"], mc.recon_terms, mc.horizon_steps)
    rows = np.arange(len(lat))
    per_seq = max(1, max_targets // max(1, len(rows)))
    bi, ti = _targets(valid, rows, per_seq, rng)
    with torch.inference_mode():
        z = run_lstm(memory, torch.from_numpy(lat), torch.from_numpy(data["x_t"]), torch.from_numpy(data["starts"]))
        rec_lat = memory.reconstruct_latents(z[torch.from_numpy(bi), torch.from_numpy(ti)])
    loss, errs, _ = reconstruction_errors(
        vae, rec_lat, mc.recon_terms, mc.horizon_steps,
        lambda shift, s, e: _term_images(data["images"], rows, bi[s:e], ti[s:e], shift))
    table = {n: (float(np.mean(v)), float(np.std(v))) for n, v in errs.items() if v}
    return {"loss": loss, "table": table, "n_targets": int(len(bi))}


def recon_loss(vae, rec_lat: torch.Tensor, recon_terms, target_for) -> torch.Tensor:
    """Eq. 2's training loss: over the enabled terms i (0 past, 1 current, 2 future), the MSE between the decoded
    reconstruction rec_lat[:, i] (bf16 decoder, TRAIN_DECODER_AUTOCAST) and target_for(i), the images in [0, 1]."""
    loss = torch.zeros(())
    for i, on in enumerate(recon_terms):
        if on:
            with torch.autocast("cpu", dtype=TRAIN_DECODER_AUTOCAST):
                pred = vae.decode(rec_lat[:, i])
            loss = loss + F.mse_loss(pred.float(), target_for(i))
    return loss


def format_table2(table: dict[str, tuple[float, float]], horizon: int) -> list[str]:
    """The paper's Table II row for this configuration, and one name=value line per term."""
    label = {"past": f"I_t-{horizon}", "current": "I_t", "future": f"I_t+{horizon}"}
    lines = ["| image | mean abs error (grey levels, 0-255) | std |", "|---|---|---|"]
    for n in TERM_NAMES:
        if n in table:
            lines.append(f"| {label[n]} | {table[n][0]:.2f} | {table[n][1]:.2f} |")
        else:
            lines.append(f"| {label[n]} | not trained (lambda = 0) | |")
    for n in TERM_NAMES:
        if n in table:
            lines.append(f"lstm_err_{n}_grey={table[n][0]:.2f}")
            lines.append(f"lstm_err_{n}_grey_std={table[n][1]:.2f}")
    return lines


def run_train_memory(run_dir: Path, cfg: TrainConfig, resume: bool = False) -> dict[str, Any]:
    mc = cfg.memory
    out = run_dir / MEMORY_DIR
    if state_path(out).exists() and not resume:
        raise FileExistsError(f"{state_path(out)}: an LSTM run exists; pass --resume to continue or use another --run-dir")
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.torch_threads)
    vae = load_trained_vae(run_dir)
    for p in vae.parameters():
        p.requires_grad_(False)
    train_files, val_files = split_files(sequence_files(run_dir), mc.val_fraction)
    train, val = load_sequences(train_files), load_sequences(val_files)
    lat_path = out / "latents.npz"
    if lat_path.is_file():
        with np.load(lat_path) as d:
            lat_train, lat_val = d["train"], d["val"]
    else:
        t = time.monotonic()
        lat_train, lat_val = encode_all(vae, train["images"]), encode_all(vae, val["images"])
        np.savez(out / ".latents.tmp.npz", train=lat_train, val=lat_val)
        (out / ".latents.tmp.npz").replace(lat_path)
        LOG.info("memory: encoded %d images with the frozen VAE in %.0f s", lat_train.size // 64 + lat_val.size // 64,
                 time.monotonic() - t)
    write_json(out / "memory_config.json", {"state_dim": mc.state_dim, "recon_terms": list(mc.recon_terms),
                                            "horizon_steps": mc.horizon_steps, "vae": str(run_dir / VAE_DIR / "vae.pt")})
    valid = valid_targets(train["starts"], mc.recon_terms, mc.horizon_steps)
    torch.manual_seed(cfg.seed + 4)
    memory = MemoryLSTM(state_dim=mc.state_dim, recon_terms=mc.recon_terms, horizon_steps=mc.horizon_steps)
    opt = torch.optim.Adam(memory.parameters(), lr=mc.learning_rate)
    st: dict[str, Any] = {"batches": 0, "best_val": float("inf"), "bad": 0, "elapsed_s": 0.0, "best_table": {}}
    rng = np.random.default_rng([cfg.seed, 4])
    if (saved_st := load_train_state(out, memory, opt, rng)) is not None:
        st = saved_st
        LOG.info("memory: resumed at batch %d", st["batches"])
    LOG.info("memory: %d training sequences, %d held-out; recon terms %s, T = %d", len(lat_train), len(lat_val),
             dict(zip(TERM_NAMES, mc.recon_terms, strict=True)), mc.horizon_steps)
    lat_t, x_t, starts_t = torch.from_numpy(lat_train), torch.from_numpy(train["x_t"]), torch.from_numpy(train["starts"])
    t_start, elapsed0 = time.monotonic(), st["elapsed_s"]
    run_loss: list[float] = []
    while not (stop_reason := budget_stop(st, mc.max_batches, mc.max_minutes, mc.patience,
                                         elapsed0 + time.monotonic() - t_start)):
        memory.train()
        rows = rng.choice(len(lat_train), size=min(mc.batch_seqs, len(lat_train)), replace=False)
        bi, ti = _targets(valid, rows, mc.targets_per_seq, rng)
        if len(bi) == 0:
            continue
        r = torch.from_numpy(rows)
        z = run_lstm(memory, lat_t[r], x_t[r], starts_t[r])
        rec_lat = memory.reconstruct_latents(z[torch.from_numpy(bi), torch.from_numpy(ti)])
        loss = recon_loss(vae, rec_lat, mc.recon_terms,
                          lambda i, r=rows, b=bi, t=ti: _term_images(train["images"], r, b, t, (i - 1) * mc.horizon_steps))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(memory.parameters(), 1.0)
        opt.step()
        run_loss.append(float(loss.detach()))
        st["batches"] += 1
        if st["batches"] % mc.eval_every_batches == 0:
            ev = evaluate_memory(memory, vae, val, lat_val, mc, seed=cfg.seed)
            improved = ev["loss"] < st["best_val"]
            if improved:
                st["best_val"], st["bad"], st["best_table"] = ev["loss"], 0, ev["table"]
                save_weights(memory, out / "memory.pt")
            else:
                st["bad"] += 1
            st["elapsed_s"] = elapsed0 + time.monotonic() - t_start
            save_train_state(out, memory, opt, st, rng)
            row = {"batches": st["batches"], "train_loss": float(np.mean(run_loss)), "val_loss": ev["loss"],
                   "elapsed_s": st["elapsed_s"]}
            for n in TERM_NAMES:
                row[f"val_err_{n}_grey"] = ev["table"].get(n, (float("nan"), 0.0))[0]
            append_csv(out / "progress.csv", row)
            plot_curves(out / "progress.csv", out / "curves.png", "batches",
                        ["train_loss", "val_loss"] + [f"val_err_{n}_grey" for n in TERM_NAMES], "stage 4: memory LSTM (Eq. 2)")
            LOG.info("memory: batch %d train %.5f held-out %.5f %s%s", st["batches"], row["train_loss"], ev["loss"],
                     {k: f"{v[0]:.1f}+-{v[1]:.1f}" for k, v in ev["table"].items()}, " *" if improved else "")
            run_loss = []
    if not (out / "memory.pt").is_file():
        ev = evaluate_memory(memory, vae, val, lat_val, mc, seed=cfg.seed)
        st["best_val"], st["best_table"] = ev["loss"], ev["table"]
        save_weights(memory, out / "memory.pt")
    best = load_trained_memory(run_dir)
    final = evaluate_memory(best, vae, val, lat_val, mc, max_targets=1000, seed=cfg.seed + 1)
    lines = format_table2(final["table"], mc.horizon_steps)
    (out / "table2.md").write_text(f"Held-out reconstruction error of the LSTM latent ({final['n_targets']} targets; "
                                   f"paper Table II format)\n\n" + "\n".join(lines) + "\n")
    LOG.info("memory: done (%s) after %d batches; Table II (held-out, %d targets):\n%s", stop_reason, st["batches"],
             final["n_targets"], "\n".join(line for line in lines if line.startswith("|")))
    for line in lines:
        if not line.startswith("|"):   # the name=value figures ("not trained (lambda = 0)" rows hold a "=" too)
            print(line)
    summary = {"batches": st["batches"], "best_val_loss": st["best_val"], "table2": final["table"], "stop": stop_reason}
    mark_done(out, summary)
    return summary
