"""The fixed 10 ms communication step every FMU of this project keeps, and how a step is refused.

One rule for the plant, the controller and the HIL adapter (their wrappers only log what this
returns): an instance whose initialization was rejected refuses every step (FMI status error),
and a step of another size is discarded (fmi2Discard) without changing the instance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from plant_models.params import STEP_S


@dataclass(frozen=True, kw_only=True)
class StepRefusal:
    """Why a doStep is not taken: the log message and the FMI status name ("error", "discard")."""

    message: str
    status: str


def refuse_step(*, ready: bool, reason: str | None, current_time: float, step_size: float,
                step_name: str) -> StepRefusal | None:
    """None if the step may run; else what to log. ``step_name`` says whose fixed step it is."""
    if not ready:
        return StepRefusal(message=f"{reason or 'not initialised'}; step at t = {current_time!r} s refused",
                           status="error")
    if not math.isclose(step_size, STEP_S, rel_tol=1e-9, abs_tol=0.0):
        return StepRefusal(message=f"step_size: expected {STEP_S} s ({step_name}), got {step_size!r} s; "
                                   f"step at t = {current_time!r} s discarded", status="discard")
    return None
