"""`--live`: the flight log's channels on a Foxglove WebSocket, as written: a lockstep flight with the live view
as the log's sink and a client subscribed to everything (websockets, protocol foxglove.sdk.v1)."""

from __future__ import annotations

import json

import pytest
from test_flight import build_models, load_parts, mission_goal, small_config

from mavrl_deploy.flightlog.reader import FlightLogReader
from mavrl_deploy.viz.live import LiveView, check_port
from mavrl_deploy.viz.ws_client import SubscribeAllClient

pytestmark = [pytest.mark.integration, pytest.mark.slow]


@pytest.fixture(scope="session")
def flight_models(tmp_path_factory):
    return build_models(tmp_path_factory.getbasetemp() / "flight-models")


def is_subsequence(part: list[bytes], whole: list[bytes]) -> bool:
    it = iter(whole)
    return all(any(p == w for w in it) for p in part)


def test_live_view_serves_the_logs_channels_as_written(flight_models, tmp_path):
    from mavrl_deploy.dryrun import fly_lockstep
    from sim_bridge.world.generator import generate_world

    world = generate_world(3, poisson_radius_m=8.0)
    cfg = small_config()
    policy, mpc = load_parts(cfg, flight_models["goal"])
    view = LiveView(port=0)
    assert view.host == "127.0.0.1"
    client = SubscribeAllClient(view.url)
    try:
        f = fly_lockstep(cfg, world, mission_goal(world, cfg, 3.0), policy, mpc, tmp_path / "flight.mcap", max_sim_s=40.0,
                         settle_s=0.0, log_sinks=(view,))
    finally:
        stats = view.close()
        client.close()
    with FlightLogReader(f.log_path) as reader:
        logged: dict[str, list[bytes]] = {}
        for topic, _schema, _enc, _t, data in reader.encoded_messages():
            logged.setdefault(topic, []).append(data)
    # every channel of the log is advertised, with the log's schema and encoding
    assert client.topics == set(logged), client.topics ^ set(logged)
    by_topic = {ch["topic"]: ch for ch in client.channels.values()}
    assert by_topic["/tf"]["encoding"] == "protobuf" and by_topic["/tf"]["schemaName"] == "foxglove.FrameTransforms"
    assert by_topic["/telemetry"]["encoding"] == "json"
    # what arrived is what the log holds, in its order (a late subscription or a dropped message only shortens it)
    for topic in ("/tf", "/scene", "/supervisor/event", "/telemetry"):
        got = [data for _t, data in client.messages[topic]]
        assert got and is_subsequence(got, logged[topic]), topic
    events = [json.loads(d)["code"] for _t, d in client.messages["/supervisor/event"]]
    assert "takeoff_done" in events
    assert stats.published + stats.dropped == sum(len(v) for v in logged.values())


def test_live_port_is_checked():
    assert check_port(8765) == 8765
    for bad in (-1, 65536):
        with pytest.raises(ValueError, match="--live port"):
            check_port(bad)
