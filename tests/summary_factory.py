"""A :class:`cosim.paper.summary.Summary` for tests that tabulate summaries (a completed run by default)."""

from __future__ import annotations

import dataclasses
from typing import Any

from cosim.paper.summary import MeasuredViolations, Summary, TrackingBounds, Violations


def make_summary(*, violations: dict[str, Any] | None = None, bounds: dict[str, Any] | None = None,
                 **fields: Any) -> Summary:
    """A completed 100-step run with no violation; ``violations`` and ``bounds`` replace single
    entries of those records, ``fields`` any other field."""
    base: dict[str, Any] = dict(
        test=None, title=None, T_s=None, s_ref=None, T_act_s=None, xi_end=None, err_max_mm=(0.4, 0.9, 1.1), err_row_max_mm=None,
        err_true_max_mm=None, tau_abs_max_mNm=0.5, tau_model_abs_max_mNm=None,
        tau_model_settled_max_mNm=None, s_mean=0.9, lin_err_max_mNm=None,
        violations=Violations(theta=0, theta_dot=0, theta_ddot=0, tau=0, tau_excess_max_mNm=0.0),
        violations_measured=MeasuredViolations(theta=0, theta_dot=0, theta_ddot=0), solve_ms=None,
        fallback_steps=0, steps=100, motion_steps=100, status="completed", run_status="completed",
        bounds=TrackingBounds(tau_max_mnm=0.5, theta_dot_max_rad_s=10.0, theta_ddot_max_rad_s2=10.0))
    base["violations"] = dataclasses.replace(base["violations"], **(violations or {}))
    base["bounds"] = dataclasses.replace(base["bounds"], **(bounds or {}))
    base.update(fields)
    return Summary(**base)
