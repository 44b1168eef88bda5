"""The generated C of the native controller: per shipped horizon, the QP pieces and the answer check.

For every horizon n the Python controller runs two casadi functions as generated C
(:func:`fmu_controller.solve_path.qp_parts_function` and
:func:`fmu_controller.answer_check.answer_check_function`); the native controller compiles the
same generated code, so its numbers are the Python controller's. One file per horizon
(``nm_generated_<n>.c``) holds both functions behind ``int f(const double *in, double *out)``
wrappers, and ``nm_generated.c`` holds the table of horizons (:c:type:`nm_horizon` in
nm_types.h) with every offset read from the Python layouts, so a layout change reaches the C by
regenerating, never by editing numbers by hand.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Iterable

from fmu_controller import answer_check
from fmu_controller.mpc_build import BUNDLED_HORIZONS
from fmu_controller.mpc_problem import CONFIG_PARAMETERS, decision_layout, parameter_layout, qp_parts_layout, row_count
from fmu_controller.solve_path import qp_parts_function
from plant_models import params as P

#: nm_types.h struct fields -> the layout piece whose start they hold ("size": the layout's size).
PARAM_FIELDS = ("size", "theta0", "v0", "xi0", "a_bar", "s_bar", "tau0", "mp", "mv", "theta_post", "p_d", "dp_d",
                "config")
PARTS_FIELDS = ("size", "jt", "ds", "sqrt_w_s", "blocks", "mp", "mv", "g", "w_sigma", "theta0", "v0", "tau0", "mp_v0",
                "theta_min", "theta_max", "v_min", "v_max", "a_min", "a_max", "tau_min", "tau_max", "c_up", "c_low")
CHECK_IN_FIELDS = ("size", "z", "theta0", "v0", "xi0", "tau0", "mp", "mv", "bounds")
CHECK_OUT_FIELDS = ("size", "theta", "v", "s", "xi", "tau", "worst")
#: Struct fields named otherwise than their layout piece: the first piece of a constant tail.
FIELD_PIECE = {"config": next(iter(CONFIG_PARAMETERS)), "bounds": answer_check.BOUND_INPUTS[0][0]}

TABLE_FILE = "nm_generated.c"


def horizon_file(n: int) -> str:
    return f"nm_generated_{n}.c"


def layout_offsets(layout: Any, fields: Iterable[str]) -> dict[str, int]:
    """``{field: offset}`` of ``layout`` for the struct ``fields`` (``size``: its size)."""
    return {f: layout.size if f == "size" else layout[FIELD_PIECE.get(f, f)].start for f in fields}


def horizon_layouts(n: int) -> dict[str, dict[str, int]]:
    """The offsets of the four layouts of horizon ``n``, as the nm_horizon struct holds them."""
    return {"p": layout_offsets(parameter_layout(n), PARAM_FIELDS),
            "parts": layout_offsets(qp_parts_layout(n), PARTS_FIELDS),
            "check_in": layout_offsets(answer_check.input_layout(n), CHECK_IN_FIELDS),
            "check_out": layout_offsets(answer_check.output_layout(n), CHECK_OUT_FIELDS)}


def function_names(n: int) -> tuple[str, str]:
    """The C names of horizon ``n``'s wrappers (QP pieces, answer check)."""
    return f"nm_qp_parts_{n}", f"nm_answer_check_{n}"


def _wrapper(name: str, cs_name: str, fn: Any) -> str:
    # The work arrays are locals: several controllers may run the same function at once.
    n_arg, n_res = max(fn.sz_arg(), 1), max(fn.sz_res(), 1)
    n_iw, n_w = max(fn.sz_iw(), 1), max(fn.sz_w(), 1)
    return (f"/* {fn.name()}({fn.name_in(0)}[{fn.nnz_in(0)}]) -> {fn.name_out(0)}[{fn.nnz_out(0)}], casadi's code above. */\n"
            f"int {name}(const double *in, double *out) {{\n"
            f"  const casadi_real *arg[{n_arg}] = {{0}};\n"
            f"  casadi_real *res[{n_res}] = {{0}};\n"
            f"  casadi_int iw[{n_iw}];\n"
            f"  casadi_real w[{n_w}];\n"
            f"  arg[0] = in;\n"
            f"  res[0] = out;\n"
            f"  return {cs_name}(arg, res, iw, w, 0);\n"
            f"}}\n")


#: casadi's fmax, one call of the C library's fmax per use (the answer check has about 600 a
#: step), is replaced by the same function inlined (INLINE_FMAX): glibc's fmax gives the larger
#: operand, the first of two equal ones (fmax(+0, -0) is +0, fmax(-0, +0) is -0), and the other
#: operand for a NaN (measured). tests/native/test_generated.py holds the maxima to the Python's
#: bit for bit, signs of zero included.
CASADI_FMAX = """casadi_real casadi_fmax(casadi_real x, casadi_real y) {
/* Pre-c99 compatibility */
#if __STDC_VERSION__ < 199901L
  return x>y ? x : y;
#else
  return fmax(x, y);
#endif
}"""
INLINE_FMAX = """static inline casadi_real casadi_fmax(casadi_real x, casadi_real y) {
  return (x >= y || y != y) ? x : y;
}"""


def horizon_source(n: int, dt: float = P.STEP_S) -> str:
    """The C of horizon ``n``: casadi's code of both functions, then the two wrappers."""
    import casadi as ca

    parts_name, check_name = function_names(n)
    fns = [(parts_name, qp_parts_function(n, dt)), (check_name, answer_check.answer_check_function(n, dt))]
    gen = ca.CodeGenerator(f"nm_gen_{n}", {"with_header": False, "casadi_int": "long long int", "with_export": False})
    for _, fn in fns:
        gen.add(fn)
    code = gen.dump()
    if CASADI_FMAX not in code:
        raise RuntimeError("native_sources: casadi's fmax is not the one INLINE_FMAX stands in for "
                           f"(casadi {ca.__version__}); compare the two")
    code = code.replace(CASADI_FMAX, INLINE_FMAX)
    # casadi names the exported symbols after the Function (the same for every horizon); renamed
    # per horizon so all horizons link into one library. Only whole identifiers change.
    for name, fn in fns:
        code = re.sub(rf"\b{re.escape(fn.name())}(\w*)\b", rf"{name}_cs\1", code)
    head = (f"/* Generated by fmu_controller/native_sources.py for horizon N = {n}, dt = {dt!r} s: the casadi C of\n"
            f" * solve_path.qp_parts_function and answer_check.answer_check_function. Do not edit. */\n")
    tail = "\n".join(_wrapper(name, f"{name}_cs", fn) for name, fn in fns)
    return head + code + "\n" + tail


def _struct(values: dict[str, int]) -> str:
    return "{" + ", ".join(str(v) for v in values.values()) + "}"


def table_source(horizons: Iterable[int]) -> str:
    """The C of nm_horizon_list, nm_horizon_count, nm_horizon_find and the nm_horizon table."""
    horizons = tuple(horizons)
    lines = ["/* Generated by fmu_controller/native_sources.py: the shipped horizons and their layouts",
             " * (mpc_problem.parameter_layout, qp_parts_layout, answer_check.input_layout/output_layout). */",
             '#include "nm_types.h"', ""]
    for n in horizons:
        parts_name, check_name = function_names(n)
        lines += [f"int {parts_name}(const double *in, double *out);", f"int {check_name}(const double *in, double *out);"]
    lines += ["", "static const nm_horizon horizons[] = {"]
    for n in horizons:
        lay = horizon_layouts(n)
        parts_name, check_name = function_names(n)
        lines.append(f"  {{{n}, {_struct(lay['p'])},\n   {_struct(lay['parts'])},\n   {_struct(lay['check_in'])}, "
                     f"{_struct(lay['check_out'])},\n   {decision_layout(n).size}, {row_count(n)}, "
                     f"{parts_name}, {check_name}}},")
    lines += ["};", "",
              f"const int nm_horizon_list[] = {{{', '.join(map(str, horizons))}}};",
              f"const int nm_horizon_count = {len(horizons)};", "",
              "/* The horizon table entry of n (mpc_build: the horizons an FMU is built for). */",
              "const nm_horizon *nm_horizon_find(int n) {",
              "  int i;",
              f"  for (i = 0; i < {len(horizons)}; i++)",
              "    if (horizons[i].n == n) return &horizons[i];",
              "  return NULL;",
              "}", ""]
    return "\n".join(lines)


def write_horizon_sources(out_dir: Path, horizons: Iterable[int] = BUNDLED_HORIZONS, dt: float = P.STEP_S) -> list[Path]:
    """Write ``nm_generated_<n>.c`` per horizon and ``nm_generated.c`` into ``out_dir``; returns them
    (the declarations they implement are in nm_types.h)."""
    horizons = tuple(horizons)
    if not horizons or len(set(horizons)) != len(horizons):
        raise ValueError(f"horizons: expected distinct horizons, got {horizons}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for n in horizons:
        path = out_dir / horizon_file(n)
        path.write_text(horizon_source(n, dt))
        written.append(path)
    path = out_dir / TABLE_FILE
    path.write_text(table_source(horizons))
    written.append(path)
    return written
