"""MPC solve time on one core over closed-loop ticks, beside CasADi Opti + IPOPT on the same problem, same run.

The simulated quadrotor (sim_bridge.quadrotor) flies 100 Hz ticks of `AccelMpc.solve` (one real-time
iteration: compiled stage linearisation + HPIPM) tracking a policy-like reference: a new heading-frame
acceleration and yaw rate every 0.1 s, a seeded random walk inside the policy's act_max [4, 4, 1, 0.6]
(vertical: holding altitude).
Every --ipopt-every-th tick the very same NLP (the tick's initial state and stage parameters) is also solved
to convergence by IPOPT through CasADi Opti, warm-started from its previous solution, so that load on the
shared machine hits both alike. The geometric fallback flies the same reference in a second run: its tick
time and both controllers' acceleration tracking are figures too.

Pinned to one CPU (os.sched_setaffinity) with single-threaded BLAS/OpenMP settings. Wall time is what a
flight loop sees; thread CPU time (time.thread_time) is the same work less the time this process was
preempted, i.e. what a dedicated core would see. The json records the load average and, on a VM, the
host's CPU steal during the run.

    python bench/mpc.py            # 2,000 ticks, IPOPT on every 10th: about a minute
    python bench/mpc.py --long     # 10,000 ticks, IPOPT on every 5th
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy/casadi load their thread pools

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))

RESULTS = REPO_ROOT / "bench" / "results" / "mpc.json"
TICK_S = 0.01
POLICY_S = 0.1
ACT_MAX = np.array([4.0, 4.0, 1.0, 0.6])  # the policy's act_max (paper §III)


class PolicyLikeReference:
    """A new action every policy step: horizontal acceleration and yaw rate a seeded random walk inside
    act_max, vertical acceleration holding the start altitude (as a trained policy keeps its height)."""

    def __init__(self, seed: int, altitude_m: float) -> None:
        self._rng = np.random.default_rng(seed)
        self._act = np.zeros(4)
        self._alt = altitude_m

    def next(self, pos_enu_m: np.ndarray, vel_enu_m_s: np.ndarray) -> tuple[np.ndarray, float]:
        walk = np.clip(0.9 * self._act + self._rng.normal(0.0, 0.35, 4) * ACT_MAX, -ACT_MAX, ACT_MAX)
        walk[2] = np.clip(-1.0 * (pos_enu_m[2] - self._alt) - 1.5 * vel_enu_m_s[2] + 0.3 * walk[2], -ACT_MAX[2], ACT_MAX[2])
        self._act = walk
        return walk[:3].copy(), float(walk[3])


def _cpu_steal() -> tuple[int, int] | None:
    """(steal, total) jiffies from /proc/stat: on a VM the host's steal time is wall time no tuning can recover."""
    try:
        fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None
    return (fields[7] if len(fields) > 7 else 0), sum(fields)


def _steal_pct(a, b) -> float | None:
    if a is None or b is None or b[1] == a[1]:
        return None
    return round(100.0 * (b[0] - a[0]) / (b[1] - a[1]), 1)


def pct(samples: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(samples), q))


def fly(airframe, mpc_cfg, ticks, seed, mpc=None, ipopt=None, ipopt_every=0, progress=None):
    """Closed loop at 100 Hz; returns per-tick controller ms, IPOPT ms, accel errors and reasons."""
    from mavrl_deploy.frames import heading_to_world, yaw_from_quat_enu_flu
    from mavrl_deploy.mpc.fallback import geometric_command
    from mavrl_deploy.mpc.records import MpcState
    from mavrl_deploy.records import PolicyAction
    from sim_bridge.quadrotor import Quadrotor

    quad = Quadrotor(airframe, seed=7)
    s = quad.reset((0.0, 0.0, 20.0), yaw_enu_rad=0.0)
    ref = PolicyLikeReference(seed, 20.0)
    per_step = int(round(POLICY_S / TICK_S))
    ctrl_ms, ctrl_cpu_ms, ipopt_ms, ipopt_cpu_ms, err2, reasons, ipopt_fail = [], [], [], [], [], {}, 0
    x_ip = u_ip = None
    for i in range(ticks):
        t = i * TICK_S
        if i % per_step == 0:
            accel_h, yaw_rate = ref.next(s.pos_enu_m, s.vel_enu_m_s)
        action = PolicyAction(accel_h, yaw_rate)
        state = MpcState(s.pos_enu_m, s.vel_enu_m_s, s.q_enu_flu, s.thrust_n, s.rates_flu_rad_s)
        c0 = time.thread_time()
        if mpc is not None:
            res = mpc.solve(state, action, t)
            ctrl_cpu_ms.append((time.thread_time() - c0) * 1e3)
            ctrl_ms.append(res.solve_ms)
            reasons[res.reason] = reasons.get(res.reason, 0) + 1
            cmd = res.command
            if ipopt is not None and i % ipopt_every == 0:
                t0, c0 = time.perf_counter(), time.thread_time()
                x_ip, u_ip, ok = ipopt.solve(mpc.last_initial_state, mpc.last_parameters, x_ip, u_ip)
                ipopt_ms.append((time.perf_counter() - t0) * 1e3)
                ipopt_cpu_ms.append((time.thread_time() - c0) * 1e3)
                ipopt_fail += not ok
        else:
            t0 = time.perf_counter()
            cmd = geometric_command(state, action, airframe, mpc_cfg, t)
            ctrl_ms.append((time.perf_counter() - t0) * 1e3)
            ctrl_cpu_ms.append((time.thread_time() - c0) * 1e3)
        a_ref = heading_to_world(accel_h, float(yaw_from_quat_enu_flu(s.q_enu_flu)))
        s = quad.step(cmd, TICK_S)
        if quad.crash is not None:
            raise RuntimeError(f"bench flight crashed: {quad.crash.describe()}")
        err2.append(float(np.sum((s.accel_enu_m_s2 - a_ref) ** 2)))
        if progress and (i + 1) % 500 == 0:
            print(f"  {progress}: {i + 1}/{ticks} ticks", file=sys.stderr, flush=True)
    return {"ms": ctrl_ms, "cpu_ms": ctrl_cpu_ms, "ipopt_ms": ipopt_ms, "ipopt_cpu_ms": ipopt_cpu_ms, "err2": err2,
            "reasons": reasons, "ipopt_fail": ipopt_fail}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=None, help="closed-loop ticks (default 2000, --long 10000)")
    ap.add_argument("--ipopt-every", type=int, default=None, help="IPOPT on every n-th tick (default 10, --long 5)")
    ap.add_argument("--long", action="store_true", help="more ticks, more IPOPT solves")
    ap.add_argument("--cpu", type=int, default=None, help="CPU to pin to (default: the last one allowed)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    ticks = args.ticks or (10000 if args.long else 2000)
    ipopt_every = args.ipopt_every or (5 if args.long else 10)

    cpu = args.cpu if args.cpu is not None else max(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})

    from ipopt_reference import IpoptReference  # bench/, this script's folder

    from mavrl_deploy.config import load_sim_config
    from mavrl_deploy.mpc.controller import AccelMpc
    from sim_bridge.quadrotor import implied_thrust_curve_quadratic

    cfg = load_sim_config()
    airframe = dataclasses.replace(cfg.airframe, thrust_curve_quadratic=implied_thrust_curve_quadratic(cfg.airframe))
    t0 = time.perf_counter()
    mpc = AccelMpc(airframe, cfg.mpc)
    build_s = time.perf_counter() - t0
    print(f"mpc backend: {mpc.backend_note} (ready in {build_s:.1f} s); pinned to CPU {cpu}", file=sys.stderr)
    ipopt = IpoptReference(mpc.problem)

    steal0 = _cpu_steal()
    run = fly(airframe, cfg.mpc, ticks, args.seed, mpc, ipopt, ipopt_every, "mpc + ipopt")
    steal_pct = _steal_pct(steal0, _cpu_steal())
    geo = fly(airframe, cfg.mpc, ticks, args.seed, progress="fallback")
    mpc_ms, ipopt_ms, mpc_err2, geo_err2, reasons = run["ms"], run["ipopt_ms"], run["err2"], geo["err2"], run["reasons"]

    p50, p99 = pct(mpc_ms, 50), pct(mpc_ms, 99)
    ip50, ip99 = pct(ipopt_ms, 50), pct(ipopt_ms, 99)
    # Wall time is what the flight loop sees; thread CPU time is the same work without the time this process
    # spent preempted, i.e. what a dedicated core would see (the machine is shared: see load_avg in the json).
    figures = {
        "mpc_solve_ms_p50": round(p50, 4),
        "mpc_solve_ms_p99": round(p99, 4),
        "mpc_solve_ms_max": round(max(mpc_ms), 4),
        "mpc_solve_cpu_ms_p50": round(pct(run["cpu_ms"], 50), 4),
        "mpc_solve_cpu_ms_p99": round(pct(run["cpu_ms"], 99), 4),
        "mpc_solve_cpu_ms_max": round(max(run["cpu_ms"]), 4),
        "ipopt_solve_ms_p50": round(ip50, 3),
        "ipopt_solve_ms_p99": round(ip99, 3),
        "ipopt_solve_cpu_ms_p50": round(pct(run["ipopt_cpu_ms"], 50), 3),
        "mpc_speedup_vs_ipopt": round(ip50 / p50, 2),
        "mpc_speedup_vs_ipopt_p99": round(ip99 / p99, 2),
        "mpc_speedup_vs_ipopt_cpu": round(pct(run["ipopt_cpu_ms"], 50) / pct(run["cpu_ms"], 50), 2),
        "fallback_ms_p50": round(pct(geo["ms"], 50), 4),
        "mpc_accel_rms_m_s2": round(math.sqrt(float(np.mean(mpc_err2))), 4),
        "fallback_accel_rms_m_s2": round(math.sqrt(float(np.mean(geo_err2))), 4),
        "mpc_vs_fallback_accel_rms_ratio": round(math.sqrt(float(np.mean(mpc_err2)) / float(np.mean(geo_err2))), 3),
        "mpc_fallback_ticks": int(sum(n for r, n in reasons.items() if r in ("bad_state", "qp_failed",
                                                                              "non_finite_solution", "deadline", "error"))),
        "ticks": ticks,
        "ipopt_solves": len(ipopt_ms),
        "ipopt_not_converged": run["ipopt_fail"],
    }
    for k, v in figures.items():
        print(f"{k}={v}")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    meta = {"backend": mpc.backend_note, "reasons": reasons, "cpu": cpu,
            "horizon_steps": cfg.mpc.horizon_steps, "horizon_s": cfg.mpc.horizon_s, "first_step_s": cfg.mpc.first_step_s,
            "load_avg": os.getloadavg(), "cpu_steal_pct": steal_pct}
    RESULTS.write_text(json.dumps({"figures": figures, "meta": meta}, indent=2) + "\n")
    print(f"wrote {RESULTS}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
