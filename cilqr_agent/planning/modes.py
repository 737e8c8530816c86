"""What the action of a control step came from: one closed set of names, shared by every layer."""

from __future__ import annotations

import enum


class Mode(str, enum.Enum):
    """How the behaviour (or the policy around it) produced a step's plan and action.

    The values are plain strings, so that a ``Mode`` compares equal to its value and is written as it in
    CSV, JSON and snapshots.
    """

    PLANNED = "planned"                            # an accepted, collision-free plan at the comfort limits
    EMERGENCY = "emergency"                        # no comfortable plan was collision-free: one at the
                                                   # vehicle's physical limits
    FALLBACK_SHIFTED = "fallback_shifted"          # no candidate held: the previous plan shifted by a step
    FALLBACK_BEST_EFFORT = "fallback_best_effort"  # the least violating candidate, violation still small
    FALLBACK_BRAKE = "fallback_brake"              # braking in lane, steering back to its centre
    ERROR_BRAKE = "error_brake"                    # the planning step raised: the policy's safe braking action

    def __str__(self) -> str:
        return self.value

    @property
    def is_fallback(self) -> bool:
        """The step did not drive an accepted, collision-free plan (comfortable or emergency)."""
        return self not in (Mode.PLANNED, Mode.EMERGENCY)
