"""Simulating an exported SSP archive (:mod:`cosim.tools.ssp_export`) with fmpy.ssp.

:func:`simulate_with_fmpy` runs stock ``fmpy.ssp.simulation.simulate_ssp`` (a Jacobi master);
:func:`replay_ssp` steps the default SSD as its master annotation says (Gauss–Seidel, the default
coupling of ``python -m cosim run``) with fmpy.ssp's own parts. Run both in a child
process (:func:`cosim.core.isolation.run_in_subprocess`). What the archive holds:
:mod:`cosim.tools.ssp_export`.

What fmpy 0.3.32's ``fmpy.ssp`` makes of it (read in its source, ``fmpy/ssp/*.py``): ``read_ssd``
validates ``SystemStructure.ssd`` against the SSP 1.0 schema and parses components, connectors,
connections and parameter bindings (inline or ``.ssv``); it ignores units, annotations (the step
too: pass ``step_size``), the default experiment and other SSD files. ``simulate_ssp`` applies
only the ``parameter_set`` it is given (never the SSD's own bindings: pass
``ssd.system.parameterBindings[0].parameterValues[0]``, see :func:`bound_parameter_set`), sets
Real/Integer/Boolean only (no String parameters), starts every connector at 0.0, steps the
components as a Jacobi master (every component steps on the values of the previous step, then the
connections are applied) with ``time += step_size``, and labels each row with the time at the start
of the step whose results it holds. It frees each instance (fmi2FreeInstance and library unload) at
the end, which pythonfmu FMUs do not survive in a process that goes on: run it in a child process
(:mod:`cosim.core.isolation`).
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any, Sequence

from cosim.tools.ssp_export import SSD_NAME, SspExportError
from plant_models.params import STEP_S


def bound_parameter_set(ssp: Path) -> Any:
    """The parameter set bound at the root of the default SSD, as fmpy's ``ParameterSet``.

    ``fmpy.ssp.simulation.simulate_ssp`` reads the SSD's bindings but applies only the set passed
    to it; this is the one to pass.

    Raises:
        SspExportError: the SSD binds no parameter set at its root.
    """
    from fmpy.ssp.ssd import read_ssd

    ssd = read_ssd(str(ssp))
    for binding in ssd.system.parameterBindings:
        for pset in binding.parameterValues:
            return pset
    raise SspExportError(f"{ssp}: {SSD_NAME} binds no parameter set at its root system")


def _columns(names: Sequence[str], available: Sequence[str], ssp: Path) -> None:
    missing = [n for n in names if n not in available]
    if missing:
        raise SspExportError(f"{ssp}: no connectors {missing} in {SSD_NAME}")


def simulate_with_fmpy(ssp: Path, stop_time_s: float, *, names: Sequence[str]) -> dict[str, list[float]]:
    """Simulate the archive's default SSD with stock ``fmpy.ssp.simulation.simulate_ssp``.

    10 ms steps, the SSD's bound parameter set (:func:`bound_parameter_set`). Returns
    {"time": [...], name: [...]} for ``names`` (``component.connector``); row i holds the values
    after fmpy's step i, which fmpy labels with the step's start time (≈ i·0.01 s, accumulated).
    Run it in a child process (see the module docstring): fmpy frees the instances.

    Raises:
        SspExportError: a name that is no connector of the SSD.
        Exception: whatever fmpy raises (a failing FMI call).
    """
    from fmpy.ssp.simulation import simulate_ssp

    result = simulate_ssp(str(ssp), stop_time=stop_time_s, step_size=STEP_S,
                          parameter_set=bound_parameter_set(ssp))
    _columns(names, result.dtype.names, ssp)
    return {n: [float(v) for v in result[n]] for n in ("time", *names)}


def replay_ssp(ssp: Path, stop_time_s: float, *, names: Sequence[str]) -> dict[str, list[float]]:
    """Step the archive's default SSD as its master annotation says, with fmpy.ssp's own parts.

    ``read_ssd``, ``get_connections``, ``instantiate_fmu`` (with the bound parameter set) and
    ``do_step`` of ``fmpy.ssp`` do the work; only the loop is this function's: Gauss–Seidel in the
    SSD's component order (connections applied after each component), every connector starting
    from its source's value after initialization, t_k = k·0.01 s. That is the default coupling of
    ``python -m cosim run``; ``simulate_ssp`` itself steps as ``--coupling jacobi`` does.

    Returns the same layout as :func:`simulate_with_fmpy` (row i = after step i, ``time`` = t_i).
    The instances are terminated, not freed (pythonfmu, see :mod:`cosim.core.master`); run it in a
    child process that ends with os._exit (:func:`cosim.core.isolation.run_in_subprocess`).

    Raises:
        SspExportError: a name that is no connector of the SSD.
    """
    from fmpy import extract
    from fmpy.ssp.simulation import add_path, do_step, get_value, instantiate_fmu
    from fmpy.ssp.ssd import find_components, find_connectors, get_connections, read_ssd

    ssd = read_ssd(str(ssp))
    add_path(ssd.system)
    components = find_components(ssd.system)
    connectors = {c.path: c for c in find_connectors(ssd.system)}
    _columns(names, list(connectors), ssp)
    connections = get_connections(ssd.system)
    n_steps = int(round(stop_time_s / STEP_S))
    params = bound_parameter_set(ssp)
    with tempfile.TemporaryDirectory(prefix="cosim_ssp_") as unzip:
        extract(str(ssp), unzipdir=unzip)
        for c in connectors.values():
            c.value = 0.0
        for comp in components:
            instantiate_fmu(comp, unzip, 0.0, stop_time_s, params)

        def propagate(source_component: Any = None) -> None:
            for a, b in connections:
                if source_component is None or a.parent is source_component:
                    b.value = a.value

        for comp in components:
            for c in comp.connectors:
                if c.kind == "output":
                    c.value = get_value(comp, c.name)
        propagate()
        rows: dict[str, list[float]] = {n: [] for n in ("time", *names)}
        for k in range(n_steps):
            for comp in components:
                do_step(comp, k * STEP_S, STEP_S)
                propagate(comp)
            rows["time"].append(k * STEP_S)
            for n in names:
                rows[n].append(float(connectors[n].value))
        for comp in components:
            comp.fmu.terminate()  # not freed: pythonfmu's free corrupts the shared interpreter
    return rows
