"""The fixed 10 ms communication step every FMU of this project keeps, and how a step is refused.

One rule for the plant, the controller and the HIL adapter (their wrappers log or raise what
this returns: :func:`plant_models.fmi_failure.refused_step`):

- an instance whose initialization was rejected refuses every step: **fmi2Error**;
- a step within a relative 1e-9 of 10 ms is taken;
- a step of at most :data:`NOOP_STEP_S` (1e-11 s, a relative 1e-9 of 10 ms) is taken as a no-op:
  the wrapper returns fmi2OK and changes nothing (no state moves, nothing is sent to a robot),
  logging it at status ok only. Importers end a run with such a rounding remainder (OMSimulator
  ended one with a 6.2e-14 s step): below any step that could mean something, so refusing it
  would only turn a finished run into a failed one;
- any other step is refused without changing the instance: **fmi2Error**.

Why fmi2Error and not fmi2Discard: FMI 2.0.4, section 4.2.2, fmi2DoStep returns "fmi2Discard -
if the slave computed successfully only a subinterval of the communication step" (the master
then asks fmi2GetRealStatus(fmi2LastSuccessfulTime) how far and may retry a shorter step) and
"fmi2Error - the communication step could not be carried out at all". A refused step computes
nothing, and no shorter step would be taken either: the fixed step is the only one
(canHandleVariableCommunicationStepSize="false"), and a rejected instance takes none.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from plant_models.params import STEP_S

#: The longest step taken as a no-op: a relative 1e-9 of the 10 ms step (1e-11 s), the same
#: tolerance as for the step itself, four orders of magnitude below a microsecond.
NOOP_STEP_S = 1e-9 * STEP_S


@dataclass(frozen=True, kw_only=True)
class StepRefusal:
    """Why a doStep is not run: the log message and the FMI status name.

    ``status``: "error" (not initialised, or a step size other than the fixed one: the step fails
    with fmi2Error), or "ok" (a no-op step of at most :data:`NOOP_STEP_S`: taken, nothing changes).
    """

    message: str
    status: str

    @property
    def taken(self) -> bool:
        """True (fmi2OK) for a no-op step; False: the step fails (fmi2Error)."""
        return self.status == "ok"


def refuse_step(*, ready: bool, reason: str | None, current_time: float, step_size: float,
                step_name: str) -> StepRefusal | None:
    """None if the step may run; else what to log and return. ``step_name`` says whose fixed step it is."""
    if not ready:
        return StepRefusal(message=f"{reason or 'not initialised'}; step at t = {current_time!r} s refused",
                           status="error")
    if 0.0 <= step_size <= NOOP_STEP_S:
        return StepRefusal(message=f"step_size {step_size!r} s at t = {current_time!r} s is at most {NOOP_STEP_S!r} s "
                                   f"(an importer's rounding): taken as a no-op", status="ok")
    if not math.isclose(step_size, STEP_S, rel_tol=1e-9, abs_tol=0.0):
        return StepRefusal(message=f"step_size: expected {STEP_S} s ({step_name}), got {step_size!r} s; "
                                   f"step at t = {current_time!r} s refused", status="error")
    return None
