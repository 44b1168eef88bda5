"""The controller core from Python: one instance of the C core, stepped like the controller FMUs.

``CoreController(parameters).step(theta, theta_dot, ...)`` runs the step TendonMpc.fmu and
TendonMpcNative.fmu run (the same library and lifecycle: :mod:`fmu_controller.core_binding`), with
the FMU's parameters by name (their defaults from :mod:`fmu_controller.controller_spec`) and a
step's outputs as numpy arrays. A horizon not compiled into the core is compiled on first use, as
the FMU does (:mod:`fmu_controller.core_horizons`).

This is the Python API on the core for code that steps the controller in-process (the bench);
:class:`fmu_controller.mpc.MpcController` is the Python reference the core is tested against.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from fmu_controller.controller_spec import default_parameters
from fmu_controller.core_binding import CoreInstance, CoreLibrary, load_library
from fmu_controller.errors import MpcConfigError, MpcInputError
from fmu_controller.mpc_result import MpcStatus
from plant_models.contract import PLAN_POINTS
from plant_models.params import N_MOTORS, N_TORQUES, STEP_S

_DATA = Path(__file__).with_name("data")  # the shipped torque model, read when model_file is empty
_REJECTED = "exit_initialization_mode: TendonMpc initialization rejected: "


@dataclass(frozen=True)
class CoreStep:
    """One step's outputs (copies: they outlive the next step). ``stream_theta_rad``,
    ``stream_theta_dot_rad_s``: the streamed plan points 1..PLAN_POINTS-1, (16, 5)."""

    command_valid: bool
    theta_rad: np.ndarray
    theta_dot_rad_s: np.ndarray
    theta_ddot_rad_s2: np.ndarray
    stream_theta_rad: np.ndarray
    stream_theta_dot_rad_s: np.ndarray
    tau_pred_mnm: np.ndarray
    status: MpcStatus
    cmd_step: int
    xi: float
    s0: float
    fault: int
    halted: bool
    solve_time_s: float


class CoreController:
    """The core with the FMU parameters ``parameters`` (name -> value; the rest at their defaults).

    Raises:
        MpcConfigError: the core rejects the parameters (its message names the parameter).
        CoreLibraryError: the library is missing or was built from another table.
        HorizonUnavailable: a horizon the core lacks could not be compiled here.
    """

    def __init__(self, parameters: Mapping[str, Any] | None = None, *, library: CoreLibrary | None = None,
                 theta0: Any = None) -> None:
        from fmu_controller.core_horizons import ensure_horizon

        self._lib = library if library is not None else load_library()
        self._core = core = CoreInstance(self._lib, _DATA)
        values = {**default_parameters(), **(parameters or {})}
        unknown = sorted(set(values) - set(self._lib.slots))
        if unknown:
            raise MpcConfigError(f"parameters: expected names of the controller's parameters, got {unknown}")
        arrays = {"Real": core.reals, "Integer": core.integers, "Boolean": core.booleans}
        for name, value in values.items():
            typ, slot = self._lib.slots[name]
            if typ == "String":
                core.set_string(slot, str(value))
            else:
                arrays[typ][slot] = value
        self._at = {name: slot for name, (_typ, slot) in self._lib.slots.items()}
        if theta0 is not None:  # held as the command until the first step, as the FMU holds it
            self._reals("theta_R")[:] = np.asarray(theta0, float)
        ensure_horizon(core, int(values["N"]))
        status, messages = core.exit_initialization()
        if status >= 3:
            text = next((m for level, m in messages if level >= 3), f"status {status}")
            raise MpcConfigError(text[len(_REJECTED):] if text.startswith(_REJECTED) else text)
        self._k = 0

    def _reals(self, first: str, count: int = N_MOTORS) -> np.ndarray:
        at = self._at[first]
        return self._core.reals[at:at + count]

    def step(self, theta_meas: Any, theta_dot_meas: Any, *, state_valid: bool = True, tau_meas: Any = None,
             applied_step: int = -1, applied_point: int = 0, step_index: int | None = None) -> CoreStep:
        """One step from the measured state (rad, rad/s; (5,) each), the torques (6,) mN·m (None: 0),
        the plant slot's echo and the step index (default: one more than the last).

        Raises:
            MpcInputError: a state of another shape, or a step the core refuses.
        """
        theta, theta_dot = np.asarray(theta_meas, float), np.asarray(theta_dot_meas, float)
        if theta.shape != (N_MOTORS,) or theta_dot.shape != (N_MOTORS,):
            raise MpcInputError(f"theta_meas, theta_dot_meas: expected shape ({N_MOTORS},), got {theta.shape}, "
                                f"{theta_dot.shape}")
        core, at = self._core, self._at
        self._reals("theta_R")[:] = theta
        self._reals("theta_dot_R")[:] = theta_dot
        self._reals("tau_R", N_TORQUES)[:] = 0.0 if tau_meas is None else np.asarray(tau_meas, float)
        core.booleans[at["state_valid"]] = bool(state_valid)
        core.integers[at["applied_step"]], core.integers[at["applied_point"]] = applied_step, applied_point
        k = self._k if step_index is None else int(step_index)
        status, messages = core.do_step(k * STEP_S, STEP_S)
        if status >= 3:
            raise MpcInputError(next((m for level, m in messages if level >= 3), f"the core's step failed ({status})"))
        self._k = k + 1
        points = (PLAN_POINTS - 1, N_MOTORS)
        return CoreStep(
            command_valid=bool(core.booleans[at["cmd_valid"]]), theta_rad=self._reals("theta_cmd_R").copy(),
            theta_dot_rad_s=self._reals("theta_dot_cmd_R").copy(),
            theta_ddot_rad_s2=self._reals("theta_ddot_cmd_R").copy(),
            stream_theta_rad=self._reals("plan_theta_R_1", points[0] * points[1]).reshape(points).copy(),
            stream_theta_dot_rad_s=self._reals("plan_theta_dot_R_1", points[0] * points[1]).reshape(points).copy(),
            tau_pred_mnm=self._reals("tau_pred_R", N_TORQUES).copy(), status=MpcStatus(core.integers[at["status"]]),
            cmd_step=int(core.integers[at["cmd_step"]]), xi=float(core.reals[at["xi"]]),
            s0=float(core.reals[at["s"]]), fault=int(core.integers[at["fault"]]),
            halted=bool(core.booleans[at["halted"]]), solve_time_s=1e-3 * float(core.reals[at["solve_time"]]))

    @property
    def fault_reason(self) -> str:
        """The supervisor's reason ("" while there is none)."""
        return self._core.string(self._at["fault_reason"])

    @property
    def brake_decel(self) -> float:
        return float(self._core.reals[self._at["brake_decel"]])
