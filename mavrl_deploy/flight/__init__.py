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
