"""`mavrl finetune` (mavrl_deploy/learning/finetune/): real MCAP logs, a real exported (random-weight) model, every
bad input, resume, and the export of the result (manifest: parent, logs by sha256, before/after errors).

The logs are written by the flight log writer itself (FlightLogWriter on a ManualClock) from the sim camera's frames
(212x120, the D435i's aspect and field at 1/16 of the pixels) along a straight flight through a seeded forest, with
what the daemon logs at every policy tick: the raw /depth frame, the /depth/input it fed the network, /x_t.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from mavrl_deploy.config import load_sim_config

SMALL = {"width_px": 212, "height_px": 120, "fx_px": 106.0, "fy_px": 106.0, "cx_px": 106.0, "cy_px": 60.0}
OTHER = {"width_px": 424, "height_px": 240, "fx_px": 212.0, "fy_px": 212.0, "cx_px": 212.0, "cy_px": 120.0}
TICKS = 40          # policy ticks per test log (4 s at 10 Hz)


class _State:
    def __init__(self, pos, q, t):
        self.pos_enu_m, self.q_enu_flu, self.t_s = pos, q, t


def write_log(path: Path, world_seed: int, ticks: int = TICKS, camera: dict = SMALL, *, depth_rate_hz: float = 10.0,
              pause_after: int | None = None, noise: str = "parametric") -> Path:
    """A flight log as the daemon writes it: a policy tick every 0.1 s on its camera frame (/depth, rate-limited to
    depth_rate_hz by the writer), its /depth/input (logged whenever depth_rate_hz > 0) and /x_t."""
    from mavrl_deploy.clock import ManualClock
    from mavrl_deploy.depth import preprocess_depth
    from mavrl_deploy.flightlog.writer import FlightLogWriter
    from mavrl_deploy.frames import quat_from_euler_zyx
    from mavrl_deploy.observation import compute_x_t_from_world_velocity
    from sim_bridge.camera_stream import SimDepthCamera
    from sim_bridge.world.generator import generate_world

    cfg = load_sim_config()
    cam_cfg = dataclasses.replace(cfg.camera, **camera)
    world = generate_world(world_seed, poisson_radius_m=5.0)
    cam = SimDepthCamera(cam_cfg, world, noise, world_seed)
    clock = ManualClock(0.0)
    log_cfg = dataclasses.replace(cfg.logging, depth_rate_hz=depth_rate_hz)
    writer = FlightLogWriter(path, clock, log_cfg, metadata={"kind": "test"}, threaded=False)
    start, goal = np.asarray(world.start_enu_m, float), np.asarray(world.goal_enu_m, float)
    yaw = math.atan2(goal[1] - start[1], goal[0] - start[0])
    q = quat_from_euler_zyx(0.0, 0.0, yaw)
    heading = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    t_skip = 0.0
    try:
        for tick in range(ticks):
            if pause_after is not None and tick == pause_after:
                t_skip = 1.0          # the daemon left the avoid phase for a second (a brake): no ticks, LSTM reset
            t = tick * 0.1 + t_skip
            clock.sleep_until(t)
            pos = start + heading * 1.5 * t
            # Only the frames the policy used are rendered (the daemon's camera runs at 30 Hz, its ticks at 10 Hz).
            frame = cam.render(_State(pos, q, t), 3 * tick, stamp_s=t)
            writer.log_depth(frame)
            image = preprocess_depth(frame.depth_mm, frame.intrinsics)
            x_t = compute_x_t_from_world_velocity(pos, heading * 1.5, yaw, goal)
            if depth_rate_hz > 0:
                writer.log_network_input(t, image)
            writer.log_observation(t, x_t)
    finally:
        writer.close()
    return path


@pytest.fixture(scope="module")
def parent_model(tmp_path_factory) -> Path:
    """A model folder exported by `mavrl export` from a seeded random checkpoint (torch/ included)."""
    from mavrl_deploy.learning.checkpoint import make_random_checkpoint
    from mavrl_deploy.learning.export import export_model

    base = tmp_path_factory.mktemp("parent")
    ckpt = make_random_checkpoint(base / "ckpt", seed=3)
    out = base / "models" / "parent"
    export_model(ckpt, out, n_sequences=1, steps=10, fused="never", log=lambda *a, **k: None)
    return out


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> list[Path]:
    d = tmp_path_factory.mktemp("logs")
    return [write_log(d / f"flight{i}.mcap", 100 + i) for i in range(3)]


def tiny(**kw):
    from mavrl_deploy.learning.finetune.config import TINY_CONFIG

    return dataclasses.replace(TINY_CONFIG, vae_learning_rate=1e-3, memory_learning_rate=1e-3, **kw)


def spec():
    from mavrl_deploy.depth import DEFAULT_SPEC

    return DEFAULT_SPEC


# --- reading logs --------------------------------------------------------------------------------------


def test_log_reads_as_the_daemon_fed_it(logs):
    from mavrl_deploy.flightlog.reader import FlightLogReader
    from mavrl_deploy.learning.finetune.logs import read_flight_log

    seq = read_flight_log(logs[0], spec(), 7, tiny())
    assert seq.n_steps == TICKS and seq.images.shape == (TICKS, 256, 256) and seq.images.dtype == np.uint8
    assert seq.starts.tolist() == [True] + [False] * (TICKS - 1)
    # depth.py over the raw frames gives exactly the network input the writer logged (mean |diff| 0 grey levels).
    assert seq.input_mismatch_grey == 0.0
    with FlightLogReader(logs[0]) as r:
        logged = np.stack([x for _, x in r.observations()]).astype(np.float32)
    np.testing.assert_array_equal(seq.x_t, logged)
    assert seq.warnings == ()
    assert (seq.from_raw, seq.from_input, seq.from_nearest) == (TICKS, 0, 0)
    assert (seq.intrinsics.width_px, seq.intrinsics.height_px) == (212, 120)


def test_ticks_without_their_raw_frame_use_the_logged_network_input(tmp_path):
    from mavrl_deploy.learning.finetune.logs import read_flight_log

    # /depth at 5 Hz: every other policy tick's raw frame is not in the log, its network input is.
    path = write_log(tmp_path / "half.mcap", 5, ticks=20, depth_rate_hz=5.0)
    seq = read_flight_log(path, spec(), 7, tiny())
    assert seq.n_steps == 20 and seq.starts.sum() == 1
    assert seq.from_raw == 10 and seq.from_input == 10 and seq.input_mismatch_grey == 0.0


def test_pause_in_policy_ticks_starts_a_new_sequence(tmp_path):
    from mavrl_deploy.learning.finetune.logs import read_flight_log

    seq = read_flight_log(write_log(tmp_path / "pause.mcap", 7, ticks=30, pause_after=18), spec(), 7, tiny())
    assert np.flatnonzero(seq.starts).tolist() == [0, 18]


def test_log_without_depth_is_a_clear_error(tmp_path):
    from mavrl_deploy.learning.finetune.config import FinetuneError
    from mavrl_deploy.learning.finetune.logs import read_flight_log

    with pytest.raises(FinetuneError, match=r"nodepth\.mcap: no depth frames on /depth.*depth_rate_hz"):
        read_flight_log(write_log(tmp_path / "nodepth.mcap", 8, ticks=20, depth_rate_hz=0.0), spec(), 7, tiny())


def test_truncated_log_gives_its_readable_part_with_a_warning(logs, tmp_path):
    from mavrl_deploy.learning.finetune.config import FinetuneError
    from mavrl_deploy.learning.finetune.logs import read_flight_log

    data = logs[1].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    seq = read_flight_log(cut, spec(), 7, tiny())
    assert 12 <= seq.n_steps < TICKS
    assert any("truncated" in w for w in seq.warnings), seq.warnings
    stub = tmp_path / "stub.mcap"
    stub.write_bytes(data[: int(len(data) * 0.1)])
    with pytest.raises(FinetuneError, match=r"stub\.mcap: .*truncated"):
        read_flight_log(stub, spec(), 7, tiny())


def test_too_few_frames_and_not_mcap_are_clear_errors(tmp_path):
    from mavrl_deploy.learning.finetune.config import FinetuneError
    from mavrl_deploy.learning.finetune.logs import read_flight_log

    short = write_log(tmp_path / "short.mcap", 9, ticks=5)
    with pytest.raises(FinetuneError, match=r"short\.mcap: only 5 usable policy ticks"):
        read_flight_log(short, spec(), 7, tiny())
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a flight log at all")
    with pytest.raises(FinetuneError, match=r"junk\.mcap: not an MCAP file"):
        read_flight_log(junk, spec(), 7, tiny())
    with pytest.raises(FinetuneError, match=r"missing\.mcap: no such flight log"):
        read_flight_log(tmp_path / "missing.mcap", spec(), 7, tiny())


def test_other_camera_resolution_is_refused_or_skipped(logs, tmp_path):
    from mavrl_deploy.learning.finetune.config import FinetuneError
    from mavrl_deploy.learning.finetune.logs import load_flight_logs

    other = write_log(tmp_path / "d435i_424.mcap", 11, ticks=20, camera=OTHER)
    with pytest.raises(FinetuneError, match=r"d435i_424\.mcap: camera 424x240 .* but the first log .* is 212x120"):
        load_flight_logs([logs[0], other], spec(), 7, tiny())
    warned: list[str] = []
    seqs = load_flight_logs([logs[0], other, logs[1]], spec(), 7, tiny(), skip_bad=True, warn=warned.append)
    assert [s.path for s in seqs] == [logs[0], logs[1]]
    assert any("skipped" in w and "424x240" in w for w in warned), warned
    # Skipping may not leave fewer than two flights: the held-out set is whole flights.
    with pytest.raises(FinetuneError, match=r"1 usable flight log\(s\) of 2; at least 2"):
        load_flight_logs([logs[0], other], spec(), 7, tiny(), skip_bad=True, warn=lambda _m: None)
    with pytest.raises(FinetuneError, match="the same file as"):
        load_flight_logs([logs[0], logs[0]], spec(), 7, tiny())


def test_split_is_by_flight():
    from mavrl_deploy.learning.finetune.logs import split_flights

    train, val = split_flights(list("abcdefghij"), 0.2)
    assert train == list("abcdefgh") and val == list("ij")
    train, val = split_flights(list("ab"), 0.9)
    assert train == ["a"] and val == ["b"]


# --- the model and output folders --------------------------------------------------------------------------


def test_model_without_torch_weights_says_what_is_missing(parent_model, logs, tmp_path):
    from mavrl_deploy.learning.finetune.config import FinetuneError
    from mavrl_deploy.learning.finetune.run import run_finetune
    from mavrl_deploy.manifest import hash_folder, read_manifest, write_manifest

    onnx_only = tmp_path / "onnx_only"
    shutil.copytree(parent_model, onnx_only, ignore=shutil.ignore_patterns("torch"))
    m = read_manifest(onnx_only)
    write_manifest(onnx_only, dataclasses.replace(m, files=hash_folder(onnx_only)))
    with pytest.raises(FinetuneError, match=r"onnx_only/torch: missing vae\.pt, memory\.pt, policy\.pt, config\.json.*"
                                            r"mavrl export"):
        run_finetune(logs, onnx_only, tmp_path / "out", run_dir=tmp_path / "run", cfg=tiny(), progress=False,
                     print_fn=lambda _m: None)
    with pytest.raises(FinetuneError, match="is the parent model itself"):
        run_finetune(logs, parent_model, parent_model, run_dir=tmp_path / "run", cfg=tiny(), progress=False,
                     print_fn=lambda _m: None)


def test_too_few_training_frames_in_total(parent_model, logs, tmp_path):
    from mavrl_deploy.learning.finetune.config import FinetuneError
    from mavrl_deploy.learning.finetune.run import run_finetune

    with pytest.raises(FinetuneError, match=r"hold 80 usable policy ticks; at least 500 are needed"):
        run_finetune(logs, parent_model, tmp_path / "out", run_dir=tmp_path / "run", cfg=tiny(min_train_steps=500),
                     progress=False, print_fn=lambda _m: None)


# --- the whole command: fine-tune, export, resume ------------------------------------------------------------


def test_cli_finetunes_and_exports_with_parent_logs_and_errors(parent_model, logs, tmp_path, capsys):
    import onnxruntime as ort

    from mavrl_deploy.cli import main
    from mavrl_deploy.learning.finetune.config import FinetuneError
    from mavrl_deploy.learning.finetune.run import run_finetune
    from mavrl_deploy.manifest import sha256_file, verify_model_dir

    out, run = tmp_path / "models" / "tuned", tmp_path / "run"
    rc = main(["finetune", "--logs", *map(str, logs), "--model", str(parent_model), "--out", str(out), "--run-dir", str(run),
               "--preset", "tiny", "--no-progress", "--fused", "never", "--vae-batches", "3", "--memory-batches", "3"])
    printed = capsys.readouterr().out
    assert rc == 0, printed
    # the batch budgets reach both stages (the tiny preset's own is 4)
    assert [json.loads((run / d / "DONE").read_text())["batches"] for d in ("stage1_vae", "stage2_memory")] == [3, 3]
    lines = dict(line.split("=", 1) for line in printed.splitlines() if "=" in line and " " not in line)
    for key in ("finetune_current_err_before", "finetune_current_err_after", "finetune_current_err_drop_pct",
                "finetune_past_err_before", "finetune_past_err_after", "finetune_minutes"):
        assert math.isfinite(float(lines[key])), key
    assert "| I_t | " in printed and "| I_t-10 | " in printed
    assert Path(lines["finetune_figure"]).is_file()

    m = verify_model_dir(out)                     # complete, hashes right, loadable by the daemon's checks
    assert m.parent_model["name"] == "parent"
    assert m.parent_model["manifest_sha256"] == sha256_file(parent_model / "manifest.json")
    ft = m.extra["finetune"]
    assert {r["sha256"] for r in ft["logs"]} == {sha256_file(p) for p in logs}
    assert [r["split"] for r in ft["logs"]] == ["train", "train", "held-out"]
    for table in (ft["table2_before"], ft["table2_after"]):
        assert set(table) == {"past", "current"} and all(math.isfinite(v) for pair in table.values() for v in pair)
    assert float(lines["finetune_current_err_before"]) == pytest.approx(ft["table2_before"]["current"][0], abs=0.006)
    assert m.training_config["finetune"]["table2_after"] == ft["table2_after"]
    card = (out / "MODEL_CARD.md").read_text()
    assert "## Fine-tuning (mavrl finetune)" in card and "Fine-tuned from `parent`" in card
    assert all(r["sha256"] in card for r in ft["logs"])
    assert (out / "finetune_reconstruction.png").stat().st_size > 1000
    # The policy is the parent's, to the byte, and its ONNX graph computes the same actions.
    assert (out / "torch" / "policy.pt").read_bytes() == (parent_model / "torch" / "policy.pt").read_bytes()
    rng = np.random.default_rng(0)
    feeds = {"z_t": rng.normal(size=(1, 256)).astype(np.float32), "x_t": rng.normal(size=(1, 7)).astype(np.float32)}
    acts = [ort.InferenceSession(str(d / "policy.onnx"), providers=["CPUExecutionProvider"]).run(None, feeds)[0]
            for d in (parent_model, out)]
    np.testing.assert_array_equal(acts[0], acts[1])
    # The exported encoder and LSTM are the stages' best weights.
    import torch

    for f, stage in (("vae.pt", "stage1_vae"), ("memory.pt", "stage2_memory")):
        a, b = torch.load(out / "torch" / f, weights_only=True), torch.load(run / stage / f, weights_only=True)
        assert all(torch.equal(a[k], b[k]) for k in a)
    # A second run into the same run dir needs --resume; the output needs --overwrite.
    rc = main(["finetune", "--logs", *map(str, logs), "--model", str(parent_model), "--out", str(out), "--run-dir", str(run),
               "--preset", "tiny", "--no-progress"])
    assert rc == 1 and "exists and is not empty" in capsys.readouterr().err
    rc = main(["finetune", "--logs", *map(str, logs), "--model", str(parent_model), "--out", str(tmp_path / "other"),
               "--run-dir", str(run), "--preset", "tiny", "--no-progress"])
    assert rc == 1 and "pass --resume" in capsys.readouterr().err
    rc = main(["finetune", "--logs", str(tmp_path / "nope.mcap"), str(logs[0]), "--model", str(parent_model), "--out",
               str(tmp_path / "x"), "--run-dir", str(tmp_path / "run2"), "--preset", "tiny", "--no-progress"])
    assert rc == 1 and "nope.mcap: no such flight log" in capsys.readouterr().err
    with pytest.raises(FinetuneError, match="the run being resumed used other logs"):
        run_finetune([logs[2], logs[0]], parent_model, tmp_path / "out1", run_dir=run, cfg=tiny(), resume=True,
                     progress=False, print_fn=lambda _m: None)


def test_stage_resumes_from_its_checkpoint(logs, tmp_path):
    from mavrl_deploy.learning.checkpoint import load_checkpoint, make_random_checkpoint
    from mavrl_deploy.learning.finetune.logs import load_flight_logs, split_flights
    from mavrl_deploy.learning.finetune.packing import pack
    from mavrl_deploy.learning.finetune.stages import finetune_vae
    from mavrl_deploy.learning.runio import read_csv

    vae, _, _, _ = load_checkpoint(make_random_checkpoint(tmp_path / "ckpt", seed=1))
    train, val = (pack(s) for s in split_flights(load_flight_logs(logs[1:], spec(), 7, tiny(), warn=lambda _m: None), 0.3))
    stage = tmp_path / "stage1_vae"
    said: list[str] = []
    first = finetune_vae(vae, train, val.images[:8], tiny(vae_max_batches=2, vae_patience=10), stage, said.append)
    assert first["batches"] == 2
    (stage / "DONE").unlink()              # as if the process had been killed after its last checkpoint
    second = finetune_vae(vae, train, val.images[:8], tiny(vae_max_batches=4, vae_patience=10), stage, said.append)
    assert any("resumed at batch 2" in s for s in said), said
    assert second["batches"] == 4
    assert [r["batches"] for r in read_csv(stage / "progress.csv")] == [2.0, 4.0]
    # A finished stage is not run again.
    third = finetune_vae(vae, train, val.images[:8], tiny(vae_max_batches=8), stage, said.append)
    assert third == json.loads((stage / "DONE").read_text())
