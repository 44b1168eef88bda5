"""The paper's closed-loop tests (Table II) as data, and the system TOMLs that run them.

The paper's seven path-tracking tests differ only in the period T, the bounds on torque,
velocity and acceleration (equal for every motor) and the reference scaling factor s_ref; the
weights, horizon, path and position bounds are the same for all (the controller FMU's defaults).
:func:`paper_table2` reads the table as published (``cosim/paper/data/paper_table2.csv``, a copy of the
reference table); :func:`system_toml` renders the system that reproduces one test, and
``systems/test1.toml`` ... ``test7.toml`` are those renderings (tests check that they encode the
table).

Each system starts the plant at rest in the inverse-kinematics posture of the path's first
point P_d(0), so the loop begins on the path; it ends when the controller's path parameter xi
reaches 1 (``stop_when``), with a stop time of ceil(1.6·T/s_ref) s as the upper bound: s_ref
already stretches the motion to T/s_ref, and the paper's slowest test (7) took 1.23·T/s_ref.
"""

from __future__ import annotations

import csv
import functools
import math
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path

import numpy as np

from cosim.core.errors import ConfigError
from cosim.core.paths import REPO_ROOT
from plant_models.kinematics import inverse_kinematics, path_point
from plant_models.params import MOTOR_NAMES

#: Where the seven system files live.
SYSTEMS_DIR = REPO_ROOT / "systems"
#: Stop time as a multiple of the expected duration T/s_ref (upper bound; xi >= 1 ends the run).
STOP_TIME_FACTOR = 4.0
#: Decimals the start posture is written with: the tip error this rounding adds is < 1e-9 m.
POSTURE_DECIMALS = 9
#: The controller and plant FMUs of the closed loop.
CONTROLLER_FMU = "TendonMpc.fmu"
#: The controller FMUs a run can choose (``cosim table2 --controller``): the Python one the systems
#: name, and the native one, which gives the same commands with no Python on the host.
CONTROLLER_FMUS: dict[str, str] = {"python": CONTROLLER_FMU, "native": "TendonMpcNative.fmu"}
PLANT_FMU = "MicroIgesPlant.fmu"


@dataclass(frozen=True, kw_only=True)
class PaperTest:
    """One row of the paper's Table II: the test's set-up and the results the paper reports.

    Set-up: T_s (desired period T, s), tau_bound_mNm, vel_bound_rad_s, acc_bound_rad_s2 (the
    symmetric bounds, the same for every motor), s_ref. Reported: T_act_s, err_{x,y,z}_max_mm,
    tau_abs_max_mNm, s_mean, lin_err_max_mNm.
    """

    test: int
    T_s: float
    T_act_s: float
    tau_bound_mNm: float
    vel_bound_rad_s: float
    acc_bound_rad_s2: float
    err_x_max_mm: float
    err_y_max_mm: float
    err_z_max_mm: float
    tau_abs_max_mNm: float
    s_ref: float
    s_mean: float
    lin_err_max_mNm: float

    def __post_init__(self) -> None:
        if isinstance(self.test, bool) or not isinstance(self.test, int) or self.test < 1:
            raise ConfigError(f"PaperTest.test: expected a positive integer, got {self.test!r}")
        for f in fields(self):
            if f.name == "test":
                continue
            value = getattr(self, f.name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"PaperTest.{f.name} (test {self.test}): expected a positive number, "
                                  f"got {value!r}")
        if self.s_ref > 1.0:
            raise ConfigError(f"PaperTest.s_ref (test {self.test}): expected at most 1 (eq. 2g), got {self.s_ref}")

    @property
    def stop_time_s(self) -> float:
        """Upper bound of the run: ceil(STOP_TIME_FACTOR·T/s_ref), whole seconds."""
        return float(math.ceil(STOP_TIME_FACTOR * self.T_s / self.s_ref))

    def controller_parameters(self) -> dict[str, float]:
        """The controller FMU parameters this test sets (all others keep the FMU defaults)."""
        return {"T": self.T_s, "s_ref": self.s_ref, "tau_max": self.tau_bound_mNm,
                "theta_dot_max": self.vel_bound_rad_s, "theta_ddot_max": self.acc_bound_rad_s2}


def read_table2(path: Path) -> tuple[PaperTest, ...]:
    """Read a Table II CSV (header = the :class:`PaperTest` field names), tests in file order.

    Raises:
        ConfigError: a missing or unknown column, a value that is not a number, a repeated test.
    """
    path = Path(path)
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    names = [f.name for f in fields(PaperTest)]
    header = list(rows[0]) if rows else []
    if sorted(header) != sorted(names):
        raise ConfigError(f"{path}: expected columns {names}, got {header}")
    out: list[PaperTest] = []
    for i, row in enumerate(rows, start=2):
        try:
            values = {k: (int(v) if k == "test" else float(v)) for k, v in row.items()}
        except ValueError as exc:
            raise ConfigError(f"{path}: row {i}: expected numbers, got {row}") from exc
        out.append(PaperTest(**values))
    tests = [t.test for t in out]
    if len(set(tests)) != len(tests):
        raise ConfigError(f"{path}: expected each test once, got {tests}")
    return tuple(out)


@functools.cache
def paper_table2() -> tuple[PaperTest, ...]:
    """The paper's Table II (seven tests), from the package's ``data/paper_table2.csv``."""
    with resources.as_file(resources.files("cosim.paper") / "data" / "paper_table2.csv") as path:
        return read_table2(path)


def paper_test(test: int) -> PaperTest:
    """Row ``test`` of :func:`paper_table2`; ConfigError naming the tests that exist otherwise."""
    for row in paper_table2():
        if row.test == test:
            return row
    raise ConfigError(f"test: expected one of {[r.test for r in paper_table2()]}, got {test!r}")


@functools.cache
def start_posture_rad() -> tuple[float, ...]:
    """Motor positions (5, rad) that put the nominal tip on P_d(0), rounded to POSTURE_DECIMALS."""
    theta = inverse_kinematics(path_point(0.0))
    return tuple(float(round(v, POSTURE_DECIMALS)) + 0.0 for v in theta)  # + 0.0: no "-0.0"


def system_path(test: int) -> Path:
    """``systems/test<N>.toml``."""
    return SYSTEMS_DIR / f"test{test}.toml"


def _num(x: float) -> str:
    return repr(float(x))


def system_toml(test: int) -> str:
    """The system TOML text that runs Table II test ``test`` (see the module docstring)."""
    row = paper_test(test)
    ctl = "\n".join(f"{k} = {_num(v)}" for k, v in row.controller_parameters().items())
    theta0 = "\n".join(f"theta0_{m} = {_num(v)}" for m, v in zip(MOTOR_NAMES, start_posture_rad()))
    return f"""\
# Table II, test {row.test} of the paper: T = {row.T_s:g} s, |tau| <= {row.tau_bound_mNm:g} mN.m,
# |theta_dot| <= {row.vel_bound_rad_s:g} rad/s, |theta_ddot| <= {row.acc_bound_rad_s2:g} rad/s2, s_ref = {row.s_ref:g}.
# Written by cosim.paper.scenarios.system_toml({row.test}); the plant starts at rest in the inverse-kinematics
# posture of P_d(0). The run ends when xi reaches 1 (stop_time_s is only the upper bound).
#   python -m cosim build
#   python -m cosim run systems/test{row.test}.toml --out runs/test{row.test}
connections = [
    ["plant.*", "controller.*"],  # theta_*, theta_dot_*, tau_* measured
    ["controller.*", "plant.*"],  # theta_cmd_*, theta_dot_cmd_*
]

[experiment]
stop_time_s = {_num(row.stop_time_s)}
order = ["controller", "plant"]
stop_when = "controller.xi >= 1"

[components.controller]
fmu = "{CONTROLLER_FMU}"

[components.controller.parameters]
{ctl}

[components.plant]
fmu = "{PLANT_FMU}"

[components.plant.parameters]
{theta0}

[report]
kind = "tracking"
test = {row.test}
"""


def write_systems(directory: Path = SYSTEMS_DIR) -> list[Path]:
    """Write ``test<N>.toml`` for every test of the table into ``directory``; the paths."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for row in paper_table2():
        path = directory / f"test{row.test}.toml"
        path.write_text(system_toml(row.test))
        out.append(path)
    return out


def start_posture_error_m(theta0: np.ndarray) -> float:
    """Distance (m) of the nominal tip at ``theta0`` (5, rad) from P_d(0)."""
    from plant_models.kinematics import tip_position_np

    return float(np.linalg.norm(tip_position_np(np.asarray(theta0, dtype=float)) - path_point(0.0)))
