"""The co-simulation master: steps a :class:`~cosim.core.system.SystemConfig` with fmpy's FMU2Slave
(an FMI 3.0 FMU with its FMU3Slave: :mod:`cosim.core.units_fmi3`; its arrays are one scalar per element).

Per step k (t_k = k·dt from the step counter, never accumulated), for each component in the
configured order (Gauss–Seidel): set its inputs from the latest outputs of their sources, call
``doStep(t_k, dt)``, read its outputs. A component earlier in the order therefore feeds the
values it produced in this step to the ones after it; a component later in the order feeds
its values from the previous step (one step of delay, made explicit by the order).
Initialization does one such pass too: every component enters initialization mode, then in
order its inputs are set, it leaves initialization mode and its outputs are read.

With ``coupling = "jacobi"`` every component of step k gets the outputs of the end of step k-1
instead, and nothing is exchanged before the first step: every connected input reads zero
(false) at step 0, as fmpy.ssp's ``simulate_ssp`` delivers it; with ``exchange_after_init`` the
outputs of initialization are handed over before the first step instead, as OMSimulator does. Both units then see one step of
delay, and the contract's ``state_valid`` / ``cmd_valid`` handshakes keep the zeros from being
taken for a state or a command.

Rows: one after initialization (t_0) and one after each step (t_{k+1}); an observer gets
``on_step(step, t_s, values)`` for each, ``values`` aligned with :attr:`RunInfo.columns`.
The run ends at the stop time, or earlier after the first step whose logged values satisfy the
experiment's ``stop_when`` condition (status completed either way; :attr:`RunResult.stop_reason`
and run.json say which).

Real time: when a component of the system has ``realtime = true`` (the HIL adapter: a robot
ticks on the wall clock), :class:`Pacer` holds step k until its absolute deadline
t0 + k·dt (``time.monotonic``; t0 = when the stepping starts, after initialization) and sleeps
only for that. A step whose components have stepped after t0 + (k+1)·dt is an overrun,
handled by the experiment's ``overrun`` policy (warn, skip or abort; see :mod:`cosim.core.system`).
The observers (the CSV row) run after that measurement, in the step's slack; a slow observer
shows up as a late start of the next step. The stepping runs inside a
:class:`cosim.core.realtime.RealtimeSection` (garbage collector frozen and disabled, young
collections only in slack time; SCHED_FIFO / SCHED_RR / nice when the OS allows; all restored on
every exit path). The counts, the lateness percentiles of every step and what the section
obtained go into :attr:`RunResult.pacing` and run.json (``"realtime": {...}``). Without a
realtime component the run goes as fast as it can. The per-step exchange works on ctypes
buffers allocated once per unit (:meth:`FmuUnit.reader` / :meth:`FmuUnit.writer`).

Supervised stop: a component with an Integer output ``fault`` (optional String
``fault_reason``, Boolean ``halted``) that turns nonzero is watched until it reports
``halted`` or :data:`FAULT_GRACE_S` pass; then the run fails with :class:`SupervisedStop`
(status ``failed: supervised stop: <reason>``, run.json ``supervised_stop``, CSV complete).

HIL link counters: the final value of every String output named ``link_counters`` (the HIL
adapter's) goes into :attr:`RunResult.link` and run.json ``"link"`` (:mod:`cosim.core.link_report`),
read once more from the FMU when the run fails, so a watchdog trip records its counters.

Every FMI status is checked in one place (:meth:`FmuUnit._call`) and turned into a
:class:`~cosim.core.errors.FmiCallError` with the component name and the FMU's log messages (the FMUs
are instantiated with logging on; a logger callback collects them). FMU instances and their
extraction directories are released on every path through one ``ExitStack``: each instance is
terminated, and freed with fmi2FreeInstance unless it is a pythonfmu FMU, whose free corrupts
the shared interpreter; no library is ever unloaded (see :meth:`FmuUnit.release`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Sequence

from cosim.core.bundles import check_bundle_conflicts, read_bundle_manifest
from cosim.core.errors import RunFailed
from cosim.core.link_report import LINK_COUNTERS_OUTPUT, link_counters, link_slots, run_json_link
from cosim.core.pacing import Pacer
from cosim.core.records import RUN_JSON, TRAJECTORY_CSV, Column, Observer, PacingStats, RunInfo, RunResult
from cosim.core.supervision import FAULT_GRACE_S, StallInjection, SupervisedStop, Supervision
from cosim.core.system import FmuComponent, SystemConfig, outputs_of
from cosim.core.units import Exchange, FmuUnit, ScheduleUnit, SlotPlan
from cosim.core.units_fmi3 import fmu_unit

log = logging.getLogger(__name__)

#: Modules FMUs have brought into this process: {module: (digest, origin)}. One interpreter is
#: shared by every FMU a process loads, so later FMUs are checked against it (see fmu_build).
_PROCESS_BUNDLES: dict[str, tuple[str, str]] = {}


class _RunExtras:
    """Adds ``realtime``, ``supervised_stop``, ``injected_stalls`` and ``link`` to run.json after
    the status file has written it (each only when the run has it)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def on_start(self, run: "RunInfo") -> None:
        pass

    def on_step(self, step: int, t_s: float, values: Sequence[Any]) -> None:
        pass

    def on_end(self, result: RunResult) -> None:
        extras = {"realtime": asdict(result.pacing) if result.pacing is not None else None,
                  "supervised_stop": result.supervised_stop, "injected_stalls": result.injected_stalls,
                  "link": run_json_link(result.link or {})}
        extras = {k: v for k, v in extras.items() if v is not None}
        if not extras or not self.path.is_file():
            return
        doc = json.loads(self.path.read_text())
        doc.update(extras)
        tmp = self.path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(doc, indent=2) + "\n")
        os.replace(tmp, self.path)


# --- the run -------------------------------------------------------------------------------------

#: A connection's value before its first exchange in a Jacobi run, by FMI type.
_ZERO = {"Real": 0.0, "Integer": 0, "Enumeration": 0, "Boolean": False, "String": ""}


def columns_of(system: SystemConfig) -> tuple[Column, ...]:
    """Every output of every component, in step order: the logged columns."""
    cols = []
    for comp in system.components:
        for v in outputs_of(comp):
            cols.append(Column(component=comp.name, variable=v.name, unit=v.unit or "1", type=v.type))
    return tuple(cols)


def _check_bundles(system: SystemConfig) -> list[tuple[str, Any]]:
    manifests = []
    for comp in system.components:
        if isinstance(comp, FmuComponent):
            man = read_bundle_manifest(comp.fmu)
            if man is None:
                log.info("%s: %s has no bundle manifest; shared-module check skipped", comp.name, comp.fmu)
            else:
                manifests.append((comp.name, man))
    check_bundle_conflicts(manifests, _PROCESS_BUNDLES)
    return manifests


def run_system(system: SystemConfig, out_dir: Path, *, observers: Sequence[Observer] = (),
               progress: bool = False, inject_stall: StallInjection | None = None,
               fault_grace_s: float = FAULT_GRACE_S, realtime_priority: bool = True,
               realtime_api: Any = None) -> RunResult:
    """Run ``system`` to its stop time (or its stop condition), writing ``out_dir/trajectory.csv``
    and ``out_dir/run.json``.

    Real-time runs step inside a :class:`cosim.core.realtime.RealtimeSection` (gc frozen and
    disabled, young collections only in slack time, priority raised if the OS allows; all
    restored on every exit path). The pacer's lateness is taken when the components have
    stepped; the observers (the CSV row) run after it, in the step's slack.

    Supervised stop: a component with an Integer output ``fault`` that turns nonzero makes the
    master record it (with the String output ``fault_reason``), keep stepping until that
    component's Boolean output ``halted`` is true or ``fault_grace_s`` have passed (the stop
    condition and the stop time no longer end the run meanwhile), then fail the run with
    :class:`SupervisedStop`: status ``failed: supervised stop: <reason>``, CSV complete.

    Args:
        system: a loaded configuration (:func:`cosim.core.system.load_system`).
        out_dir: created if missing.
        observers: called after the built-in CSV log and status file, in this order.
        progress: show a tqdm bar on stderr (only when stderr is a terminal).
        inject_stall: make the loop stall periodically (soak tests), counted in run.json.
        fault_grace_s: see above (:data:`FAULT_GRACE_S`).
        realtime_priority: try to raise the scheduling priority in a real-time run.
        realtime_api: a :class:`cosim.core.realtime.OsApi` replacing the OS calls (tests).

    Returns:
        The :class:`RunResult` of a completed run.

    Raises:
        RunFailed: the run stopped early (an FMI call failed, an observer raised, a supervised
            stop); ``result`` says how far it got, ``__cause__`` is the original error. run.json
            says ``"failed: ..."`` and the CSV keeps every row written.
        BundleConflictError: two FMUs carry different code under one module name.
        ConfigError: ``inject_stall`` does not fit the step.
    """
    return _Run(system, out_dir, observers=observers, progress=progress, inject_stall=inject_stall,
                fault_grace_s=fault_grace_s, realtime_priority=realtime_priority, realtime_api=realtime_api).run()


class _Run:
    """One run of :func:`run_system`: its outputs, observers, pacing and supervision, and the
    phases (units, initialization, the steps, the outcome) as methods that share them."""

    def __init__(self, system: SystemConfig, out_dir: Path, *, observers: Sequence[Observer], progress: bool,
                 inject_stall: StallInjection | None, fault_grace_s: float, realtime_priority: bool,
                 realtime_api: Any) -> None:
        from cosim.core.realtime import RealtimeSection
        from cosim.core.run_log import CsvLog, ProgressBar, RunStatusFile

        self.system, self.exp = system, system.experiment
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.csv_path, self.json_path = self.out_dir / TRAJECTORY_CSV, self.out_dir / RUN_JSON
        n, dt = self.exp.n_steps, self.exp.step_s
        self.stall = inject_stall
        self.stall_every = inject_stall.period_steps(dt) if inject_stall is not None else 0
        self.stalls = {"duration_s": inject_stall.duration_s, "period_s": inject_stall.period_s, "count": 0,
                       "slept_s": 0.0} if inject_stall is not None else None
        self.columns = columns_of(system)
        self.info = RunInfo(system=system, columns=self.columns, n_steps=n, step_s=dt, out_dir=self.out_dir)
        self.observers: list[Observer] = [RunStatusFile(self.json_path), _RunExtras(self.json_path),
                                          CsvLog(self.csv_path)]
        self.section = RealtimeSection(priority=realtime_priority, api=realtime_api) if system.realtime else None
        self.pacer = (Pacer(dt, self.exp.overrun, capacity=n, on_slack=self.section.collect_young)
                      if self.section is not None else None)
        if progress:
            self.observers.append(ProgressBar())
        self.observers.extend(observers)
        self.slot = {(c.component, c.variable): i for i, c in enumerate(self.columns)}
        self.values: list[Any] = [0.0] * len(self.columns)
        stop = self.exp.stop_when
        self.stop_slot = self.slot[(stop.component, stop.variable)] if stop is not None else -1
        self.supervision = Supervision(system, self.slot, fault_grace_s)
        self.link_slots = link_slots(self.columns)
        self.stop_reason = "stop time reached"
        self.steps_done = 0
        self.started = time.perf_counter()
        self.manifests = _check_bundles(system)

    def pacing(self) -> PacingStats | None:
        if self.pacer is None or self.section is None:
            return None
        rep = self.section.report()
        return self.pacer.stats(gc=rep["gc"], priority=rep["priority"])

    def run(self) -> RunResult:
        try:
            for ob in self.observers:
                ob.on_start(self.info)
            with contextlib.ExitStack() as stack:
                units, xch = self._units(stack)
                try:
                    steppers, exchanged = self._initialize(units, xch)
                    for ob in self.observers:
                        ob.on_step(0, 0.0, self.values)
                    with contextlib.ExitStack() as hot:
                        if self.section is not None:
                            hot.enter_context(self.section)
                        self._steps(steppers, exchanged)
                except BaseException:  # noqa: B036 - read the final counters, then fail as before
                    self._read_link_counters(units)
                    raise
                if self.supervision.record is not None:
                    raise self.supervision.error()
                for unit in units:
                    if isinstance(unit, FmuUnit):
                        unit.terminate()
        except BaseException as exc:  # noqa: B036 - every exit path must mark the run failed
            self._fail(exc)
            raise  # not reached for an Exception: _fail raises RunFailed from it
        result = self._result("completed", stop_reason=self.stop_reason)
        _end_all(self.observers, result)
        return result

    def _units(self, stack: contextlib.ExitStack) -> tuple[list[Any], list[Exchange]]:
        """Every component as a unit (FMUs instantiated) and its exchange with the value cache."""
        system, slot = self.system, self.slot
        units: list[Any] = []
        plans: list[tuple[SlotPlan, SlotPlan]] = []
        for comp in system.components:
            outp, inp = SlotPlan(), SlotPlan()
            for v in outputs_of(comp):
                outp.add(v.type, v.value_reference, slot[(comp.name, v.name)], v.element)
            for con in system.connections:
                if con.target.component == comp.name:
                    var = comp.interface.variables[con.target.variable]  # type: ignore[union-attr]
                    inp.add(var.type, var.value_reference, slot[(con.source.component, con.source.variable)],
                            var.element)
            plans.append((outp, inp))
            units.append(fmu_unit(comp, stack) if isinstance(comp, FmuComponent) else ScheduleUnit(comp))
        for unit in units:
            if isinstance(unit, FmuUnit):
                unit.instantiate()
        for _comp_name, man in self.manifests:
            for module, digest in man.modules.items():
                _PROCESS_BUNDLES.setdefault(module, (digest, f"{man.model_identifier}.fmu (loaded earlier)"))
        return units, [Exchange(u, outp, inp) for u, (outp, inp) in zip(units, plans)]

    def _initialize(self, units: list[Any], xch: list[Exchange]) -> tuple[list[tuple[Any, Exchange, bool]], list[Any]]:
        """Parameters, setup, initialization in step order (Gauss–Seidel: each unit's inputs set
        from the outputs before it); returns the steppers and the values the first step uses."""
        exp, values = self.exp, self.values
        for unit in units:
            if isinstance(unit, FmuUnit):
                unit.set_parameters()
                unit.setup(exp.stop_time_s)
        for x in xch:
            x.read(values)
        jacobi = exp.coupling == "jacobi"
        for unit, x in zip(units, xch):
            if isinstance(unit, FmuUnit):
                if not jacobi:
                    x.write(values)
                unit.exit_initialization()
            x.read(values)
        # Jacobi: the values the units step on, exchanged after every step; before the first,
        # zero, or the outputs of initialization when they are handed over (exchange_after_init).
        if not jacobi:
            exchanged = values
        else:
            exchanged = list(values) if exp.exchange_after_init else [_ZERO[c.type] for c in self.columns]
        # (unit.step, exchange, is_fmu) once, so the loop does no isinstance or dict lookups
        return [(u.do_step, x, isinstance(u, FmuUnit)) for u, x in zip(units, xch)], exchanged

    def _steps(self, steppers: list[tuple[Any, Exchange, bool]], exchanged: list[Any]) -> None:
        """The stepping loop (the hot path: locals only): pace, stall if asked, step every unit
        in order, log the row, then the supervision and the stop condition."""
        n, dt = self.exp.n_steps, self.exp.step_s
        values, pacer, observers, supervision = self.values, self.pacer, self.observers, self.supervision
        stop, stop_slot, stall_every = self.exp.stop_when, self.stop_slot, self.stall_every
        jacobi = exchanged is not values
        if pacer is not None:
            pacer.start()
        for k in range(n):
            t_k, t_next = k * dt, (k + 1) * dt
            if pacer is not None:
                pacer.wait(k)
            if stall_every and k and k % stall_every == 0:
                self._stall()
            for step, x, is_fmu in steppers:
                if is_fmu:
                    x.write(exchanged)
                    step(t_k, dt)
                else:
                    step(t_k, dt, t_next)
                x.read(values)
            if jacobi:
                exchanged[:] = values
            ended = pacer.now() if pacer is not None else 0.0
            self.steps_done = k + 1
            for ob in observers:
                ob.on_step(k + 1, t_next, values)
            if pacer is not None:
                pacer.finished(k, ended)
            if supervision.watch and supervision.check(values, t_next):
                return
            if supervision.record is None and stop is not None and stop.holds(values[stop_slot]):
                self.stop_reason = f"stop_when {stop} met at t = {t_next:.6g} s (step {k + 1} of {n})"
                return

    def _read_link_counters(self, units: list[Any]) -> None:
        """Read the ``link_counters`` outputs once more from the FMUs (a failing step, e.g. a HIL
        watchdog trip, updated them but the master did not read its outputs): best effort, the
        last value read stays when the FMU no longer answers."""
        for unit in units:
            slot = self.link_slots.get(unit.name)
            if slot is None or not isinstance(unit, FmuUnit) or unit.state in ("loaded", "fatal"):
                continue
            var = unit.comp.interface.variables[LINK_COUNTERS_OUTPUT]
            try:
                self.values[slot] = unit.get_values("String", [var.value_reference])[0]
            except Exception as exc:  # noqa: BLE001 - the run is failing already; keep its first error
                log.debug("%s: reading %s after the failure failed: %s", unit.name, LINK_COUNTERS_OUTPUT, exc)

    def _stall(self) -> None:
        """The injected fault itself: the master's loop sleeps (soak tests), counted."""
        assert self.stalls is not None and self.stall is not None
        t_stall = time.monotonic()
        time.sleep(self.stall.duration_s)
        self.stalls["count"] += 1
        self.stalls["slept_s"] += time.monotonic() - t_stall

    def _result(self, status: str, **kw: Any) -> RunResult:
        exp = self.exp
        stalls = self.stalls
        return RunResult(status=status, out_dir=self.out_dir, csv_path=self.csv_path, run_json_path=self.json_path,
                         steps=self.steps_done, n_steps=exp.n_steps, step_s=exp.step_s, stop_time_s=exp.stop_time_s,
                         wall_time_s=time.perf_counter() - self.started, pacing=self.pacing(),
                         injected_stalls=None if stalls is None else {**stalls, "slept_s": round(stalls["slept_s"], 6)},
                         link=link_counters(self.link_slots, self.values) or None, **kw)

    def _fail(self, exc: BaseException) -> None:
        """Mark the run failed (run.json, observers), then raise RunFailed from an Exception."""
        if isinstance(exc, SupervisedStop):
            reason = f"supervised stop: {exc.record['reason']}"
        elif isinstance(exc, KeyboardInterrupt):
            reason = "interrupted"
        else:
            reason = f"{type(exc).__name__}: {exc}"
        result = self._result(f"failed: {reason}", error=str(exc), supervised_stop=self.supervision.record)
        _end_all(self.observers, result)
        if isinstance(exc, Exception):
            raise RunFailed(f"run of {self.system.path} failed after {self.steps_done} of {self.exp.n_steps} "
                            f"steps: {reason}", result) from exc


def _end_all(observers: Sequence[Observer], result: RunResult) -> None:
    """Call every observer's on_end; one that fails is logged and does not stop the others."""
    for ob in observers:
        try:
            ob.on_end(result)
        except Exception:  # the run's own outcome is already decided; report and go on
            log.exception("observer %r failed in on_end", ob)


__all__ = ["columns_of", "run_system"]
