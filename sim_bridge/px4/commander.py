"""The simulated PX4's commander: arming, mode changes, and what happens after each physics step
(crash, land detection, auto-disarm, offboard-loss failsafe).

`Px4Commander` is a part of `SimAutopilot` (sim_bridge.px4.autopilot), split out so that each file
holds one job; it works on the autopilot's state (mode, armed, params, quad, setpoint, timers) and
speaks through its `statustext`. The `_..._request` methods return a MAV_RESULT and are what the
MAVLink commands and the in-process `arm()` / `disarm()` / `set_mode()` share.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink

from mavrl_deploy.frames import yaw_from_quat_enu_flu
from sim_bridge.px4.land_detector import detect_landing
from sim_bridge.px4.messages import BATTERY_AMPS_PER_NEWTON, BATTERY_IDLE_AMPS
from sim_bridge.px4.modes import (
    LANDED_ON_GROUND,
    LANDED_UNDEFINED,
    MAIN_AUTO,
    MODE_LAND,
    MODE_LOITER,
    MODE_OFFBOARD,
    MODE_POSCTL,
    MODE_TAKEOFF,
    NOT_RESTORED_AFTER_DISARM,
    STATE_ACTIVE,
    STATE_CRITICAL,
    STATE_EMERGENCY,
    STATE_STANDBY,
    STATE_UNINIT,
    SUPPORTED_MODES,
    px4_mode_name,
)


class Px4Commander:
    """Arming and modes with PX4's checks and messages, and the per-step events (see the module docstring)."""

    def arm(self, force: bool = False) -> int:
        """In-process ARM (as MAV_CMD_COMPONENT_ARM_DISARM, same checks); returns the MAV_RESULT."""
        with self._lock:
            return self._arm_request(force)

    def disarm(self, force: bool = False) -> int:
        with self._lock:
            return self._disarm_request(force)

    def set_mode(self, mode: tuple[int, int]) -> int:
        """In-process mode change to PX4 (main, sub) (as DO_SET_MODE, same checks); returns the MAV_RESULT."""
        with self._lock:
            return self._set_mode_request(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, int(mode[0]), int(mode[1]))

    def offboard_signal_ok(self) -> bool:
        """A valid offboard setpoint is no older than COM_OF_LOSS_T (PX4 OffboardChecks)."""
        sp = self._setpoint
        return sp is not None and self.time_s - sp.t_s <= self.params["COM_OF_LOSS_T"]

    def _arm_checks_ok(self) -> bool:
        if self.crash is not None:
            return False
        return self.mode != MODE_OFFBOARD or self.offboard_signal_ok()

    def _arm_request(self, force: bool) -> int:
        if self.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        if self.crash is not None:
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Arming denied: crash detected, reset the simulation")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if not force and not self._arm_checks_ok():
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Arming denied: Resolve system health failures first")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        self.armed = True
        self._armed_at_s = self.time_s
        self._took_off_since_arm = False
        self._vel_int = [0.0, 0.0, 0.0]
        self._hold_pos = None
        self.statustext(mavlink.MAV_SEVERITY_INFO, "Armed by external command")
        return mavlink.MAV_RESULT_ACCEPTED

    def _disarm_request(self, force: bool) -> int:
        if not self.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        if not force and self.landed_state != LANDED_ON_GROUND:
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        self._disarm("Disarmed by external command")
        return mavlink.MAV_RESULT_ACCEPTED

    def _disarm(self, why: str) -> None:
        self.armed = False
        self.failsafe = False
        self.statustext(mavlink.MAV_SEVERITY_INFO, why)
        self._enter_mode(self._mode_after_disarm)

    def _set_mode_request(self, base_mode: int, main: int, sub: int) -> int:
        if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_UNSUPPORTED
        mode = (main, sub if main == MAIN_AUTO else 0)
        if mode == (MAIN_AUTO, 0):
            mode = MODE_LOITER
        if mode not in SUPPORTED_MODES:
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Switching to {px4_mode_name(mode)} is currently not available")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if mode == MODE_OFFBOARD and self.armed and not self.offboard_signal_ok():
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if mode == MODE_TAKEOFF and self.mode != MODE_TAKEOFF and not math.isfinite(self._takeoff_alt_m):
            self._takeoff_alt_m = self.params["MIS_TAKEOFF_ALT"]
        self.failsafe = False  # a user mode choice ends the failsafe (PX4: user takes over)
        if not self.armed or mode not in NOT_RESTORED_AFTER_DISARM:
            self._mode_after_disarm = mode
        self._enter_mode(mode)
        return mavlink.MAV_RESULT_ACCEPTED

    def _enter_mode(self, mode: tuple[int, int]) -> None:
        if mode != self.mode:
            self._hold_pos = None
            self._vel_int = [0.0, 0.0, 0.0]
            self._hold_yaw = float(yaw_from_quat_enu_flu(self.quad.state.q_enu_flu))
        if mode == MODE_TAKEOFF and self.mode != MODE_TAKEOFF:
            self._takeoff_xy = tuple(self.quad.state.pos_enu_m[:2].tolist())
        self.mode = mode

    # --- events after each physics step -------------------------------------------------------------

    def _after_physics(self, dt: float) -> None:
        quad = self.quad
        t = self.time_s
        current = BATTERY_IDLE_AMPS + BATTERY_AMPS_PER_NEWTON * quad.thrust_n
        self._battery_used_mah += current * dt / 3.6
        if quad.crash is not None and self.crash is None:
            self.crash = quad.crash
            self.armed = False
            self.failsafe = False
            self.landed_state = LANDED_ON_GROUND if self.crash.what == "ground" else LANDED_UNDEFINED
            self.statustext(mavlink.MAV_SEVERITY_EMERGENCY, "Crash detected: " + self.crash.describe())
            if self.on_crash is not None:
                self.on_crash(self.crash)
            return
        if self.crash is not None:
            return
        det = detect_landing(self.landed_state, self._ground_since_s, self._air_since_s, t, quad.on_ground, self.mode)
        self.landed_state, self._ground_since_s, self._air_since_s = det.landed_state, det.ground_since_s, det.air_since_s
        if det.event == "Landing detected":
            self._landed_since_s = t
        elif det.event == "Takeoff detected" and self.armed:
            self._took_off_since_arm = True
        if det.event is not None:
            self.statustext(mavlink.MAV_SEVERITY_INFO, det.event)
        if not self.armed:
            return
        # Auto-disarm on the ground (PX4 COM_DISARM_LAND after a flight, COM_DISARM_PRFLT before one).
        if self.landed_state == LANDED_ON_GROUND:
            if self._took_off_since_arm:
                if t - self._landed_since_s >= self.params["COM_DISARM_LAND"]:
                    self._disarm("Disarmed by landing")
                    return
            elif t - self._armed_at_s >= self.params["COM_DISARM_PRFLT"] and self.mode != MODE_TAKEOFF:
                self._disarm("Disarmed by auto preflight disarming")
                return
        # Offboard loss failsafe (COM_OF_LOSS_T, then COM_OBL_RC_ACT).
        if self.mode == MODE_OFFBOARD and not self.offboard_signal_ok():
            action = int(self.params["COM_OBL_RC_ACT"])
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe activated")
            self.failsafe = True
            self._enter_mode({4: MODE_LAND, 5: MODE_LOITER}.get(action, MODE_POSCTL))

    @property
    def system_status(self) -> int:
        if self.crash is not None:
            return STATE_EMERGENCY
        if self.armed:
            return STATE_CRITICAL if self.failsafe else STATE_ACTIVE
        return STATE_STANDBY if self._arm_checks_ok() else STATE_UNINIT
