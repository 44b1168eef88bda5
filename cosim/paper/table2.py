"""Reproducing the paper's Table II: run the seven closed-loop tests, tabulate, compare, plot.

Each test is one ``python -m cosim run systems/test<N>.toml`` child process (FMUs share one
interpreter per process, and a child that loaded pythonfmu FMUs leaves with os._exit, see
:mod:`cosim.cli`), at most ``jobs`` at a time. Each child writes ``<out>/test<N>/`` with
trajectory.csv, run.json, summary.json, the plots and its console output (``console.log``).
The table is assembled from the summaries alone: a test whose child failed or left no summary
is a row marked ``failed`` with empty results, and the others are unaffected.

Outputs in ``out``: ``table2.csv`` (:data:`TABLE2_COLUMNS`), ``table2.md`` (ours next to the
paper's values) and ``table2.png`` (per-test bars, ours vs the paper; only when some test gave a
result), written by :mod:`cosim.paper.table2_render`; :func:`table2_console` is the table for a
terminal. Missing FMUs stop the whole run before any test starts.
"""

from __future__ import annotations

import functools
import json
import logging
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from cosim.core.errors import ConfigError
from cosim.core.paths import DEFAULT_FMU_DIR, REPO_ROOT
from cosim.paper.scenarios import CONTROLLER_FMU, PLANT_FMU, SYSTEMS_DIR, paper_table2, paper_test
from cosim.paper.summary import SUMMARY_JSON, Summary, SummaryError
from cosim.paper.time_optimal import paper_test_min_time
from cosim.paper.time_optimal_free import FreeTimeOptimalError, paper_test_min_time_free
# The files and texts of the table are in table2_render; these are re-exported for their users.
from cosim.paper.table2_render import (PAPER_COLUMNS, TABLE2_COLUMNS, has_results, plot_table2, table2_console,
                                       table2_markdown, write_table2_csv)

__all__ = ["PAPER_COLUMNS", "TABLE2_COLUMNS", "RunOutcome", "Table2Result", "missing_fmus", "parse_tests",
           "plot_table2", "row_from_summary", "rows_from_outcomes", "run_table2", "run_tests", "table2_console",
           "table2_markdown", "write_table2", "write_table2_csv"]

log = logging.getLogger(__name__)

#: How often running children are polled, s.
_POLL_S = 0.2
#: The longest failure reason a row carries, characters.
_ERROR_CHARS = 600


@dataclass(frozen=True, kw_only=True)
class RunOutcome:
    """One test's child process: exit code (None if killed on timeout), summary if written."""

    test: int
    out_dir: Path
    returncode: int | None
    wall_time_s: float
    summary: Summary | None
    error: str | None = None


@dataclass(frozen=True, kw_only=True)
class Table2Result:
    rows: tuple[dict[str, Any], ...]
    outcomes: tuple[RunOutcome, ...]
    csv_path: Path
    md_path: Path
    png_path: Path | None  # None: no test gave a result, so there is nothing to plot

    @property
    def all_completed(self) -> bool:
        return all(r["status"] == "completed" for r in self.rows)

    def files_line(self) -> str:
        """``wrote CSV, MD, PNG`` (the PNG only when written, else why not)."""
        png = str(self.png_path) if self.png_path is not None else "no table2.png (no test gave a result)"
        return f"wrote {self.csv_path}, {self.md_path}, {png}"


# --- rows --------------------------------------------------------------------------------------

def row_from_summary(test: int, summary: Summary | None, *, error: str | None = None) -> dict[str, Any]:
    """One table row: the test's set-up and our results from its summary.json (None = failed).

    Set-up columns are those the run used (summary bounds, T, s_ref), else the paper's set-up.
    ``status``: the summary's status (completed / incomplete), or ``failed: <error>``; a summary
    whose run failed is ``incomplete`` with the error appended.
    ``T_min_s``: the least time the robot needs for the path inside the bounds the run used
    (:func:`cosim.paper.time_optimal.paper_test_min_time`); ``T_min_free_s`` the same over every
    joint path that keeps the tip on the path (:func:`_min_time_free`).
    """
    setup = paper_test(test)
    if summary is None:
        return {**dict.fromkeys(TABLE2_COLUMNS), "test": test, "T_s": setup.T_s, "tau_bound_mNm": setup.tau_bound_mNm,
                "vel_bound_rad_s": setup.vel_bound_rad_s, "acc_bound_rad_s2": setup.acc_bound_rad_s2,
                "T_min_s": paper_test_min_time(setup.vel_bound_rad_s, setup.acc_bound_rad_s2),
                "T_min_free_s": _min_time_free(setup.vel_bound_rad_s, setup.acc_bound_rad_s2),
                "s_ref": setup.s_ref, "status": f"failed: {error or 'no summary written'}"}

    def pick(value: Any, fallback: float) -> Any:
        return fallback if value is None else value

    err = summary.err_max_mm or (None, None, None)
    b, v = summary.bounds, summary.violations
    row: dict[str, Any] = {
        "test": test,
        "T_s": pick(summary.T_s, setup.T_s),
        "T_act_s": summary.T_act_s,
        "tau_bound_mNm": b.tau_max_mnm,
        "vel_bound_rad_s": b.theta_dot_max_rad_s,
        "acc_bound_rad_s2": b.theta_ddot_max_rad_s2,
        "err_x_max_mm": err[0],
        "err_y_max_mm": err[1],
        "err_z_max_mm": err[2],
        "tau_abs_max_mNm": summary.tau_abs_max_mNm,
        "s_ref": pick(summary.s_ref, setup.s_ref),
        "s_mean": summary.s_mean,
        "lin_err_max_mNm": summary.lin_err_max_mNm,
        "viol_theta": v.theta,
        "viol_theta_dot": v.theta_dot,
        "viol_theta_ddot": v.theta_ddot,
        "tau_excess_max_mNm": v.tau_excess_max_mNm,
        "tau_model_abs_max_mNm": summary.tau_model_abs_max_mNm,
        "tau_model_settled_max_mNm": summary.tau_model_settled_max_mNm,
        "T_min_s": paper_test_min_time(b.theta_dot_max_rad_s, b.theta_ddot_max_rad_s2),
        "T_min_free_s": _min_time_free(b.theta_dot_max_rad_s, b.theta_ddot_max_rad_s2),
    }
    if summary.steps == 0:  # no step ran: nothing to report on
        row["status"] = f"failed: {error or 'no summary written'}"
    elif error:
        row["status"] = f"incomplete: {error}"
    else:
        row["status"] = summary.status
    return row


@functools.lru_cache(maxsize=16)  # a failed solve too: it would fail again, 1-3 s per row
def _min_time_free(vel_bound_rad_s: float, acc_bound_rad_s2: float) -> float | None:
    """:func:`cosim.paper.time_optimal_free.paper_test_min_time_free`, or None (an empty cell, logged)
    when IPOPT does not converge: the tests' results are written all the same."""
    try:
        return paper_test_min_time_free(vel_bound_rad_s, acc_bound_rad_s2)
    except FreeTimeOptimalError as exc:
        log.warning("T_min_free at %g rad/s, %g rad/s²: %s", vel_bound_rad_s, acc_bound_rad_s2, exc)
        return None


def rows_from_outcomes(outcomes: Sequence[RunOutcome]) -> list[dict[str, Any]]:
    """Table rows in test order (see :func:`row_from_summary`)."""
    return [row_from_summary(o.test, o.summary, error=o.error) for o in sorted(outcomes, key=lambda o: o.test)]


# --- running -----------------------------------------------------------------------------------

def cli_command(system: Path, out_dir: Path, fmu_dir: Path) -> list[str]:
    """The child command that runs one test: ``python -m cosim run SYSTEM --out DIR --quiet``."""
    return [sys.executable, "-m", "cosim", "run", str(system), "--out", str(out_dir), "--fmu-dir", str(fmu_dir),
            "--quiet"]


def _read_summary(out_dir: Path) -> Summary | None:
    path = out_dir / SUMMARY_JSON
    if not path.is_file():
        return None
    try:
        return Summary.read(path)
    except (SummaryError, ConfigError) as exc:
        log.warning("%s: unreadable summary (%s)", path, exc)
        return None


def _one_line(lines: Sequence[str]) -> str:
    """An error of several lines (a head and its problems) as one, at most _ERROR_CHARS long."""
    text = " ".join(ln.strip() for ln in lines if ln.strip())
    return text if len(text) <= _ERROR_CHARS else text[:_ERROR_CHARS - 1] + "…"


def _child_error(test_dir: Path) -> str:
    """Why a child failed: run.json's failed status, else the console's first error (with the
    problems listed under it), else its last line; one line."""
    try:
        status = json.loads((test_dir / "run.json").read_text()).get("status", "")
    except (OSError, json.JSONDecodeError):
        status = ""
    if status.startswith("failed"):
        return _one_line(status.splitlines())
    try:
        lines = [ln for ln in (test_dir / "console.log").read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    first = next((i for i, ln in enumerate(lines) if "error" in ln.lower() or "failed" in ln.lower()), None)
    if first is None:
        return _one_line(lines[-1:])
    listed = [ln for ln in lines[first + 1:] if ln.startswith(" ")]  # a ConfigError's problems, indented
    return _one_line([lines[first]] + listed)


@dataclass
class _Child:
    """A running test: its process, start time (time.monotonic, s) and open console log."""

    proc: subprocess.Popen
    started: float
    console: Any


def _start_child(test: int, out_dir: Path, systems_dir: Path, fmu_dir: Path,
                 command: Callable[[Path, Path, Path], list[str]]) -> _Child:
    """Start one test's child, its stale summary.json removed and its output going to console.log."""
    test_dir = Path(out_dir) / f"test{test}"
    test_dir.mkdir(parents=True, exist_ok=True)
    (test_dir / SUMMARY_JSON).unlink(missing_ok=True)
    console = (test_dir / "console.log").open("w")
    argv = command(Path(systems_dir) / f"test{test}.toml", test_dir, Path(fmu_dir))
    log.info("test %d: %s", test, " ".join(argv))
    proc = subprocess.Popen(argv, cwd=REPO_ROOT, stdout=console, stderr=subprocess.STDOUT)
    return _Child(proc=proc, started=time.monotonic(), console=console)


def _finished(test: int, child: _Child, out_dir: Path, timeout_s: float | None) -> RunOutcome | None:
    """The outcome of a child that ended or ran past ``timeout_s`` (then killed); None while it runs."""
    elapsed = time.monotonic() - child.started
    code = child.proc.poll()
    timed_out = code is None and timeout_s is not None and elapsed > timeout_s
    if code is None and not timed_out:
        return None
    if timed_out:
        child.proc.kill()
        child.proc.wait()
    child.console.close()
    test_dir = Path(out_dir) / f"test{test}"
    error = None
    if timed_out:
        error = f"killed after {timeout_s:g} s"
    elif code != 0:
        error = f"exit {code}: {_child_error(test_dir)}"
    return RunOutcome(test=test, out_dir=test_dir, returncode=None if timed_out else code,
                      wall_time_s=elapsed, summary=_read_summary(test_dir), error=error)


def run_tests(tests: Sequence[int], out_dir: Path, *, jobs: int = 2, fmu_dir: Path = DEFAULT_FMU_DIR,
              systems_dir: Path = SYSTEMS_DIR, timeout_s: float | None = None,
              command: Callable[[Path, Path, Path], list[str]] = cli_command,
              on_done: Callable[[RunOutcome], None] | None = None, progress: bool = False) -> list[RunOutcome]:
    """Run each test's system in its own child, at most ``jobs`` at once; the outcomes in test order.

    ``command(system, test_out_dir, fmu_dir)`` gives the child's argv (the CLI by default). A
    child's stale summary.json is removed before it starts. A child running longer than
    ``timeout_s`` is killed and its test reported failed.
    """
    from tqdm import tqdm

    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"jobs: expected an integer >= 1, got {jobs!r}")
    pending = list(tests)
    running: dict[int, _Child] = {}
    outcomes: list[RunOutcome] = []
    bar = tqdm(total=len(pending), unit="test", file=sys.stderr, disable=not (progress and sys.stderr.isatty()),
               desc="Table II")
    try:
        while pending or running:
            while pending and len(running) < jobs:
                test = pending.pop(0)
                running[test] = _start_child(test, out_dir, systems_dir, fmu_dir, command)
            time.sleep(_POLL_S)  # polling children, not busy work
            for test, child in list(running.items()):
                outcome = _finished(test, child, out_dir, timeout_s)
                if outcome is None:
                    continue
                del running[test]
                outcomes.append(outcome)
                bar.update(1)
                if on_done is not None:
                    on_done(outcome)
    finally:
        for child in running.values():  # interrupted: leave no orphan children
            child.proc.kill()
            child.proc.wait()
            child.console.close()
        bar.close()
    return sorted(outcomes, key=lambda o: o.test)


def run_table2(out_dir: Path = Path("results"), *, tests: Sequence[int] | None = None, jobs: int = 2,
               fmu_dir: Path = DEFAULT_FMU_DIR, systems_dir: Path = SYSTEMS_DIR, timeout_s: float | None = None,
               command: Callable[[Path, Path, Path], list[str]] = cli_command,
               on_done: Callable[[RunOutcome], None] | None = None, progress: bool = False,
               controller_fmu: str = CONTROLLER_FMU) -> Table2Result:
    """Run the tests (default all seven), write table2.csv/.md/.png into ``out_dir``.

    Raises:
        ConfigError: a test number not in the paper's table, a bad ``jobs``, or an FMU of the tests
            neither in ``fmu_dir`` nor next to the systems (see :func:`missing_fmus`); nothing is
            run or written then.
    """
    known = [p.test for p in paper_table2()]
    tests = list(known if tests is None else tests)
    unknown = [t for t in tests if t not in known]
    if unknown or not tests:
        raise ConfigError(f"tests: expected some of {known}, got {tests}")
    missing = missing_fmus(Path(systems_dir), Path(fmu_dir), controller_fmu)
    if missing:  # every test would fail the same way: say it once, before starting any
        raise ConfigError(f"Table II needs {' and '.join(missing)}, not found in {fmu_dir} (nor next to the "
                          f"systems in {systems_dir}): build the FMUs first with 'python -m cosim build' "
                          f"(or give --fmu-dir the folder they are in)")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    outcomes = run_tests(tests, out_dir, jobs=jobs, fmu_dir=fmu_dir, systems_dir=systems_dir, timeout_s=timeout_s,
                         command=command, on_done=on_done, progress=progress)
    return write_table2(rows_from_outcomes(outcomes), out_dir, outcomes=outcomes)


def missing_fmus(systems_dir: Path, fmu_dir: Path, controller_fmu: str = CONTROLLER_FMU) -> list[str]:
    """The FMUs the tests run (the systems' plant, and ``controller_fmu``) that are neither next to
    the systems nor in ``fmu_dir`` (where the loader looks, :mod:`cosim.core.system`)."""
    return [name for name in (controller_fmu, PLANT_FMU)
            if not (systems_dir / name).is_file() and not (fmu_dir / name).is_file()]


def write_table2(rows: Sequence[dict[str, Any]], out_dir: Path, *,
                 outcomes: Sequence[RunOutcome] = ()) -> Table2Result:
    """Write table2.csv and table2.md for ``rows`` into ``out_dir``, and table2.png when some test
    gave a result (else an older table2.png is removed: no plot of nothing stands as a result)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path = write_table2_csv(rows, out_dir / "table2.csv")
    md_path = out_dir / "table2.md"
    md_path.write_text("# Table II: closed-loop path tracking\n\n" + table2_markdown(rows))
    png_path: Path | None = out_dir / "table2.png"
    if has_results(rows):
        png_path = plot_table2(rows, png_path)
    else:
        png_path.unlink(missing_ok=True)
        png_path = None
    return Table2Result(rows=tuple(rows), outcomes=tuple(outcomes), csv_path=csv_path, md_path=md_path,
                        png_path=png_path)


def parse_tests(text: str) -> list[int]:
    """``"1,2,5"`` -> [1, 2, 5] (the CLI's ``--tests``); ConfigError on anything else."""
    try:
        tests = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise ConfigError(f"--tests: expected comma-separated test numbers like 1,2,5, got {text!r}") from None
    if not tests:
        raise ConfigError(f"--tests: expected at least one test number, got {text!r}")
    return tests
