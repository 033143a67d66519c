"""When the policy steps: every flight.policy_period_s (0.1 s, the training sim_dt), on the loop's ticks."""

from __future__ import annotations

import math

# A tick that starts this little before the policy's next step time counts as the one that steps it.
POLICY_DUE_SLACK_S = 0.001


class PolicySchedule:
    """The next step time; a step that comes more than a period late restarts the schedule from now (no burst)."""

    def __init__(self, period_s: float) -> None:
        self.period_s = float(period_s)
        self.next_t_s = -math.inf

    def due(self, now_s: float) -> bool:
        return now_s >= self.next_t_s

    def due_by(self, tick_s: float) -> bool:
        """A tick starting at tick_s will step the policy (for warming its caches before it)."""
        return tick_s + POLICY_DUE_SLACK_S >= self.next_t_s

    def advance(self, now_s: float) -> None:
        """A step is taken at now_s."""
        p = self.period_s
        self.next_t_s = now_s + p if now_s - self.next_t_s > p else self.next_t_s + p

    def restart(self, now_s: float) -> None:
        """The next step at now_s (the avoid phase (re)starts: a new episode)."""
        self.next_t_s = now_s
