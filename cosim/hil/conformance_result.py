"""The conformance checker's verdicts and the pieces its checks share (:mod:`cosim.hil.conformance`):
:class:`CheckResult`, the thresholds the checks judge by, and small helpers over STATEs."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

from cosim.hil.protocol import State
from plant_models.params import MOTOR_NAMES

#: The driver ticks an adapter accepts, ns.
TICK_NS_RANGE = (1_000_000, 10_000_000)
N_MOTORS = len(MOTOR_NAMES)
REST_SPEED_RAD_S = 0.02   # "at rest": every motor's measured speed below this
QUIET_AFTER_WELCOME_S = 0.15
SETTLE_S = 0.1            # after the session opens, before its STATE timing is judged
PLAN_STEP_NS = 10_000_000
BYE_GRACE_S = 0.05        # STATEs already in flight when the BYE was sent
RESTART_NOTICE_GAP_S = 0.05
FOLLOW_TOLERANCE = 0.2    # following: RMS error at most this share of the planned motion's range (+ 0.5 mrad)
#: A plan answering a STATE of echo index e (applied_step + applied_point) is labelled e + 1: the
#: segment after that STATE's boundary. A driver that decided that segment before it sent the
#: STATE (the usual case) enters the plan one point on at the next boundary; one that decides
#: just after it enters it at point 0. Either way the robot's reference stays on the motion
#: (a label further ahead would be entered early at point 0 by the second kind: a step skipped).
LEAD = 1


@dataclass(frozen=True)
class CheckResult:
    """One obligation's verdict: ``expected`` and ``got`` say what was required and what was seen."""

    name: str
    passed: bool
    expected: str
    got: str

    def line(self) -> str:
        """``PASS name`` or ``FAIL name: expected ..., got ...``."""
        return f"PASS {self.name}" if self.passed else f"FAIL {self.name}: expected {self.expected}, got {self.got}"

    def as_dict(self) -> dict[str, object]:
        return {"name": self.name, "passed": self.passed, "expected": self.expected, "got": self.got}


def fmt(values: Sequence[float]) -> str:
    return "(" + ", ".join(f"{v:.4g}" for v in values) + ")"


def passed(name: str, expected: str, got: str = "as expected") -> CheckResult:
    return CheckResult(name, True, expected, got)


def failed(name: str, expected: str, got: str) -> CheckResult:
    return CheckResult(name, False, expected, got)


def counts_per_step(states: Sequence[State], field_name: str) -> str | None:
    """None if ``field_name`` grows by one per plan step over ``states``, or a description of where
    it does not. A band of one is allowed: a driver whose tick does not divide 10 ms may count a
    plan step's decision in the STATE sampled just after its boundary or in the next one."""
    offsets = [getattr(st, field_name) - st.tick for st in states]
    if offsets and max(offsets) - min(offsets) > 1:
        i = next(k for k in range(len(offsets)) if abs(offsets[k] - offsets[0]) > 1)
        a, b = states[0], states[i]
        return f"{field_name} {getattr(a, field_name)} at tick {a.tick} then {getattr(b, field_name)} at tick {b.tick}"
    return None


def echo_index(state: State) -> int:
    """The plan-clock index of a STATE's echo: applied_step + applied_point."""
    return state.applied_step + state.applied_point
