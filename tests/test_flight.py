"""The flight loop (mavrl_deploy/flight/) against the lockstep sim over real UDP, with real ONNX Runtime and MCAP.

The models: training may not have produced models/default yet, so the tests export their own through the
real export path (learning.checkpoint + learning.export): a GOAL-SEEKING model whose VAE and LSTM are random
but whose actor is set by hand to a proportional controller on x_t (forward acceleration from the goal
distance and speed, altitude from d_z and v_z, yaw rate from beta' - psi; depth is ignored, z_t weights
are zero). On an obstacle-free map with the goal straight ahead of the take-off heading that model reaches
the goal BY CONSTRUCTION, so a test can require arrival and still test the whole plumbing (ONNX Runtime,
x_t, MPC, setpoints, supervisor). `corrupt_model` derives from it a model whose action is NaN whenever the goal is
more than ~0.65 m away (finite on the loader's neutral warm-up, x_t = 0), for the NaN failsafe.

Helpers here are imported by test_failsafes.py, test_notify.py and test_dryrun.py (module-level names
without a test_ prefix, so pytest does not collect them twice).
"""

from __future__ import annotations

import dataclasses
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from mavrl_deploy.config import DroneConfig, load_sim_config
from mavrl_deploy.flightlog.format import MPC_SETPOINT_KINDS
from mavrl_deploy.flightlog.reader import FlightLogReader
from mavrl_deploy.flightlog.schemas import TOPICS

# 212x120 keeps the D435i's 848x480 aspect and field of view at 1/16 of the pixels: the lockstep renders
# every frame in the test's thread, and the stock camera would cost ~30 ms a frame on this machine.
SMALL_CAMERA = {"width_px": 212, "height_px": 120, "fx_px": 106.0, "fy_px": 106.0, "cx_px": 106.0, "cy_px": 60.0}
NAN_LOG_D_HOR = 0.5      # x_t[0] = ln(d_hor + 1) above this -> NaN action (d_hor > 0.65 m)


# The autopilots every mission test flies: the simulated PX4, and the simulated ArduCopter in both companion modes.
AUTOPILOTS = (("px4", None), ("ardupilot", "GUIDED"), ("ardupilot", "GUIDED_NOGPS"))


def with_autopilot(cfg: DroneConfig, autopilot: str, ardupilot_mode: str | None = None) -> DroneConfig:
    """cfg flown against `autopilot` ("px4" or "ardupilot", the sim taken from [mavlink] autopilot)."""
    from mavrl_deploy.commands.dryrun_cmd import with_autopilot as replace_autopilot

    return replace_autopilot(cfg, autopilot, ardupilot_mode)


def small_config(**safety) -> DroneConfig:
    """calibration/sim.toml with the small camera, a short hover, and any safety overrides."""
    base = load_sim_config()
    return dataclasses.replace(
        base, camera=dataclasses.replace(base.camera, **SMALL_CAMERA),
        safety=dataclasses.replace(base.safety, **{"hover_s": 0.5, **safety}))


def goal_seeking_checkpoint(directory: Path, seed: int = 0) -> Path:
    """A checkpoint with random VAE/LSTM and the hand-set proportional actor of the module docstring."""
    import torch

    from mavrl_deploy.learning.actor_critic import DeterministicActor
    from mavrl_deploy.learning.checkpoint import load_checkpoint, make_random_checkpoint, save_checkpoint
    from mavrl_deploy.observation import XT_FIELDS

    vae, memory, _, _ = load_checkpoint(make_random_checkpoint(directory / "random", seed=seed))
    actor = DeterministicActor()
    z = actor.obs_dim - len(XT_FIELDS)
    col = {name: z + k for k, name in enumerate(XT_FIELDS)}
    rows = [  # unit action k = tanh(row_k . obs): forward accel, lateral accel, up accel, yaw rate
        {col["log_d_hor"]: 0.6, col["v_hor_m_s"]: -0.6},
        {},
        {col["d_z_m"]: 1.5, col["v_z_m_s"]: -1.5},
        {col["beta_prime_rad"]: 2.0, col["psi_rad"]: -2.0},
    ]
    with torch.no_grad():
        l1, l2 = actor.pi_net[0], actor.pi_net[2]
        for m in (l1, l2, actor.action_net):
            m.weight.zero_()
            m.bias.zero_()
        for k, row in enumerate(rows):     # relu(+L) - relu(-L) = L through the two ReLU layers
            for c, w in row.items():
                l1.weight[2 * k, c] = w
                l1.weight[2 * k + 1, c] = -w
            for u in (2 * k, 2 * k + 1):
                l2.weight[u, u] = 1.0
            actor.action_net.weight[k, 2 * k] = 1.0
            actor.action_net.weight[k, 2 * k + 1] = -1.0
    return save_checkpoint(directory / "goal_seeking", vae, memory, actor,
                           {"training": {"kind": "goal-seeking test actor (tests/test_flight.py)"}})


def _add_nan_term(src: Path, dst: Path, graph_file: str, output: str, initializers: list, excess_nodes: list) -> Path:
    """Copy of model folder `src` whose `graph_file` adds sqrt(-relu(nan_excess)) to `output`: NaN where the
    `excess_nodes` (which end in "nan_excess") give a positive value, -0 elsewhere; re-hashed so it loads."""
    import onnx
    from onnx import helper

    from mavrl_deploy.manifest import hash_folder, read_manifest, write_manifest

    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst)
    path = dst / graph_file
    model = onnx.load(path)
    g = model.graph
    producer = next(n for n in g.node if output in n.output)
    producer.output[list(producer.output).index(output)] = f"{output}_clean"
    g.initializer.extend(initializers)
    g.node.extend([
        *excess_nodes,
        helper.make_node("Relu", ["nan_excess"], ["nan_pos"]),
        helper.make_node("Neg", ["nan_pos"], ["nan_neg"]),
        helper.make_node("Sqrt", ["nan_neg"], ["nan_term"]),
        helper.make_node("Add", [f"{output}_clean", "nan_term"], [output]),
    ])
    onnx.checker.check_model(model)
    path.chmod(0o644)
    onnx.save(model, path)
    m = read_manifest(dst)
    write_manifest(dst, dataclasses.replace(m, files=hash_folder(dst)))
    return dst


def corrupt_model(src: Path, dst: Path) -> Path:
    """Copy of model folder `src` whose policy.onnx adds sqrt(-relu(x_t[0] - 0.5)) to the action: NaN while the
    goal is over 0.65 m away, finite (-0) on the loader's zero warm-up input; the manifest is re-hashed so it loads."""
    import onnx
    from onnx import helper

    return _add_nan_term(src, dst, "policy.onnx", "action", [
        helper.make_tensor("nan_starts", onnx.TensorProto.INT64, [1], [0]),
        helper.make_tensor("nan_ends", onnx.TensorProto.INT64, [1], [1]),
        helper.make_tensor("nan_axes", onnx.TensorProto.INT64, [1], [1]),
        helper.make_tensor("nan_speed", onnx.TensorProto.FLOAT, [1], [NAN_LOG_D_HOR]),
    ], [
        helper.make_node("Slice", ["x_t", "nan_starts", "nan_ends", "nan_axes"], ["nan_v"]),
        helper.make_node("Sub", ["nan_v", "nan_speed"], ["nan_excess"]),
    ])


NAN_ENCODER_MAX_PIXEL = 200.0  # an image whose brightest (farthest) pixel is above this -> NaN code


def corrupt_encoder(src: Path, dst: Path) -> Path:
    """Copy of model folder `src` whose encoder.onnx adds sqrt(-relu(max(depth_u8) - 200)) to z_vae: NaN on any
    image that sees something far (every flight image: the sky reads 255), finite (-0) on the loader's uniform
    mid-range warm-up image; the manifest is re-hashed so it loads."""
    import onnx
    from onnx import helper

    return _add_nan_term(src, dst, "encoder.onnx", "z_vae", [
        helper.make_tensor("nan_max_pixel", onnx.TensorProto.FLOAT, [], [NAN_ENCODER_MAX_PIXEL]),
    ], [
        helper.make_node("Cast", ["depth_u8"], ["nan_depth"], to=onnx.TensorProto.FLOAT),
        helper.make_node("ReduceMax", ["nan_depth"], ["nan_far"], keepdims=0),
        helper.make_node("Sub", ["nan_far", "nan_max_pixel"], ["nan_excess"]),
    ])


def build_models(base: Path) -> dict[str, Path]:
    """{'goal': goal-seeking model folder, 'nan': its copy with a NaN action, 'nan_encoder': its copy with a NaN
    code}, built once per test session under base."""
    from mavrl_deploy.learning.export import export_model

    goal, nan, nan_encoder = base / "goal_model", base / "nan_model", base / "nan_encoder_model"
    if not (goal / "manifest.json").is_file():
        ckpt = goal_seeking_checkpoint(base / "ckpt")
        export_model(ckpt, goal, n_sequences=1, steps=20, fused="never", log=lambda *a, **k: None, overwrite=True)
    if not (nan / "manifest.json").is_file():
        corrupt_model(goal, nan)
    if not (nan_encoder / "manifest.json").is_file():
        corrupt_encoder(goal, nan_encoder)
    return {"goal": goal, "nan": nan, "nan_encoder": nan_encoder}


def mission_goal(world, cfg: DroneConfig, ahead_m: float = 3.0) -> np.ndarray:
    """A goal ahead_m east of the take-off point (the sim starts at yaw 0 = facing east) at mission altitude."""
    s = world.start_enu_m
    return np.array([s[0] + ahead_m, s[1], cfg.flight.mission_altitude_m])


def load_parts(cfg: DroneConfig, model_dir: Path):
    from mavrl_deploy.dryrun import load_policy_and_mpc

    return load_policy_and_mpc(cfg, model_dir)


@pytest.fixture(scope="session")
def flight_models(tmp_path_factory) -> dict[str, Path]:
    return build_models(tmp_path_factory.getbasetemp() / "flight-models")


@pytest.fixture(scope="module")
def empty_world():
    from sim_bridge.world.generator import generate_world

    return generate_world(1, obstacle_free=True)


# --- tests ------------------------------------------------------------------------------------------


@pytest.mark.integration
@pytest.mark.parametrize("autopilot", AUTOPILOTS, ids=lambda a: "-".join(x for x in a if x))
def test_lockstep_mission_takeoff_goal_land_and_log(flight_models, empty_world, tmp_path, autopilot):
    """The same mission on the simulated PX4 and ArduCopter (GUIDED, GUIDED_NOGPS). On ArduCopter: it lifts off (position
    targets are ignored while landed, and it would disarm after DISARM_DELAY), holds the mission altitude in the
    climb-rate field, never leans past ANGLE_MAX, logs the thrust field sent, and is never taken for the GCS."""
    from mavrl_deploy.dryrun import fly_lockstep
    from mavrl_deploy.dryrun_report import summarize
    from mavrl_deploy.records import Phase

    cfg = with_autopilot(small_config(), *autopilot)
    policy, mpc = load_parts(cfg, flight_models["goal"])
    goal = mission_goal(empty_world, cfg)
    avoid_up_m: list[float] = []

    def altitude(loop, sim, t_s):
        if loop.phase == Phase.AVOID:
            avoid_up_m.append(float(sim.state.pos_enu_m[2]))

    f = fly_lockstep(cfg, empty_world, goal, policy, mpc, tmp_path / "flight.mcap", hooks=(altitude,), max_sim_s=60.0)
    r = f.result
    assert r.phase == Phase.DONE, [str(e) for e in r.events]
    assert list(dict.fromkeys(r.phases_visited)) == ["preflight", "arm", "takeoff", "avoid", "goal_reached", "hover",
                                                     "land", "done"]
    assert f.sim.crash is None and not f.sim.autopilot.armed
    assert f.sim.state.pos_enu_m[2] < 0.05
    s = summarize(r, empty_world, goal, cfg.airframe.radius_m)
    assert s.outcome == "arrived"
    ev = {e.code: e for e in r.events}
    # Setpoints at the configured rate during the avoid phase (lockstep: sim time is the loop's clock).
    avoid_s = ev["goal_reached"].t_s - ev["takeoff_done"].t_s
    with FlightLogReader(tmp_path / "flight.mcap") as reader:
        msgs = list(reader.messages(["/setpoint", "/supervisor/event", "/x_t", "/action", "/mpc"]))
        summary = reader.summary()
    rate_sp = [m for m in msgs if m.topic == "/setpoint" and m.payload["kind"] in MPC_SETPOINT_KINDS
               and ev["takeoff_done"].t_s < m.payload["t_s"] < ev["goal_reached"].t_s]
    assert len(rate_sp) / avoid_s == pytest.approx(cfg.flight.setpoint_rate_hz, rel=0.05)
    assert all(m.payload["sent"] for m in rate_sp)
    # The policy ran every 0.1 s on the image's time and its x_t points at the goal.
    xt = [m for m in msgs if m.topic == "/x_t"]
    assert len(xt) / avoid_s == pytest.approx(1.0 / cfg.flight.policy_period_s, rel=0.25)
    assert all(abs(m.payload["x_t"][2]) < 0.3 for m in xt)            # beta' ~ 0: the goal is east
    # Every topic of the log format is there, and every supervisor transition with its reason.
    assert set(TOPICS) <= set(summary.topics), set(TOPICS) - set(summary.topics)
    logged = [m.payload["code"] for m in msgs if m.topic == "/supervisor/event"]
    assert logged == [e.code for e in r.events]
    assert summary.complete
    if autopilot[0] == "ardupilot":
        ap = f.sim.autopilot
        assert ap.disarm_reasons == ["LANDED"]                  # landed in LAND, never DISARMDELAY on the ground
        assert ap.lean_over_limit == 0 and ap.attitude_targets > 0
        assert ap.gcs_heartbeats == 0
        up = np.array(avoid_up_m) - cfg.flight.mission_altitude_m
        assert abs(float(np.mean(up))) < 0.3 and float(np.max(np.abs(up))) < 0.6, (np.mean(up), np.max(np.abs(up)))
        assert all(m.payload["thrust_field"] is not None for m in rate_sp)


@pytest.mark.integration
def test_arming_streams_setpoints_first_and_abort_lands(flight_models, empty_world, tmp_path):
    """docs/px4.md: setpoints stream ~1.5 s before OFFBOARD + arm; an abort mid-avoid lands (SIGTERM's path)."""
    from mavrl_deploy.dryrun import fly_lockstep
    from mavrl_deploy.records import Phase

    cfg = small_config()
    policy, mpc = load_parts(cfg, flight_models["goal"])
    goal = mission_goal(empty_world, cfg, ahead_m=15.0)
    modes: list[tuple[float, str]] = []

    def hook(loop, sim, t):
        tm = loop.link.telemetry
        if tm is not None and (not modes or modes[-1][1] != tm.mode.name):
            modes.append((t, tm.mode.name))
        if loop.phase == Phase.AVOID and t > loop.supervisor.events[-1].t_s + 1.0:
            loop.request_abort("SIGTERM")

    f = fly_lockstep(cfg, empty_world, goal, policy, mpc, tmp_path / "abort.mcap", hooks=(hook,), max_sim_s=60.0)
    codes = f.result.event_codes()
    assert f.result.phase == Phase.DONE and "abort_requested" in codes, codes
    assert f.sim.crash is None and f.sim.state.pos_enu_m[2] < 0.05
    with FlightLogReader(tmp_path / "abort.mcap") as reader:
        sps = [m.payload for m in reader.messages(["/setpoint"])]
    first_sp = sps[0]["t_s"]
    t_offboard = next(t for t, name in modes if name == "OFFBOARD")
    assert t_offboard - first_sp >= 1.4
    # Streaming went on without a gap > 2 ticks until the land mode took over.
    t_land = next(t for t, name in modes if name == "AUTO.LAND")
    times = np.array([p["t_s"] for p in sps if p["t_s"] < t_land - 0.1])
    assert np.max(np.diff(times)) <= 2.5 / cfg.flight.setpoint_rate_hz


def test_speed_limit_pushes_back(flight_models):
    """Above flight.max_speed_m_s the forward acceleration along the velocity becomes a brake."""
    from mavrl_deploy.flight.guards import SPEED_LIMIT_DECEL_M_S2, speed_limited_action
    from mavrl_deploy.records import PolicyAction

    cfg = small_config()
    action = PolicyAction(np.array([4.0, 0.0, 0.0]), 0.1)
    est = type("E", (), {"vel_enu_m_s": np.array([0.0, 7.0, 0.0]), "yaw_enu_rad": math.pi / 2})()
    a = speed_limited_action(action, est, cfg.flight.max_speed_m_s)
    assert a.accel_heading_m_s2[0] == pytest.approx(-SPEED_LIMIT_DECEL_M_S2)
    assert a.accel_heading_m_s2[1] == pytest.approx(0.0, abs=1e-9) and a.yaw_rate_rad_s == 0.1
    est.vel_enu_m_s = np.array([0.0, 2.0, 0.0])
    assert speed_limited_action(action, est, cfg.flight.max_speed_m_s) is action


def test_goal_must_be_finite(flight_models):
    from mavrl_deploy.flight.stack import build_stack

    with pytest.raises(ValueError, match="goal_enu_m"):
        build_stack(small_config(), link=None, depth_source=None, policy=type("P", (), {"depth_spec": None})(), mpc=None,
                    log=None, clock=type("C", (), {"now": lambda self: 0.0})(), goal_enu_m=[1.0, math.nan, 2.0])


def test_takeoff_turns_towards_the_goal():
    """Training starts within +-45 deg of the goal's bearing (sim_bridge/env.py), so the take-off yaws to face it."""
    from mavrl_deploy.flight.actuate import Actuator
    from mavrl_deploy.flight.stats import LoopCounters
    from mavrl_deploy.mavlink.dialects import make_dialect
    from mavrl_deploy.records import Phase
    from mavrl_deploy.supervisor_io import Action, Directive

    cfg = small_config()

    class Recorder:
        def __init__(self):
            self.sent = []
            self.dialect = make_dialect("px4", cfg.mavlink)  # the take-off ramp's position targets (PX4 follows them)

        def send_position_target(self, pos_enu_m, vel_enu_m_s, yaw_enu_rad):
            self.sent.append(yaw_enu_rad)
            return True

        def log_position_setpoint(self, *a, **k):
            return True

    link = Recorder()
    actuator = Actuator(cfg, link, Recorder(), pilot=None, counters=LoopCounters())
    tm = type("T", (), {"pos_enu_m": np.array([1.0, 2.0, 0.0])})()
    for goal, expect in (((1.0, 30.0, 2.5), math.pi / 2), ((-20.0, -19.0, 2.5), -3 * math.pi / 4), ((1.5, 2.0, 2.5), 0.3)):
        actuator.enter_phase(Phase.TAKEOFF, 0.0)        # each take-off (or resumed one) starts its ramp afresh
        for now in (0.0, 0.5):
            actuator.execute(Directive(Action.TAKEOFF, np.array([1.0, 2.0, 2.5]), 0.3), now, tm, None, np.array(goal))
        assert link.sent[-2:] == [pytest.approx(expect)] * 2, goal     # the goal overhead: the supervisor's yaw
