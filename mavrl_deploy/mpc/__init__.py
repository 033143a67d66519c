"""Embedded MPC: the policy's heading-frame acceleration and yaw rate -> FRD body rates and normalised thrust.

The policy (docs/architecture.md) commands every 0.1 s a kinematic acceleration in the heading frame (yaw-only FLU)
and an ENU yaw rate, as its training kinematics (paper Eq. 3) integrate them. The autopilot wants body rates
and a collective thrust at 50-100 Hz (SET_ATTITUDE_TARGET; the flight loop sends them as an attitude target,
`attitude_target.py`, or as rates with type_mask 128). In the paper the Agilicious
MPC bridges the two; here `AccelMpc` does, on the companion computer's CPU:

- Model: quadrotor with velocity v (world ENU), attitude q (w, x, y, z; body FLU -> world ENU), the
  mass-normalised collective thrust T that follows its command c through the motor lag, and the body rates w
  that follow their command through the autopilot's rate loop (`rate_time_constant_s`, first order); inputs
  c, w_cmd and one slack per stage for the soft tilt limit. Acceleration is R e_z T - g e_z - R D R^T v
  (linear body-frame drag, as `sim_bridge.quadrotor` and most small quads). Position is left out: no cost or
  constraint depends on it (the reference is an acceleration), so it would only add integrator states.
- Cost (Gauss-Newton least squares): acceleration error against the reference rotated to world by the
  current heading; velocity error against the velocity that acceleration implies since the policy step it
  arrived with; yaw rate (psi_dot = (R21 w_y + R22 w_z) / cos^2(pitch)); roll/pitch rate effort; input slew
  (c - T and w_cmd - w: thrust rate and angular acceleration through the lags); the same angular acceleration
  as a share of what the airframe's motors give at hover (`weight_authority`, `airframe_limits.py`); L1 + L2
  on the tilt slack.
- Constraints: thrust and rate bounds (hard), tilt (soft, `tilt_margin_deg` inside the airframe limit), torque
  authority (hard, every stage: the roll plus pitch angular acceleration the rate loop will ask for stays
  within a share of the motors' headroom around the planned thrust, from `[airframe]` thrust, arm length and
  inertia or a measured max angular acceleration); the reference itself is first clipped to what thrust and
  tilt allow (`shape_reference`).
- Solver: multiple shooting on a grid whose first interval is short (`first_step_s`, the next 10 ms ticks)
  and whose later ones grow to fill `horizon_s` (RK4 with the lags solved exactly); one real-time-iteration
  SQP step per tick (Diehl's RTI: linearise at the previous solution shifted in time, solve one QP, apply the
  first input) with HPIPM, a structured Riccati interior point QP solver that ships with CasADi. The whole
  tick (stage linearisation, QP assembly, HPIPM, update) is one CasADi function, generated as C and compiled
  once into a cache keyed by a hash of the problem; without a compiler it runs in CasADi's interpreter.
- Fallback: if the state is unusable, the QP fails, the solution is not finite or the solve misses its
  deadline, `geometric_command` (thrust direction from desired acceleration plus gravity and drag, body
  rates from the tilt error, yaw rate fed forward) gives the command; each event is counted and logged.

Output: `RateThrustCommand` with FRD body rates and thrust 0..1 through the airframe's thrust curve
(`thrust_newton_to_norm`: the quadratic through (0, 0), hover_thrust -> weight and 1 -> thrust_to_weight,
PX4's MPC_THR_HOVER convention, the same curve `sim_bridge.quadrotor` flies).

Files: `layout` (state, input and parameter layout), `records`, `limits` (thrust curve, bounds), `reference`
(reference shaping), `fallback` (the geometric command), `problem` (the CasADi problem), `codegen` (C code,
the compiled cache, ctypes), `controller` (`AccelMpc`). The IPOPT reference solution lives in
bench/ipopt_reference.py (the benchmark's baseline and a test's check).
"""
