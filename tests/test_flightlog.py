"""mavrl_deploy/flightlog/: real MCAP files, read back with mcap's own readers and ours; a writer process killed with SIGKILL,
a writer hitting a file-size limit and /dev/full, and empty, truncated and corrupted files."""

from __future__ import annotations

import json
import math
import os
import struct
import subprocess
import sys
import textwrap
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO_ROOT
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader

from mavrl_deploy.clock import ManualClock
from mavrl_deploy.config import LoggingConfig
from mavrl_deploy.estimator import StateEstimate
from mavrl_deploy.flightlog.format import FlightLogError
from mavrl_deploy.flightlog.reader import FlightLogReader
from mavrl_deploy.flightlog.schemas import SCHEMAS, TOPICS
from mavrl_deploy.flightlog.writer import FlightLogWriter
from mavrl_deploy.mavlink.modes import LandedState, decode_mode
from mavrl_deploy.mavlink.telemetry import Telemetry
from mavrl_deploy.records import D435I_640X480, D435I_848X480, DepthFrame, Phase, PolicyAction, RateThrustCommand, SupervisorEvent

CFG = replace(LoggingConfig(), depth_rate_hz=30.0, recon_rate_hz=10.0)


def _depth(seq: int, stamp: float, k=D435I_848X480) -> DepthFrame:
    img = ((np.arange(k.height_px * k.width_px, dtype=np.uint32).reshape(k.height_px, k.width_px) * 7 + seq * 13)
           % 12000).astype(np.uint16)
    img[::17, ::5] = 0                                          # no-return pixels
    return DepthFrame(img, stamp, seq, k)


def _telemetry(t: float) -> Telemetry:
    return Telemetry(t_s=t, recv_t_s=t + 0.003, stamp_boot_s=t - 5.0, pos_t_s=t, att_t_s=t, pos_enu_m=np.array([t, 2.0, 3.0]),
                     vel_enu_m_s=np.array([1.0, 0.0, np.nan]), q_enu_flu=np.array([1.0, 0.0, 0.0, 0.0]),
                     rates_flu_rad_s=np.zeros(3), armed=True, mode=decode_mode("px4", 6 << 16),
                     landed_state=LandedState.IN_AIR, system_status=4, battery_v=15.9, battery_pct=math.nan,
                     home_valid=True, home_enu_m=np.zeros(3), autopilot="px4", reset_counter=3)


def _state(t: float) -> StateEstimate:
    return StateEstimate(t, np.array([t, 0.0, 2.5]), np.array([1.0, 0.0, 0.0]), np.zeros(3), np.array([1.0, 0, 0, 0]),
                         np.zeros(3), np.full(3, 0.01), np.full(3, 0.02), 0.01, 0.0, False)


def _write_flight(path: Path, seconds: float = 1.0, cfg: LoggingConfig = CFG, threaded: bool = True) -> FlightLogWriter:
    """A short flight at 100 Hz with every topic; returns the (closed) writer."""
    clock = ManualClock(50.0)
    w = FlightLogWriter(path, clock, cfg, metadata={"drone": "sim-5inch", "model_sha256": "ab12"}, threaded=threaded)
    for i in range(int(seconds * 100)):
        clock.advance(0.01)
        t = clock.now()
        w.log_telemetry(_telemetry(t))
        w.log_setpoint(RateThrustCommand(np.array([0.1, -0.2, 0.3]), 0.55, t), thrust_field=0.55)
        w.log_mpc(t, [0.1, -0.2, 0.3], 0.55, solve_ms=1.2, ok=True, fallback=False, status="Solve_Succeeded", cost=3.5)
        w.log_loop_timing(t, tick_ms=1.5, overrun_ms=0.0, overruns=0, policy_ms=0.9)
        if i % 4 == 0:
            w.log_depth(_depth(i // 4, t - 0.04))
        if i % 10 == 0:
            w.log_state(_state(t))
            w.log_observation(t, np.array([1.0, 2.0, 0.1, -0.5, 0.0, 0.2, math.nan]))
            w.log_action(t, PolicyAction(np.array([3.0, -1.0, 0.2]), 0.4), raw=np.array([0.75, -0.25, 0.2, 0.67]))
            w.log_network_input(t, np.full((256, 256), i % 256, dtype=np.uint8))
            w.log_reconstruction(t, np.zeros((3, 64, 64), dtype=np.uint8))
            w.log_link_stats(t, {"bad_data": i, "foreign_system_ids": [77]})
        if i == 50:
            w.log_event(SupervisorEvent(t, Phase.AVOID, Phase.BRAKE, "depth_stale", "no depth frame for 0.35 s"))
            w.log_text(t, "hello")
    w.close()
    return w


def test_a_flush_puts_what_was_logged_on_disk_before_close(tmp_path):
    """The first record after flush_period_s flushes the file: everything logged so far reads back from the open
    file (what a SIGKILL would leave), counted in stats().flushes."""
    path = tmp_path / "open.mcap"
    clock = ManualClock(50.0)
    w = FlightLogWriter(path, clock, replace(CFG, flush_period_s=0.05), threaded=False)
    try:
        w.log_text(clock.now(), "before the period")
        time.sleep(0.1)
        w.log_text(clock.now(), "after the period")
        assert w.stats().flushes >= 1
        with FlightLogReader(path) as r:
            texts = [m.payload["message"] for m in r.messages(["/log"])]
            assert not r.complete, "no footer yet: the writer is still open"
        assert texts == ["before the period", "after the period"]
    finally:
        w.close()


def _check_against_schema(payload: dict, schema: dict, where: str) -> None:
    """A small structural JSON-schema check (keys and primitive types); enough to catch drift."""
    props = schema.get("properties")
    if props is None:
        return
    for key, value in payload.items():
        spec = props.get(key, schema.get("additionalProperties"))
        assert spec is not None, f"{where}: {key} not in the schema"
        types = spec.get("type")
        types = types if isinstance(types, list) else [types]
        ok = {"number": isinstance(value, (int, float)) and not isinstance(value, bool), "integer": isinstance(value, int),
              "string": isinstance(value, str), "boolean": isinstance(value, bool), "null": value is None,
              "array": isinstance(value, list), "object": isinstance(value, dict), None: True}
        assert any(ok[t] for t in types), f"{where}: {key} = {value!r} is not {types}"
        if isinstance(value, dict):
            _check_against_schema(value, spec, f"{where}.{key}")


def test_round_trip_with_mcaps_reader_and_schemas(tmp_path):
    path = tmp_path / "flight.mcap"
    w = _write_flight(path)
    st_ = w.stats()
    assert st_.failure is None and st_.dropped == 0 and st_.lost == 0 and st_.encode_errors == 0
    assert st_.written == st_.queued
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None, "a closed log has the summary and index Foxglove seeks with"
        seen = {}
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            assert TOPICS[channel.topic] == schema.name
            payload = json.loads(message.data)
            _check_against_schema(payload, SCHEMAS[schema.name], channel.topic)
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
    assert set(seen) == set(TOPICS), f"every topic present: missing {set(TOPICS) - set(seen)}"
    assert seen["/telemetry"] == 100 and seen["/depth"] == 25 and seen["/depth/calibration"] == 1


def test_reader_api_for_fine_tuning(tmp_path):
    path = tmp_path / "flight.mcap"
    _write_flight(path)
    with FlightLogReader(path, strict=True) as r:
        frames = list(r.depth_frames())
        assert len(frames) == 25
        for f in frames[:3]:
            np.testing.assert_array_equal(f.depth_mm, _depth(f.seq, f.stamp_s).depth_mm)
            assert f.depth_mm.dtype == np.uint16 and f.intrinsics == D435I_848X480
        assert [f.seq for f in frames] == list(range(25))
        assert frames[1].stamp_s == pytest.approx(50.01)    # logged at 50.05 s, exposed 40 ms earlier
        states = list(r.states())
        assert len(states) == 10 and states[0].pos_enu_m[2] == 2.5
        assert all(a.t_s < b.t_s for a, b in zip(states, states[1:], strict=False))
        tele = list(r.states("/telemetry"))
        assert len(tele) == 100 and math.isnan(tele[0].vel_enu_m_s[2]), "NaN survives as null -> NaN"
        obs = list(r.observations())
        assert len(obs) == 10 and obs[0][1][:6].tolist() == [1.0, 2.0, 0.1, -0.5, 0.0, 0.2] and math.isnan(obs[0][1][6])
        inputs = list(r.network_inputs())
        assert inputs[1][1].shape == (256, 256) and inputs[1][1].dtype == np.uint8 and inputs[1][1][0, 0] == 10
        events = list(r.events())
        assert events == [{"t_s": pytest.approx(50.51), "from_phase": "avoid", "to_phase": "brake", "code": "depth_stale",
                           "reason": "no depth frame for 0.35 s"}]
        times = [m.log_time_s for m in r.messages()]
        assert times == sorted(times), "file order is log-time order"
        summary = r.summary()
        assert summary.complete and not summary.problems and summary.topics["/x_t"] == 10
        assert summary.metadata["mavrl"]["drone"] == "sim-5inch" and "wall_time_utc" in summary.metadata["mavrl"]
        assert summary.duration_s == pytest.approx(0.99, abs=0.02)


def test_depth_is_rate_limited_and_intrinsics_follow_changes(tmp_path):
    clock = ManualClock(0.0)
    w = FlightLogWriter(tmp_path / "d.mcap", clock, replace(LoggingConfig(), depth_rate_hz=10.0), threaded=False)
    logged = [w.log_depth(_depth(i, i / 30.0, D435I_848X480 if i < 45 else D435I_640X480)) for i in range(90)]
    w.close()
    assert 29 <= sum(logged) <= 31, "30 Hz camera, 10 Hz log"
    frames = list(FlightLogReader(tmp_path / "d.mcap").depth_frames())
    assert {f.intrinsics for f in frames} == {D435I_848X480, D435I_640X480}
    assert all(f.depth_mm.shape == (f.intrinsics.height_px, f.intrinsics.width_px) for f in frames)


def test_logging_never_raises_into_the_loop(tmp_path):
    clock = ManualClock(0.0)
    w = FlightLogWriter(tmp_path / "x.mcap", clock, LoggingConfig())
    assert w.log_telemetry(object()) is False                   # a wrong record is refused, not an exception
    assert w.log_state("not a state") is False
    w.write("/unknown/topic", {"a": 1})                        # no such channel: counted on the writer thread
    w.write("/mavlink/stats", lambda: {"x": 1 / 0})            # a payload that fails to build
    w.write("/mavlink/stats", {"x": float("nan"), "arr": np.array([1.0, np.inf])})
    stats = w.close()
    assert stats.dropped == 2 and stats.encode_errors == 2 and stats.written == 1 and stats.failure is None
    assert w.log_observation(1.0, np.zeros(7)) is False and w.stats().dropped == 3, "after close: refused, counted"
    assert w.close().failure is None, "close is idempotent"
    payload = next(FlightLogReader(tmp_path / "x.mcap").messages(["/mavlink/stats"])).payload
    assert payload == {"x": None, "arr": [1.0, None]}


def test_queue_limit_drops_and_counts(tmp_path):
    clock = ManualClock(0.0)
    w = FlightLogWriter(tmp_path / "q.mcap", clock, replace(LoggingConfig(), queue_limit_mb=1.0, depth_rate_hz=30.0))
    results = [w.log_depth(_depth(i, i / 30.0)) for i in range(60)]    # 60 x ~1.1 MB queued at once
    stats = w.close()
    assert not all(results) and stats.dropped > 0 and stats.written + stats.dropped >= 60


def test_cannot_create_is_a_clear_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(FlightLogError, match="cannot create the flight log"):
        FlightLogWriter(blocker / "sub" / "f.mcap", ManualClock(), LoggingConfig())


def test_dev_full_stops_logging_with_a_failure_and_no_exception():
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    clock = ManualClock(0.0)
    w = FlightLogWriter("/dev/full", clock, replace(LoggingConfig(), flush_period_s=0.05))
    for _ in range(200):
        clock.advance(0.01)
        w.log_observation(clock.now(), np.zeros(7))
        time.sleep(0.001)
    stats = w.close()
    assert stats.failure is not None and "No space left on device" in stats.failure and stats.lost > 0


# --- process-level faults ------------------------------------------------------------------------

_CHILD = textwrap.dedent("""
    import resource, signal, sys, time
    import numpy as np
    sys.path.insert(0, {root!r})
    from dataclasses import replace
    from mavrl_deploy.clock import MonotonicClock
    from mavrl_deploy.config import LoggingConfig
    from mavrl_deploy.flightlog.writer import FlightLogWriter
    from mavrl_deploy.records import DepthFrame, D435I_848X480
    mode, path = sys.argv[1], sys.argv[2]
    if mode == "fsize":
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)        # EFBIG instead of a signal past the limit
        resource.setrlimit(resource.RLIMIT_FSIZE, (3_000_000, 3_000_000))
    clock = MonotonicClock()
    w = FlightLogWriter(path, clock, replace(LoggingConfig(), flush_period_s={flush}, depth_rate_hz=10.0))
    img = np.random.default_rng(0).integers(0, 9000, (480, 848), dtype=np.uint16)   # noise: barely compresses
    t_end = clock.now() + {duration}
    i = 0
    while clock.now() < t_end:
        t = clock.now()
        w.write("/loop_timing", {{"t_s": t, "tick_ms": 1.0, "overrun_ms": 0.0, "overruns": i}}, t)
        if i % 10 == 0 and i < 200:           # depth early on only: later, only the periodic flush writes
            w.log_depth(DepthFrame(img, t, i, D435I_848X480))
        if i % 50 == 0:
            print(f"t={{t:.6f}} i={{i}}", flush=True)
        i += 1
        time.sleep(0.002)
    stats = w.close()
    print("STATS", stats.failure, stats.written, stats.lost, stats.dropped, flush=True)
""")


def _spawn(tmp_path: Path, mode: str, duration: float, flush: float = 1.0) -> tuple[subprocess.Popen, Path]:
    script = tmp_path / "child.py"
    script.write_text(_CHILD.format(root=str(REPO_ROOT), flush=flush, duration=duration))
    path = tmp_path / f"{mode}.mcap"
    proc = subprocess.Popen([sys.executable, str(script), mode, str(path)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    return proc, path


@pytest.mark.integration
def test_sigkill_loses_at_most_the_last_flush_period(tmp_path):
    proc, path = _spawn(tmp_path, "kill", duration=30.0, flush=1.0)
    try:
        progress = []
        while len(progress) < 1 or float(progress[-1].split()[0][2:]) - float(progress[0].split()[0][2:]) < 3.0:
            line = proc.stdout.readline()
            assert line, f"child died: {proc.stderr.read()}"
            progress.append(line)
        # flushes come every 1 s from the writer's start: kill just before the 4th, the worst moment
        time.sleep(0.85)
        killed_at = time.monotonic()       # CLOCK_MONOTONIC is shared by the processes of one machine
        proc.kill()                        # SIGKILL: no finally, no close, no flush
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
        proc.stderr.close()
    assert proc.returncode == -9
    # mcap's own non-seeking reader reads chunk by chunk up to the cut, then reports the truncated end
    got = []
    with open(path, "rb") as f:
        with pytest.raises((McapError, struct.error, ValueError)):
            for _, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                got.append((channel.topic, message.log_time * 1e-9))
    assert got and {"/loop_timing", "/depth"} <= {topic for topic, _ in got}
    loss_s = killed_at - max(t for _, t in got)
    assert loss_s < 1.5, f"lost the last {loss_s:.2f} s; expected at most the 1 s flush period (+ scheduling)"
    with FlightLogReader(path) as r:
        recovered = list(r.messages())
        assert len(recovered) == len(got)
        assert r.problems and r.problems[0].kind == "truncated" and not r.complete
        assert all(f.depth_mm.shape == (480, 848) for f in r.depth_frames())


@pytest.mark.integration
def test_file_size_limit_stops_logging_but_not_the_process(tmp_path):
    proc, path = _spawn(tmp_path, "fsize", duration=3.0, flush=0.2)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    stats_line = [line for line in out.splitlines() if line.startswith("STATS")][0]
    assert "File too large" in stats_line, stats_line
    written, lost = int(stats_line.split()[-3]), int(stats_line.split()[-2])
    assert written > 0 and lost > 0
    assert 0 < path.stat().st_size <= 3_000_000
    with FlightLogReader(path) as r:
        assert len(list(r.messages())) > 0 and r.problems[0].kind == "truncated"


# --- damaged files ---------------------------------------------------------------------------------


def test_empty_and_not_mcap_files_raise_clear_errors(tmp_path):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(FlightLogError, match=r"empty\.mcap: empty file \(0 bytes\)"):
        FlightLogReader(empty)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"PK\x03\x04 this is a zip file")
    with pytest.raises(FlightLogError, match="not an MCAP file"):
        FlightLogReader(junk)
    short = tmp_path / "short.mcap"
    short.write_bytes(b"\x89MCA")
    with pytest.raises(FlightLogError, match="too short"):
        FlightLogReader(short)
    with pytest.raises(FlightLogError, match="cannot open"):
        FlightLogReader(tmp_path / "missing.mcap")


@pytest.fixture(scope="module")
def good_log(tmp_path_factory) -> bytes:
    path = tmp_path_factory.mktemp("log") / "good.mcap"
    cfg = replace(CFG, chunk_size_kb=64, depth_rate_hz=5.0)         # many small chunks
    _write_flight(path, seconds=2.0, cfg=cfg, threaded=False)
    return path.read_bytes()


def _count(data: bytes, tmp_path: Path, name: str) -> tuple[int, FlightLogReader]:
    p = tmp_path / name
    p.write_bytes(data)
    r = FlightLogReader(p)
    n = sum(1 for _ in r.messages())
    r.close()
    return n, r


def test_truncated_files_yield_the_complete_chunks(good_log, tmp_path):
    total, r = _count(good_log, tmp_path, "full.mcap")
    assert r.complete and not r.problems
    previous = 0
    for frac in (0.1, 0.3, 0.5, 0.7, 0.9, 0.99):
        n, r = _count(good_log[:int(len(good_log) * frac)], tmp_path, f"cut{frac}.mcap")
        assert previous <= n <= total and r.problems and r.problems[-1].kind == "truncated" and not r.complete
        assert "byte" in str(r.problems[-1])
        previous = n
    assert previous > 0.8 * total


def test_corrupt_chunk_is_skipped_and_reading_resumes(good_log, tmp_path):
    total, _ = _count(good_log, tmp_path, "full.mcap")
    data = bytearray(good_log)
    middle = len(data) // 2
    data[middle:middle + 64] = bytes(64)                             # a damaged sector in the middle
    n, r = _count(bytes(data), tmp_path, "corrupt.mcap")
    assert 0.6 * total < n < total, "lost only the damaged chunk(s)"
    assert any(p.kind == "corrupt" and "resumed" in p.detail for p in r.problems)
    strict = FlightLogReader(tmp_path / "corrupt.mcap", strict=True)
    got = []
    with pytest.raises(FlightLogError, match="corrupt at byte"):
        for m in strict.messages():
            got.append(m)
    assert len(got) == n, "strict mode yields the same messages, then raises"


@settings(max_examples=40, deadline=None)
@given(st.data())
def test_random_damage_never_raises_anything_but_flightlogerror(good_log, tmp_path_factory, data):
    blob = bytearray(good_log)
    cut = data.draw(st.integers(1, len(blob)))
    blob = blob[:cut]
    for _ in range(data.draw(st.integers(0, 4))):
        if len(blob) > 9:
            i = data.draw(st.integers(8, len(blob) - 1))
            blob[i] = data.draw(st.integers(0, 255))
    path = tmp_path_factory.mktemp("fuzz") / "f.mcap"
    path.write_bytes(bytes(blob))
    try:
        r = FlightLogReader(path)
    except FlightLogError:
        return
    with r:
        for m in r.messages():
            assert isinstance(m.payload, (dict, list, str, int, float, type(None)))
        list(r.depth_frames())
        list(r.states())
        list(r.observations())
        r.summary()


# --- the CLI tools ------------------------------------------------------------------------------------


def test_mavrl_log_info_and_export(good_log, tmp_path, capsys):
    from mavrl_deploy.cli import main

    path = tmp_path / "f.mcap"
    path.write_bytes(good_log)
    assert main(["log", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "(complete)" in out and "/telemetry" in out and "drone=sim-5inch" in out
    assert main(["log", "info", "--json", str(path)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["complete"] and info["topics"]["/telemetry"] == 200
    jsonl, npz = tmp_path / "x.jsonl", tmp_path / "d.npz"
    assert main(["log", "export", str(path), "--topic", "/x_t", "--out", str(jsonl), "--depth-npz", str(npz)]) == 0
    lines = [json.loads(line) for line in jsonl.read_text().splitlines()]
    assert len(lines) == 20 and lines[0]["topic"] == "/x_t" and len(lines[0]["payload"]["x_t"]) == 7
    depth = np.load(npz)
    assert depth["depth_mm"].dtype == np.uint16 and depth["depth_mm"].shape[1:] == (480, 848)
    assert len(depth["stamp_s"]) == depth["depth_mm"].shape[0] > 0
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(good_log[: len(good_log) // 2])
    assert main(["log", "info", str(cut)]) == 0
    assert "INCOMPLETE" in capsys.readouterr().out
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert main(["log", "info", str(empty)]) == 1
    assert "empty file (0 bytes)" in capsys.readouterr().err


def test_mpc_result_is_logged_from_the_real_record(tmp_path):
    from mavrl_deploy.mpc.records import MpcResult

    result = MpcResult(RateThrustCommand(np.array([0.1, 0.2, -0.3]), 0.6, 1.0), solve_ms=2.5, used_fallback=True,
                       reason="deadline")
    w = FlightLogWriter(tmp_path / "m.mcap", ManualClock(1.0), LoggingConfig(), threaded=False)
    assert w.log_mpc_result(1.0, result)
    w.close()
    payload = next(FlightLogReader(tmp_path / "m.mcap").messages(["/mpc"])).payload
    assert payload["fallback"] and not payload["ok"] and payload["status"] == "deadline"
    assert payload["rates_frd_rad_s"] == pytest.approx([0.1, 0.2, -0.3]) and payload["solve_ms"] == 2.5


# --- off the flight loop: image encoding, deferred reconstructions, a full disk in flight ------------


def test_images_are_encoded_by_hand_exactly_as_json_would(tmp_path):
    """_raw_image builds the JSON around sliced base64 (GIL-friendly); the bytes parse to what json.dumps would write."""
    import base64

    from mavrl_deploy.flightlog.encoding import raw_image as _raw_image
    from mavrl_deploy.flightlog.format import B64_SLICE_BYTES

    img = _depth(3, 1.25).depth_mm
    assert img.nbytes > 4 * B64_SLICE_BYTES                   # several slices
    payload = json.loads(_raw_image(1.25, img, "16UC1", seq=3))
    assert payload["data"] == base64.b64encode(img.astype("<u2").tobytes()).decode()
    assert {k: payload[k] for k in ("width", "height", "encoding", "step", "seq", "stamp_s", "frame_id")} == {
        "width": 848, "height": 480, "encoding": "16UC1", "step": 1696, "seq": 3, "stamp_s": 1.25,
        "frame_id": "camera_depth_optical"}
    _check_against_schema(payload, SCHEMAS["foxglove.RawImage"], "/depth")
    small = json.loads(_raw_image(math.nan, np.arange(6, dtype=np.uint8).reshape(2, 3), "mono8"))
    assert small["stamp_s"] is None and base64.b64decode(small["data"]) == bytes(range(6))


def test_deferred_reconstruction_runs_on_the_writer_only_when_due(tmp_path):
    clock = ManualClock(0.0)
    w = FlightLogWriter(tmp_path / "r.mcap", clock, replace(LoggingConfig(), recon_rate_hz=2.0))
    calls = []

    def decode(k):
        def run():
            calls.append(k)
            return np.full((3, 8, 8), k, dtype=np.uint8)
        return run

    for i in range(20):                                       # 10 Hz policy steps over 2 s, reconstructions at 2 Hz
        clock.advance(0.1)
        w.log_reconstruction(clock.now(), decode(i))

    def broken():
        raise RuntimeError("decoder failed")

    clock.advance(1.0)
    w.log_reconstruction(clock.now(), broken)
    stats = w.close()
    assert calls == [0, 5, 10, 15]
    assert stats.encode_errors == 1 and stats.failure is None
    with FlightLogReader(tmp_path / "r.mcap") as reader:
        imgs = list(reader.messages(["/reconstruction"]))
    assert len(imgs) == 4 and all(m.payload["width"] == 24 and m.payload["height"] == 8 for m in imgs)


class FillingDisk:
    """The log's file object; once `full` is set its write() raises ENOSPC (the lowest level a full disk shows at)."""

    def __init__(self, f) -> None:
        self._f = f
        self.full = False
        self.refused = 0

    def write(self, data):
        if self.full:
            import errno

            self.refused += 1
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return self._f.write(data)

    def __getattr__(self, name):
        return getattr(self._f, name)


@pytest.mark.slow
@pytest.mark.integration
def test_disk_full_in_flight_stops_logging_with_an_event_and_the_flight_goes_on(tmp_path, tmp_path_factory, monkeypatch):
    import builtins

    from test_failsafes import assert_safe_end, fly_with_fault
    from test_flight import build_models, small_config

    from mavrl_deploy.flightlog import writer as flightlog
    from sim_bridge.world.generator import generate_world

    models = build_models(tmp_path_factory.getbasetemp() / "flight-models")
    files: list[FillingDisk] = []

    def open_log(path, mode="r", *args, **kwargs):
        f = builtins.open(path, mode, *args, **kwargs)
        if "w" in mode and str(path).endswith(".mcap"):
            f = FillingDisk(f)
            files.append(f)
        return f

    monkeypatch.setattr(flightlog, "open", open_log, raising=False)
    cfg = small_config()
    f = fly_with_fault(cfg, generate_world(1, obstacle_free=True), models["goal"], tmp_path,
                       lambda loop, sim, t: setattr(files[0], "full", True), ahead_m=6.0)
    codes = f.result.event_codes()
    assert f.result.phase == Phase.DONE and codes.index("log_stopped") < codes.index("goal_reached"), codes
    ev = next(e for e in f.result.events if e.code == "log_stopped")
    assert "No space left on device" in ev.reason and "flight goes on" in ev.reason
    assert files[0].refused > 0 and f.loop.log.failure is not None
    assert_safe_end(f, "landed")
    # What was flushed before the disk filled reads back: the take-off is in the log, the failure is reported.
    with FlightLogReader(f.log_path) as reader:
        codes_logged = [e["code"] for e in reader.events()]
        summary = reader.summary()
    assert "takeoff_done" in codes_logged and "goal_reached" not in codes_logged
    assert not summary.complete and summary.topics.get("/telemetry", 0) > 0
