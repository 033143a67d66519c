"""tick_gate.py: the flight loop's background threads work between ticks; the flight log's writer obeys it."""

import threading
import time

from mavrl_deploy.clock import MonotonicClock
from mavrl_deploy.flightlog.reader import FlightLogReader
from mavrl_deploy.flightlog.writer import FlightLogWriter
from mavrl_deploy.tick_gate import TickGate


def _waiter(gate: TickGate, need_s: float = 0.0):
    result: list[tuple[bool, float]] = []
    t = threading.Thread(target=lambda: result.append((gate.wait(need_s), time.monotonic())), daemon=True)
    t.start()
    return t, result


def test_an_open_gate_never_waits():
    gate = TickGate(max_wait_s=5.0)
    t0 = time.monotonic()
    assert gate.wait() and gate.wait(0.5)        # nobody said when the next tick is: any slack will do
    assert time.monotonic() - t0 < 0.5 and gate.waits_given_up == 0


def test_a_closed_gate_holds_a_waiter_until_the_tick_ends():
    gate = TickGate(max_wait_s=5.0)
    gate.close()
    t, result = _waiter(gate)
    time.sleep(0.1)
    assert not result, "the waiter ran during the tick"
    t_open = time.monotonic()
    gate.open()
    t.join(2.0)
    assert result and result[0][0] and result[0][1] >= t_open


def test_a_waiter_gives_up_after_max_wait_and_works_anyway():
    gate = TickGate(max_wait_s=0.05)
    gate.close()
    t0 = time.monotonic()
    assert gate.wait() is False
    assert time.monotonic() - t0 >= 0.05 and gate.waits_given_up == 1


def test_too_little_slack_waits_for_the_next_opening():
    gate = TickGate(max_wait_s=5.0)
    gate.open(next_close_s=time.monotonic() + 0.002)      # 2 ms to the next tick; the frame needs 50 ms
    t, result = _waiter(gate, need_s=0.05)
    time.sleep(0.1)
    assert not result, "the waiter started a 50 ms job 2 ms before a tick"
    gate.close()
    gate.open(next_close_s=time.monotonic() + 1.0)
    t.join(2.0)
    assert result and result[0][0]


def test_the_flight_log_writes_between_ticks_only(tmp_path):
    clock = MonotonicClock()
    gate = TickGate(max_wait_s=10.0)
    log = FlightLogWriter(tmp_path / "gate.mcap", clock)
    log.yield_to(gate)
    try:
        gate.close()
        for i in range(20):
            log.log_text(clock.now(), f"record {i}")
        time.sleep(0.2)
        assert log.stats().written == 0, "the writer thread worked while the loop ticked"
        gate.open()
        deadline = time.monotonic() + 5.0
        while log.stats().written < 20 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert log.stats().written >= 20
    finally:
        log.close()
    with FlightLogReader(tmp_path / "gate.mcap") as reader:
        assert reader.summary().complete
