"""Policy tick latency (encoder + memory + policy, 1 thread): the ONNX Runtime runtime vs torch eager, same model, same run.

A tick is what the flight loop pays each 0.1 s: `OnnxPolicy.step(depth_u8, x_t)` with the LSTM state
carried (input checks and the NaN guard included), against the same tick through the torch modules
(`learning.export.torch_reference_step`, torch.set_num_threads(1), inference mode). Inputs are rendered
depth sequences (sim_bridge camera, the export's parity input). The two runtimes alternate in rounds so
that the shared machine's load hits both alike. A short sweep times the raw fused session under other
ONNX Runtime options, to show why policy.py picks the ones it does.

Model: --model DIR (default models/default when it holds a manifest, else a seeded random-weight checkpoint
exported to a temporary folder: the compute is the same, the weights do not matter for timing).

    python bench/policy_latency.py            # about a minute
    python bench/policy_latency.py --long     # 5x the ticks
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))

RESULTS = REPO_ROOT / "bench" / "results" / "policy_latency.json"


def _stats(samples_s: list[float]) -> tuple[float, float]:
    a = np.asarray(samples_s) * 1e3
    return float(np.median(a)), float(np.percentile(a, 99))


def _ort_ticks(policy, seq, n: int, cursor: list[int], out: list[float]) -> None:
    depth, x = seq
    for _ in range(n):
        t = cursor[0] % len(depth)
        if t == 0:
            policy.reset()
        t0 = time.perf_counter()
        policy.step(depth[t], x[t])
        out.append(time.perf_counter() - t0)
        cursor[0] += 1


def _torch_ticks(modules, seq, n: int, cursor: list[int], state: list, out: list[float]) -> None:
    import torch

    from mavrl_deploy.learning.onnx_graphs import torch_reference_step

    vae, memory, actor, scale = modules
    depth, x = seq
    with torch.inference_mode():
        for _ in range(n):
            t = cursor[0] % len(depth)
            if t == 0:
                state[:] = list(memory.initial_state(1))
            t0 = time.perf_counter()
            _, _, h, c = torch_reference_step(vae, memory, actor, scale, depth[t], x[t], state[0], state[1])
            out.append(time.perf_counter() - t0)
            state[:] = [h, c]
            cursor[0] += 1


def _raw_session_p50(path: Path, seq, n: int, level, mode) -> float:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.graph_optimization_level = level
    so.execution_mode = mode
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    depth, x = seq
    h = np.zeros((1, 1, 256), np.float32)
    c = np.zeros((1, 1, 256), np.float32)
    times = []
    for i in range(n + 20):
        t = i % len(depth)
        t0 = time.perf_counter()
        _, _, _, _, h, c = sess.run(None, {"depth_u8": depth[t].reshape(1, 1, 256, 256), "x_t": x[t].reshape(1, 7),
                                           "h_in": h, "c_in": c})
        if i >= 20:
            times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None, help="model folder (default: models/default if exported, else random weights)")
    ap.add_argument("--ticks", type=int, default=4000, help="ONNX Runtime ticks per path (torch runs a third as many)")
    ap.add_argument("--long", action="store_true", help="5x the ticks")
    args = ap.parse_args(argv)
    ticks = args.ticks * (5 if args.long else 1)

    import onnxruntime as ort
    import torch

    from mavrl_deploy.config import PolicyConfig
    from mavrl_deploy.learning.checkpoint import load_checkpoint, make_random_checkpoint
    from mavrl_deploy.learning.export import export_model
    from mavrl_deploy.learning.parity import parity_sequences
    from mavrl_deploy.policy import OnnxPolicy

    torch.set_num_threads(1)
    print("policy_latency: rendering one 200-step depth sequence (sim_bridge camera)", file=sys.stderr)
    seq = parity_sequences(1, 200, seed=7)[0]
    tmp = None
    model = Path(args.model) if args.model else REPO_ROOT / "models" / "default"
    if args.model is None and not (model / "manifest.json").is_file():
        tmp = tempfile.TemporaryDirectory(prefix="mavrl-bench-")
        ckpt = make_random_checkpoint(Path(tmp.name) / "ckpt", seed=0)
        print("policy_latency: models/default not exported yet; timing a random-weight model", file=sys.stderr)
        export_model(ckpt, Path(tmp.name) / "model", sequences=[(seq[0][:50], seq[1][:50])], fused="always",
                     log=lambda *_: None)
        model = Path(tmp.name) / "model"
    cfg = PolicyConfig(model_dir=str(model), providers=("CPUExecutionProvider",), intra_op_threads=1)
    runtime = OnnxPolicy.load(model, cfg)                          # what the flight daemon runs
    split = OnnxPolicy.load(model, cfg, fused=False) if runtime.fused else runtime
    vae, memory, actor, ck = load_checkpoint(model / "torch")
    modules = (vae, memory, actor, torch.tensor(ck["act_max"], dtype=torch.float32))

    rounds = 20
    per = max(1, ticks // rounds)
    t_rt, t_split, t_torch = [], [], []
    cur_rt, cur_split, cur_torch, state = [0], [0], [0], []
    _ort_ticks(runtime, seq, 50, [0], [])
    _torch_ticks(modules, seq, 20, [0], [], [])
    for r in range(rounds):
        _ort_ticks(runtime, seq, per, cur_rt, t_rt)
        if runtime.fused:
            _ort_ticks(split, seq, per, cur_split, t_split)
        _torch_ticks(modules, seq, max(1, per // 3), cur_torch, state, t_torch)
        print(f"policy_latency: round {r + 1}/{rounds}", file=sys.stderr, end="\r")
    print(file=sys.stderr)

    p50, p99 = _stats(t_rt)
    tp50, tp99 = _stats(t_torch)
    figures = {
        "policy_tick_ms_p50": p50,
        "policy_tick_ms_p99": p99,
        "policy_speedup_vs_torch": tp50 / p50,
        "policy_speedup_vs_torch_p99": tp99 / p99,
        "torch_tick_ms_p50": tp50,
        "torch_tick_ms_p99": tp99,
    }
    if runtime.fused:
        sp50, sp99 = _stats(t_split)
        figures.update(policy_tick_split_ms_p50=sp50, policy_tick_split_ms_p99=sp99, fused_speedup_vs_split=sp50 / p50)
    if "step" in runtime.manifest.graphs:
        n = max(200, ticks // 10)
        step_path = model / runtime.manifest.graphs["step"].file
        GO, EM = ort.GraphOptimizationLevel, ort.ExecutionMode
        all_seq = _raw_session_p50(step_path, seq, n, GO.ORT_ENABLE_ALL, EM.ORT_SEQUENTIAL)
        figures.update(
            raw_step_ms_p50_opt_all=all_seq,
            raw_step_ms_p50_opt_extended=_raw_session_p50(step_path, seq, n, GO.ORT_ENABLE_EXTENDED, EM.ORT_SEQUENTIAL),
            raw_step_ms_p50_opt_basic=_raw_session_p50(step_path, seq, n, GO.ORT_ENABLE_BASIC, EM.ORT_SEQUENTIAL),
            raw_step_ms_p50_opt_all_parallel_mode=_raw_session_p50(step_path, seq, n, GO.ORT_ENABLE_ALL, EM.ORT_PARALLEL),
        )
    for k, v in figures.items():
        print(f"{k}={v:.3f}")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    meta = {"model": runtime.manifest.name, "model_dir": str(model) if tmp is None else "random-weight (temporary)",
            "fused_runtime": runtime.fused, "ort_ticks": len(t_rt), "torch_ticks": len(t_torch), "threads": 1,
            "onnxruntime": ort.__version__, "torch": torch.__version__, "cpu_count": os.cpu_count(),
            "loadavg_1min": os.getloadavg()[0]}
    RESULTS.write_text(json.dumps({"figures": figures, "meta": meta}, indent=2) + "\n")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
