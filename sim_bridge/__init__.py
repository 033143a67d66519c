"""sim_bridge: what stands in for hardware: obstacle worlds, a depth camera, quadrotor dynamics,
a PX4-like MAVLink autopilot, and the vectorised training environment.

The flight software imports it only for dry-run and benchmarks.
"""
