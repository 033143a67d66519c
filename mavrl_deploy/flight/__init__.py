"""The flight loop, one file per part of a tick (read loop.py first):

- loop.py: `FlightLoop.tick()` / `run()`; stack.py: `build_stack`, the only way to make one;
- ports.py: the Protocols of its collaborators (link, depth source, policy, MPC, flight log, notifier, clock);
- guards.py: what the loop measures for the supervisor (depth verdict, MPC failure streak, starvation), the speed
  limit; the supervisor (safety.py) makes every flight decision from them;
- actuate.py: a directive -> setpoints and commands; commander.py: arm, take-off, land (and the starved hold) as
  state machines; pilot.py: the policy and the MPC; schedule.py: when the policy steps;
- realtime.py: GIL interval, thread priority, garbage collection, the wait between ticks; service.py: systemd;
- stats.py: `LoopCounters`, the frozen `LoopStats`, `FlightResult`.
"""

from mavrl_deploy.flight.commander import ARM_RETRIES, ARM_RETRY_S, ARM_STREAM_S, LAND_RETRY_S
from mavrl_deploy.flight.guards import SPEED_LIMIT_DECEL_M_S2, StarvationMonitor, speed_limited_action
from mavrl_deploy.flight.loop import FlightLoop
from mavrl_deploy.flight.stack import build_stack
from mavrl_deploy.flight.stats import FlightResult, LoopCounters, LoopStats
from mavrl_deploy.safety import FLOOR_MARGIN_M, MPC_FAIL_TICKS, TELEMETRY_LATE_S
from mavrl_deploy.supervisor_io import COMMANDING

__all__ = ["ARM_RETRIES", "ARM_RETRY_S", "ARM_STREAM_S", "COMMANDING", "FLOOR_MARGIN_M", "FlightLoop", "FlightResult",
           "LAND_RETRY_S", "LoopCounters", "LoopStats", "MPC_FAIL_TICKS", "SPEED_LIMIT_DECEL_M_S2", "StarvationMonitor",
           "TELEMETRY_LATE_S", "build_stack", "speed_limited_action"]
