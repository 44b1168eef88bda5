"""The loader's checks of a system against the FMUs' modelDescriptions, and the collector that
turns every problem found into one :class:`ConfigError` (see :mod:`cosim.core.system`).

Internal to the loader: :class:`Problems` collects messages, :func:`near` suggests close names,
:func:`check_stop_when`, :func:`check_parameters` and :func:`check_connections` check names,
causalities, types and units of what a configuration refers to."""

from __future__ import annotations

import difflib
from typing import Any, Mapping, Sequence

from cosim.core.errors import ConfigError
from cosim.core.interface import Variable
from cosim.core.system_records import (Component, Connection, FmuComponent, StopCondition, VarRef, inputs_of,
                                       outputs_of, parse_stop_when)


#: How much less alike than the best match a name may be and still be suggested (difflib ratio).
_NEAR_MARGIN = 0.1


def a_or_an(word: str) -> str:
    return ("an " if word[:1] in "aeiou" else "a ") + word


def near(name: str, candidates: Sequence[str]) -> str:
    """A hint for an unknown ``name``: the close matches among ``candidates``, else what exists.

    Only the matches about as close as the best are named: 'stop_tme_s' suggests 'stop_time_s'
    alone, not also 'step_s' and 'stop_when'."""
    ratios = {c: difflib.SequenceMatcher(None, name, c).ratio() for c in candidates}
    ranked = sorted((c for c in ratios if ratios[c] >= 0.5), key=lambda c: -ratios[c])
    close = [c for c in ranked[:3] if ratios[c] >= ratios[ranked[0]] - _NEAR_MARGIN]
    if close:
        return "did you mean " + ", ".join(repr(c) for c in close) + "?"
    shown = ", ".join(list(candidates)[:12])
    more = ", ..." if len(candidates) > 12 else ""
    return f"it has: {shown}{more}" if candidates else "it has none"


class Problems:
    """Collects every problem of one phase so that one error lists them all.

    ``where`` heads the error (the file); ``top_keys`` are the document's top-level keys, named
    in the hint for one found inside a table (TOML puts keys after a [table] header inside it).
    """

    def __init__(self, where: str, *, top_keys: Sequence[str] = ()) -> None:
        self.where = where
        self.top_keys = tuple(top_keys)
        self.items: list[str] = []

    def add(self, text: str) -> None:
        self.items.append(text)

    def unknown_keys(self, table: Mapping[str, Any], allowed: Sequence[str], prefix: str) -> None:
        for key in table:
            if key not in allowed:
                hint = near(key, allowed)
                if prefix and key in self.top_keys:
                    hint = f"top-level '{key}' must come before the first [table] header"
                self.add(f"unknown key '{prefix}{key}' ({hint})")

    def raise_if_any(self) -> None:
        """Raises: ConfigError listing every problem collected, if there is one."""
        if self.items:
            head = f"{self.where}: {len(self.items)} problem{'s' if len(self.items) > 1 else ''}"
            raise ConfigError(head + ":\n  " + "\n  ".join(self.items))


def check_stop_when(text: Any, components: Mapping[str, Component], p: Problems) -> StopCondition | None:
    """The parsed ``stop_when`` if it names an existing numeric output, else None (problem added)."""
    try:
        cond = parse_stop_when(text)
    except ConfigError as exc:
        p.add(str(exc))
        return None
    comp = components.get(cond.component)
    if comp is None:
        p.add(f"experiment.stop_when: no component {cond.component!r} ({near(cond.component, list(components))})")
        return None
    outs = {v.name: v for v in outputs_of(comp)}
    var = outs.get(cond.variable)
    if var is None:
        p.add(f"experiment.stop_when: {cond.component!r} has no output {cond.variable!r} "
              f"({_side_hint(comp, cond.variable, 'output')}{near(cond.variable, list(outs))})")
        return None
    if var.type not in ("Real", "Integer", "Enumeration", "Boolean"):
        p.add(f"experiment.stop_when: {cond.component}.{cond.variable} is a {var.type}, expected a number")
        return None
    return cond


def check_parameters(comp: FmuComponent, values: Mapping[str, Any], p: Problems, *,
                     labels: Mapping[str, str] | None = None) -> None:
    """Add a problem for every entry of ``values`` that is not a parameter of ``comp``'s FMU or
    does not fit its type. Each problem is headed by where the value came from: ``labels[name]``
    (e.g. ``--set controller.tau_max``), else the file's ``components.NAME.parameters.KEY``."""
    iface = comp.interface
    param_names = iface.names("parameter")
    for name, value in values.items():
        where = (labels or {}).get(name, f"components.{comp.name}.parameters.{name}")
        var = iface.variables.get(name)
        if var is None:
            p.add(f"{where}: expected a parameter of {iface.model_identifier}, it has no variable "
                  f"{name!r} ({near(name, param_names)})")
        elif var.causality != "parameter":
            p.add(f"{where}: expected a parameter of {iface.model_identifier}, {name!r} is "
                  f"{a_or_an(var.causality)}, not a parameter ({near(name, param_names)})")
        elif (expected := _check_value(var, value)) is not None:
            p.add(f"{where}: expected {expected} ({var.type}), got {value!r}")


def _check_value(var: Variable, value: Any) -> str | None:
    """None if ``value`` fits ``var``'s type, else what was expected."""
    if var.type == "Real":
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        return None if ok else "a number"
    if var.type in ("Integer", "Enumeration"):
        return None if isinstance(value, int) and not isinstance(value, bool) else "an integer"
    if var.type == "Boolean":
        return None if isinstance(value, bool) else "true or false"
    if var.type == "String":
        return None if isinstance(value, str) else "a string"
    return f"a type the master can set (not {var.type})"


def check_connections(raw: Any, components: Mapping[str, Component], p: Problems) -> list[Connection]:
    """The ``connections`` list resolved (wildcards expanded) and checked: names, sides, types,
    units, every input driven once. A bad entry adds its problems and is left out."""
    if not isinstance(raw, list):
        p.add(f"connections: expected a list of [source, target] pairs, got {raw!r}")
        return []
    out: list[Connection] = []
    driven: dict[str, str] = {}
    for i, pair in enumerate(raw):
        where = f"connections[{i}]"
        refs = _connection_ends(pair, components, p, where)
        if refs is None:
            continue
        src, tgt = refs
        s_comp, t_comp = components[src[0]], components[tgt[0]]
        s_out = {v.name: v for v in outputs_of(s_comp)}
        t_in = {v.name: v for v in inputs_of(t_comp)}
        if src[1] == "*":
            names = [n for n in s_out if n in t_in]
            if not names:
                p.add(f"{where}: {src[0]!r} and {tgt[0]!r} share no output->input names "
                      f"({src[0]} outputs: {', '.join(list(s_out)[:8])}; "
                      f"{tgt[0]} inputs: {', '.join(list(t_in)[:8])})")
                continue
            pairs = [(n, n) for n in names]
        else:
            pairs = [(src[1], tgt[1])]
        for s_name, t_name in pairs:
            s_var, t_var = s_out.get(s_name), t_in.get(t_name)
            label = f"{where} {src[0]}.{s_name} -> {tgt[0]}.{t_name}"
            if s_var is None:
                p.add(f"{label}: {src[0]!r} has no output {s_name!r} "
                      f"({_side_hint(s_comp, s_name, 'output')}{near(s_name, list(s_out))})")
            if t_var is None:
                p.add(f"{label}: {tgt[0]!r} has no input {t_name!r} "
                      f"({_side_hint(t_comp, t_name, 'input')}{near(t_name, list(t_in))})")
            if s_var is None or t_var is None or not _compatible(s_var, t_var, p, label):
                continue
            key = f"{tgt[0]}.{t_name}"
            if key in driven:
                p.add(f"{label}: input {key} is already driven by {driven[key]}")
                continue
            driven[key] = f"{src[0]}.{s_name}"
            out.append(Connection(source=VarRef(component=src[0], variable=s_name),
                                  target=VarRef(component=tgt[0], variable=t_name)))
    return out


def _connection_ends(pair: Any, components: Mapping[str, Component], p: Problems,
                     where: str) -> tuple[tuple[str, str], tuple[str, str]] | None:
    """``(source, target)`` as (component, variable) of existing components, with a wildcard on
    both sides or neither; else None (problems added)."""
    if not (isinstance(pair, list) and len(pair) == 2):
        p.add(f"{where}: expected [\"source.output\", \"target.input\"], got {pair!r}")
        return None
    src, tgt = _split_ref(pair[0], p, where), _split_ref(pair[1], p, where)
    if src is None or tgt is None:
        return None
    ok = True
    for comp, role in ((src[0], "source"), (tgt[0], "target")):
        if comp not in components:
            p.add(f"{where}: {role} component {comp!r} does not exist ({near(comp, list(components))})")
            ok = False
    if not ok:
        return None
    if (src[1] == "*") != (tgt[1] == "*"):
        p.add(f"{where}: a wildcard connects 'a.*' to 'b.*', got {pair!r}")
        return None
    return src, tgt


def _split_ref(text: Any, p: Problems, where: str) -> tuple[str, str] | None:
    if not isinstance(text, str) or "." not in text:
        p.add(f"{where}: expected 'component.variable', got {text!r}")
        return None
    comp, _, var = text.partition(".")
    return comp, var


def _compatible(s_var: Variable, t_var: Variable, p: Problems, label: str) -> bool:
    """True if output ``s_var`` may drive input ``t_var`` (same type, no unit conflict)."""
    if s_var.type != t_var.type:
        p.add(f"{label}: type mismatch, {s_var.type} output to {t_var.type} input")
        return False
    if s_var.unit is not None and t_var.unit is not None and s_var.unit != t_var.unit:
        p.add(f"{label}: unit mismatch, {s_var.unit!r} output to {t_var.unit!r} input")
        return False
    return True


def _side_hint(comp: Component, name: str, wanted: str) -> str:
    if isinstance(comp, FmuComponent):
        var = comp.interface.variables.get(name)
        if var is not None:
            return f"{name!r} is {a_or_an(var.causality)}, not {a_or_an(wanted)}; "
    return ""
