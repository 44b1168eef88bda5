"""Every parameter of the FMUs set to invalid values, through the master: rejected at initialization.

The controller's cases run against both controller FMUs (TendonMpc and TendonMpcNative, the
``controller_fmu`` fixture), and the two must say the same words.

The lists of parameters come from the FMUs' specs (plant_models.plant_spec.PARAMETERS and
fmu_controller.controller_spec.PARAMETERS): a parameter added there without a rejection case
here, or a check that gives its cases, fails :func:`test_every_parameter_has_rejection_cases`. Each case runs the system through
``cosim.core.system.load_system(..., overrides=[...])`` and ``cosim.core.master.run_system``, which must
raise RunFailed before the first step, its cause carrying the FMU's log message that names the
parameter. The loader checks a controller's path itself (a ConfigError naming the parameter,
before any FMU starts): for the path parameters that is checked, and the FMUs' own rejection
(for masters other than this one) is reached by setting the value on the loaded system.
"""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
import textwrap
import tomllib

import pytest

from cosim.core.errors import ConfigError, RunFailed
from cosim.core.paths import REPO_ROOT
from cosim.core.master import run_system
from cosim.paper.scenarios import system_path
from cosim.core.system import load_system
from fmu_controller import controller_spec
from plant_models import plant_spec
from plant_models.paths.spec import PATH_PARAMETERS

_PATH_NAMES = {p.name for p in PATH_PARAMETERS}

pytestmark = pytest.mark.reliability

#: Invalid values per controller FMU parameter, as TOML scalars (``--set`` syntax).
CONTROLLER_INVALID: dict[str, tuple[str, ...]] = {
    "tau_max": ("0.0", "-1.0", "nan"),
    "theta_dot_max": ("-1.0", "inf"),
    "theta_ddot_max": ("0.0", "nan"),
    "theta_max_R": ("-280.0", "nan"),
    "theta_max_e1": ("-3.0", "0.0"),
    "theta_max_e2": ("-inf",),
    "theta_max_W": ("-74.0",),
    "theta_max_j1": ("nan",),
    "T": ("0.0", "-30.0", "inf"),
    "s_ref": ("1.5", "-0.1", "nan"),
    "path_shape": ("'spiral'", "''", "'Circle'"),
    "path_radius": ("0.0", "-0.015", "nan"),
    "path_z": ("nan", "inf"),
    "alpha_f": ("nan", "-inf"),
    "ellipse_x": ("nan",),
    "ellipse_y": ("inf",),
    "ellipse_z": ("-inf",),
    "ellipse_a": ("0.0", "-0.01", "nan"),
    "ellipse_b": ("0.0", "inf"),
    "ellipse_heading": ("nan", "inf"),
    "ellipse_tilt": ("-inf", "nan"),
    "path_file": ("'/nonexistent/path.csv'", "'README.md'"),
    "corner_radius": ("0.0", "-0.001", "nan"),
    "N": ("0", "-1"),
    "w_p": ("-1.0", "nan"),
    "w_s": ("-1.0", "inf"),
    "w_t": ("-1e2",),
    "w_a": ("-1e-2", "nan"),
    "w_sigma": ("0.0", "-1e6"),
    "weights": ("'tuned-by-hand'", "''"),
    "posture_weight": ("-1.0", "nan"),
    "qp_backend": ("'gurobi'", "''", "'hpipm'"),
    "solver_mode": ("'sqp'", "''"),
    "velocity_anchor": ("'estimated'",),
    "solve_time_budget": ("-0.001", "nan"),
    "measurement_delay": ("-2", "6"),
    "model_file": ("'/nonexistent/torque_model.npz'", "'README.md'"),
    "supervisor": ("2", "-1"),
    "sup_tracking_error": ("0.0", "-0.002", "nan"),
    "sup_motor_gap": ("0.0", "inf"),
    "sup_motion_share": ("0.0", "1.5", "nan"),
    "sup_torque_limit": ("-3.0", "nan"),
    "sup_torque_steps": ("0", "-5", "1001"),
    "sup_echo_age": ("0", "100000"),
    "sup_stale_rate": ("0.0", "1.01", "-inf"),
}


def _toml(value) -> str:
    """``value`` as a TOML scalar (``--set`` syntax)."""
    return repr(value) if isinstance(value, str) else str(value).lower() if isinstance(value, float) else str(value)


#: A parameter with no cases above has those of its check (the values it refuses, one per way to
#: fail: :meth:`fmu_controller.config_checks.Check.rejected_values`).
CONTROLLER_INVALID.update({p.name: tuple(_toml(v) for v in p.check.rejected_values())
                           for p in controller_spec.PARAMETERS if p.name not in CONTROLLER_INVALID and p.check})
#: Invalid values per plant FMU parameter.
PLANT_INVALID: dict[str, tuple[str, ...]] = {
    "noise_seed": ("-1",),
    "tau_noise_scale": ("-1.0", "nan"),
    "friction_scale": ("-0.5", "inf"),
    "backlash_scale": ("-1.0", "nan"),
    "stiffness_scale": ("-1e-3", "-inf"),
    "theta0_R": ("281.0", "nan"),
    "theta0_e1": ("-56.0",),
    "theta0_e2": ("inf",),
    "theta0_W": ("75.0",),
    "theta0_j1": ("-1e300",),
}


def _cases(component: str, table: dict[str, tuple[str, ...]]) -> list:
    return [pytest.param(component, name, value, id=f"{component}.{name}={value}")
            for name, values in table.items() for value in values]


def test_every_parameter_has_rejection_cases():
    assert set(CONTROLLER_INVALID) == {p.name for p in controller_spec.PARAMETERS}
    assert set(PLANT_INVALID) == set(plant_spec.PARAMETER_NAMES)


def _fmus(controller_fmu: str) -> dict[str, str]:
    return {"controller": f"{controller_fmu}.fmu"}


def _loaded(system_file, fmu_dir, overrides: list[str], fmus: dict[str, str]):
    """The system with ``overrides`` (``component.name=value``). One that sets a controller's path
    parameter must be refused by the loader naming it; it is then set on the system loaded without
    it, so that the FMU meets it."""
    path = [o for o in overrides if o.startswith("controller.") and o.split(".", 1)[1].split("=", 1)[0] in _PATH_NAMES]
    if not path:
        return load_system(system_file, fmu_dir=fmu_dir, stop_time_s=0.05, overrides=overrides, fmus=fmus)
    with pytest.raises(ConfigError) as refused:
        load_system(system_file, fmu_dir=fmu_dir, stop_time_s=0.05, overrides=overrides, fmus=fmus)
    assert "components.controller: parameter " in str(refused.value) or \
        "components.controller: path_" in str(refused.value), str(refused.value)
    system = load_system(system_file, fmu_dir=fmu_dir, stop_time_s=0.05,
                         overrides=[o for o in overrides if o not in path], fmus=fmus)
    values = {}
    for o in path:
        name, text = o.split(".", 1)[1].split("=", 1)
        values[name] = tomllib.loads(f"v = {text}")["v"]
    comps = tuple(dataclasses.replace(c, parameters={**c.parameters, **values}) if c.name == "controller" else c
                  for c in system.components)
    return dataclasses.replace(system, components=comps)


def _rejection(system_file, fmu_dir, tmp_path, override: str, controller_fmu: str = "TendonMpc") -> str:
    fmus = _fmus(controller_fmu) if override.startswith("controller.") else {}
    system = _loaded(system_file, fmu_dir, [override], fmus)
    with pytest.raises(RunFailed) as info:
        run_system(system, tmp_path)
    assert info.value.result.steps == 0  # refused before the first step completed
    assert info.value.result.status.startswith("failed")
    return str(info.value.__cause__)


@pytest.mark.parametrize("name, value", [p.values[1:] for p in _cases("controller", CONTROLLER_INVALID)],
                         ids=[p.id for p in _cases("controller", CONTROLLER_INVALID)])
def test_an_invalid_controller_parameter_is_rejected_at_initialization_naming_it(project_fmus, tmp_path, name,
                                                                                 value, controller_fmu):
    cause = _rejection(system_path(2), project_fmus, tmp_path, f"controller.{name}={value}", controller_fmu)
    assert "component 'controller'" in cause
    assert f"TendonMpc initialization rejected: parameter {name}: " in cause


def test_both_controller_fmus_reject_with_the_same_words(project_fmus, tmp_path, native_fmu):
    """The native FMU's messages are the Python one's, word for word (a sample of every kind). Not a
    model file that is no .npz: Python's message then quotes numpy's loader, the native one says
    what it found (both name the parameter and the file: the case above)."""
    for name, value in (("tau_max", "nan"), ("path_shape", "'spiral'"), ("N", "0"), ("weights", "''"),
                        ("model_file", "'/nonexistent/torque_model.npz'"), ("sup_echo_age", "0"), ("path_radius", "1.0"),
                        ("path_file", "'/nonexistent/path.csv'")):
        override = f"controller.{name}={value}"
        if name == "path_file":
            override = [override, "controller.path_shape='waypoints'"]
        words = [_rejections(system_path(2), project_fmus, tmp_path / fmu, [override] if isinstance(override, str)
                             else override, fmus=_fmus(fmu)).split("rejected: ", 1)[1]
                 for fmu in ("TendonMpc", "TendonMpcNative")]
        # Where a failed inverse-kinematics search ends is chaotic (a last-bit change of the target
        # moves it): that one number may differ, the rest of the message may not.
        masked = [re.sub(r"came within \S+ m", "came within ... m", w) for w in words]
        assert masked[0] == masked[1], name


@pytest.mark.parametrize("name, value", [p.values[1:] for p in _cases("plant", PLANT_INVALID)],
                         ids=[p.id for p in _cases("plant", PLANT_INVALID)])
def test_an_invalid_plant_parameter_is_rejected_at_initialization_naming_it(project_fmus, tmp_path, name, value):
    # The plant alone (a schedule drives it): no controller to build.
    cause = _rejection(REPO_ROOT / "systems" / "plant_demo.toml", project_fmus, tmp_path, f"plant.{name}={value}")
    assert "component 'plant'" in cause
    assert f"invalid parameter: {name}: expected " in cause


@pytest.mark.parametrize("name, value", [("path_radius", "1.0"), ("path_z", "0.2"), ("path_z", "-0.05")])
def test_a_path_outside_the_workspace_is_rejected_naming_the_path_parameters(project_fmus, tmp_path, name,
                                                                           value, controller_fmu):
    cause = _rejection(system_path(2), project_fmus, tmp_path, f"controller.{name}={value}", controller_fmu)
    assert "TendonMpc initialization rejected: path_radius, path_z: expected a path inside the workspace" \
        in cause
    assert "P_d(xi = 0) = [" in cause  # the first point no start reaches: the start
    assert f"{name} = {float(value)!r}" in cause  # the parameter as the system file names it
    # Out of reach only where shown: farther from the base than the tool is long.
    shown = name == "path_radius" or float(value) > 0.0
    assert ("is out of reach: it is" in cause) == shown
    assert ("no posture found within the motor bounds after" in cause) == (not shown)


def _rejections(system_file, fmu_dir, tmp_path, overrides: list[str], fmus: dict[str, str] | None = None) -> str:
    system = _loaded(system_file, fmu_dir, overrides, fmus or {})
    with pytest.raises(RunFailed) as info:
        run_system(system, tmp_path)
    assert info.value.result.steps == 0
    return str(info.value.__cause__)


@pytest.mark.parametrize("text, where", [
    ("x [m],y [m]\n0.015,0\n0.012,0.003\n", "row 1: expected a column 'z [m]'"),
    ("x [m],y [m],z [m]\n0.015,0,0.0514\n", "expected at least 2 points, got 1"),
    ("x [m],y [m],z [m]\n0.015,0,0.0514\n0.012,nan,0.0514\n", "row 3, column 'y [m]': expected a finite number"),
])
def test_a_bad_waypoint_file_is_rejected_naming_file_row_and_column(project_fmus, tmp_path, text, where,
                                                                   controller_fmu):
    bad = tmp_path / "bad.csv"
    bad.write_text(text)
    cause = _rejections(system_path(2), project_fmus, tmp_path,
                        ["controller.path_shape='waypoints'", f"controller.path_file='{bad}'"], _fmus(controller_fmu))
    assert f"TendonMpc initialization rejected: parameter path_file: path_file: file {bad}" in cause
    assert where in cause


def test_a_waypoint_path_out_of_reach_is_rejected_naming_the_first_xi_and_point(project_fmus, tmp_path,
                                                                                controller_fmu):
    far = tmp_path / "far.csv"  # up the side of the workspace, past what the bent tool reaches
    far.write_text("x [m],y [m],z [m]\n0.012,0,0.0514\n0.012,0,0.053\n0.012,0,0.058\n")
    cause = _rejections(system_path(2), project_fmus, tmp_path,
                        ["controller.path_shape='waypoints'", f"controller.path_file='{far}'"], _fmus(controller_fmu))
    assert "rejected: path_file: expected a path inside the workspace" in cause
    assert f"got path_file = '{far}': P_d(xi = 0." in cause
    assert "is out of reach: it is" in cause or "no posture found within the motor bounds after" in cause


def test_a_percent_sign_in_a_string_parameter_does_not_crash_the_master(project_fmus, tmp_path):
    """In a child process: the crash is a segmentation fault that would end the test session."""
    script = textwrap.dedent(f"""
        import os, sys
        from cosim.core.errors import ConfigError, RunFailed
        from cosim.core.master import run_system
        from cosim.paper.scenarios import system_path
        from cosim.core.system import load_system
        system = load_system(system_path(2), fmu_dir={str(project_fmus)!r}, stop_time_s=0.05,
                             overrides=["controller.model_file='/nonexistent/%s%s%s%s.npz'"])
        try:
            run_system(system, {str(tmp_path)!r})
        except RunFailed as exc:
            print(exc.__cause__)
        sys.stdout.flush()
        os._exit(0)
    """)
    done = subprocess.run([sys.executable, "-c", script], cwd=REPO_ROOT, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "/nonexistent/%s%s%s%s.npz" in done.stdout
