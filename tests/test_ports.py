"""The flight loop's ports (mavrl_deploy/flight/ports.py) are what the real parts offer: every member a Protocol
names exists on the real link, policies, MPC, flight log, notifier, clocks and depth source (nothing is probed at
run time, so a part missing one would fail in flight, not here)."""

from __future__ import annotations

import dataclasses
import inspect
import typing

import pytest

from mavrl_deploy.clock import ManualClock, MonotonicClock
from mavrl_deploy.config import LoggingConfig, load_sim_config
from mavrl_deploy.flight import ports


def members(protocol) -> set[str]:
    """The names a Protocol declares: its methods, properties and annotated attributes."""
    names = set(typing.get_type_hints(protocol, include_extras=False, localns=vars(ports)).keys()) \
        if protocol.__annotations__ else set()
    names |= {n for n, v in vars(protocol).items() if not n.startswith("_") and (inspect.isfunction(v)
                                                                               or isinstance(v, property))}
    return names


def missing(obj, protocol) -> list[str]:
    """Members absent from obj (looked up statically: a property is not evaluated)."""
    absent = []
    for n in members(protocol):
        try:
            inspect.getattr_static(obj, n)
        except AttributeError:
            absent.append(n)
    return sorted(absent)


@pytest.fixture(scope="module")
def cfg():
    return load_sim_config()


def test_the_real_parts_offer_every_member_of_their_port(cfg, tmp_path):
    from mavrl_deploy.benchmark.reactive import ReactivePolicy
    from mavrl_deploy.dryrun import free_udp_port, load_policy_and_mpc
    from mavrl_deploy.flightlog.writer import FlightLogWriter
    from mavrl_deploy.mavlink.link import MavlinkLink
    from mavrl_deploy.sensors.sim import SimCameraSource
    from mavrl_deploy.systemd_notify import SystemdNotifier

    policy, mpc = load_policy_and_mpc(cfg, cfg.policy.model_dir)
    link = MavlinkLink(dataclasses.replace(cfg.mavlink, url=f"udpin:127.0.0.1:{free_udp_port()}", autopilot="px4"),
                       MonotonicClock())
    log = FlightLogWriter(tmp_path / "ports.mcap", ManualClock(0.0), LoggingConfig(), threaded=False)
    camera = SimCameraSource(f"unix:{tmp_path / 'camera.sock'}", lambda: 0.0)
    try:
        parts = [(link, ports.Link), (link.dialect, ports.Dialect), (link.stats, ports.LinkStats),
                 (policy, ports.Policy), (ReactivePolicy(), ports.Policy), (mpc, ports.Mpc), (log, ports.FlightLog),
                 (log.stats(), ports.LogStats), (SystemdNotifier({}), ports.Notifier), (MonotonicClock(), ports.Clock),
                 (ManualClock(0.0), ports.Clock), (camera, ports.DepthSource)]
        for obj, protocol in parts:
            assert members(protocol), protocol
            assert not missing(obj, protocol), f"{type(obj).__name__} lacks {missing(obj, protocol)} of {protocol.__name__}"
    finally:
        camera.close()
        log.close()
        link.close()
