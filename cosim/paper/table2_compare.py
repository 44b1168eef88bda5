"""Table II with a weight preset beside the paper's weights and the paper: ``cosim table2 --weights NAME``.

:func:`weights_command` is the child command of a test run with the preset ``NAME`` (the
controller's ``weights`` parameter set on the command line; "paper" runs the systems as they
are); :func:`comparison_markdown` puts each test's results side by side: *ours with the preset /
ours with the paper's weights / the paper's*, with T_min (over the posture the controller holds),
T_min free (over every joint path on the path) and the target T_act ≤ 1.05 ·
max(the paper's T_act, T_min).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from cosim.core.errors import ConfigError
from cosim.paper.scenarios import CONTROLLER_FMUS, PaperTest, paper_table2
from cosim.paper.table2 import cli_command

#: T_act may exceed max(the paper's T_act, T_min) by this factor (the tuning's target).
TIME_FACTOR = 1.05


def check_weights(name: str) -> str:
    """``name`` if TendonMpc.fmu has that weight preset; ConfigError naming the choices otherwise."""
    from fmu_controller.weight_presets import preset_names

    names = preset_names()
    if name not in names:
        raise ConfigError(f"--weights: expected one of {list(names)}, got {name!r}")
    return name


def weights_command(name: str, controller: str = "python") -> Callable[[Path, Path, Path], list[str]]:
    """The child command of :func:`cosim.paper.table2.run_tests` for the weight preset ``name``,
    with the controller FMU ``controller`` (a key of :data:`~cosim.paper.scenarios.CONTROLLER_FMUS`)."""
    check_weights(name)
    extra = [] if name == "paper" else ["--set", f'controller.weights="{name}"']
    if controller != "python":
        extra += ["--fmu", f"controller={CONTROLLER_FMUS[controller]}"]
    if not extra:
        return cli_command

    def command(system: Path, out_dir: Path, fmu_dir: Path) -> list[str]:
        return cli_command(system, out_dir, fmu_dir) + extra

    return command


def _fmt(v: Any) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def comparison_markdown(name: str, ours: Sequence[Mapping[str, Any]], baseline: Sequence[Mapping[str, Any]],
                        paper: Sequence[PaperTest] | None = None) -> str:
    """Per test: each result as *ours ({name}) / ours (paper's weights) / the paper's*."""
    by_test = {p.test: p for p in (paper if paper is not None else paper_table2())}
    base = {r["test"]: r for r in baseline}
    head = ["test", "T_act (s)", "T_min (s)", "T_min free (s)", "T_act target (s)", "|ε_x| (mm)", "|ε_y| (mm)",
            "|ε_z| (mm)", "|Γ̃|max (mN·m)", "|Γ̃|max from 0.1 s", "|τ|max measured (mN·m)", "τ_M", "viol θ/θ̇/θ̈"]
    lines = [f"Each cell: *ours ({name}) / ours (paper's weights) / the paper's*.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in ours:
        p, b = by_test.get(r["test"]), base.get(r["test"], {})

        def three(key: str, paper_key: str | None = None) -> str:
            theirs = getattr(p, paper_key or key) if p is not None and (paper_key or key) != "-" else None
            return f"{_fmt(r.get(key))} / {_fmt(b.get(key))} / {_fmt(theirs)}"

        target = None if p is None or r.get("T_min_s") is None else TIME_FACTOR * max(p.T_act_s, r["T_min_s"])
        viol = "/".join(_fmt(r.get(k)) for k in ("viol_theta", "viol_theta_dot", "viol_theta_ddot"))
        lines.append("| " + " | ".join([
            str(r["test"]), three("T_act_s"), _fmt(r.get("T_min_s")), _fmt(r.get("T_min_free_s")), _fmt(target),
            three("err_x_max_mm"), three("err_y_max_mm"), three("err_z_max_mm"),
            three("tau_model_abs_max_mNm", "tau_abs_max_mNm"), three("tau_model_settled_max_mNm", "tau_abs_max_mNm"),
            f"{_fmt(r.get('tau_abs_max_mNm'))} / {_fmt(b.get('tau_abs_max_mNm'))}", _fmt(r.get("tau_bound_mNm")),
            viol]) + " |")
    note = ("|Γ̃|max: the networks' (planned, linearized) torque over the run; from 0.1 s: after the robot has "
            "left its start state (at rest in the inverse-kinematics posture of P_d(0), 0.565 mN·m on the wrist), "
            "where the tuning judges it against the paper's |τ|max. The measured torque adds model error and "
            "sensor noise.")
    return "\n".join(lines) + "\n\n" + note + "\n"
