"""Range and choice checks of configuration fields, as data: one check per field, one message format.

A field of :class:`~fmu_controller.mpc_config.MpcConfig` or
:class:`~fmu_controller.supervisor.SupervisorConfig` declares its default and its check together
(:func:`checked`); the configuration's ``__post_init__`` runs :func:`check_fields`, the FMU's
parameter table (:mod:`fmu_controller.controller_spec`) carries the check of the field each row
sets, and the native build writes the same checks as C (:mod:`fmu_controller.native_config_table`)
with the text of :attr:`Check.expected`. So a check and its message are written once, here, and the
C reads them from the same data.

Every message reads ``"<field>: expected <expected>, got <repr(value)>"``. Checks that relate fields
(lower below upper bounds, the path, a weight preset) stay with the configuration that has them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from fmu_controller.errors import MpcConfigError

#: Check kinds: a finite real in a range, an integer in a range, one of some strings.
KINDS = ("real", "integer", "choice")


@dataclass(frozen=True)
class Check:
    """What a field accepts. ``low``/``high``: bounds (None: unbounded), ``low_open``/``high_open``:
    the bound itself excluded. ``noun``: what a real is called in the message ("number", "weight").
    ``optional``: None is accepted too (the FMU writes it as 0). ``note``: said after the
    expectation, in parentheses. ``text``: the whole expectation, when the default wording would
    not say it (it is then the message's, the bounds still the check's)."""

    kind: str
    low: float | int | None = None
    high: float | int | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple[str, ...] = ()
    noun: str = "number"
    optional: bool = False
    note: str = ""
    text: str = ""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"Check.kind: expected one of {list(KINDS)}, got {self.kind!r}")
        if (self.kind == "choice") != bool(self.choices):
            raise ValueError(f"Check.choices: expected choices exactly for a choice check, got {self.choices!r}")

    @property
    def expected(self) -> str:
        """The expectation of the message: "a finite number > 0", "an integer from 1 to 1000 (steps)"."""
        if self.text:
            return self.text
        if self.kind == "choice":
            text = f"one of {list(self.choices)}"
        elif self.low is not None and self.high is not None:
            if self.kind == "integer":
                text = f"an integer from {self.low} to {self.high}"
            else:
                text = (f"a {self.noun} in {'(' if self.low_open else '['}{self.low}, "
                        f"{self.high}{')' if self.high_open else ']'}")
        elif self.low is None and self.high is None:
            text = f"a finite {self.noun}"
        else:
            op, bound = (">" if self.low_open else ">=", self.low) if self.low is not None else (
                "<" if self.high_open else "<=", self.high)
            text = f"an integer {op} {bound}" if self.kind == "integer" else f"a finite {self.noun} {op} {bound}"
        if self.note:
            text += f" ({self.note})"
        return f"None or {text}" if self.optional else text

    def accepts(self, value: Any) -> bool:
        """Whether ``value`` passes (a bool is no number here)."""
        if value is None:
            return self.optional
        if self.kind == "choice":
            return isinstance(value, str) and value in self.choices
        if isinstance(value, bool):
            return False
        if self.kind == "integer":
            if not isinstance(value, int):
                return False
        elif not (isinstance(value, (int, float)) and math.isfinite(value)):
            return False
        return self.in_range(value)

    def in_range(self, value: float | int) -> bool:
        """Whether a number lies within the bounds (the finite and type tests aside)."""
        if self.low is not None and not (value > self.low if self.low_open else value >= self.low):
            return False
        return self.high is None or (value < self.high if self.high_open else value <= self.high)

    def lead(self, field: str) -> str:
        """The message before the value: ``"<field>: expected <expected>, got "`` (the C prints it so)."""
        return f"{field}: expected {self.expected}, got "

    def message(self, field: str, value: Any) -> str:
        return f"{self.lead(field)}{value!r}"

    def rejected_values(self) -> tuple[Any, ...]:
        """Values this check refuses, one per way to fail (for tests that reject a new field's values)."""
        if self.kind == "choice":
            return ("",)
        number = int if self.kind == "integer" else float
        out: list[Any] = []
        if self.low is not None:
            out.append(number(self.low if self.low_open else self.low - 1))
        if self.high is not None:
            out.append(number(self.high if self.high_open else self.high + 1))
        if self.kind == "real":
            out.append(math.nan)
        return tuple(out)


def real(*, low: float | None = None, high: float | None = None, low_open: bool = False, high_open: bool = False,
         noun: str = "number", optional: bool = False, note: str = "", text: str = "") -> Check:
    return Check("real", low, high, low_open, high_open, noun=noun, optional=optional, note=note, text=text)


def integer(*, low: int | None = None, high: int | None = None, note: str = "", text: str = "") -> Check:
    return Check("integer", low, high, note=note, text=text)


def choice(choices: tuple[str, ...]) -> Check:
    return Check("choice", choices=tuple(choices))


#: The checks several fields share.
FINITE = real()
POSITIVE = real(low=0, low_open=True)
WEIGHT = real(low=0, noun="weight")
AT_LEAST_ONE = integer(low=1)


def checked(default: Any, check: Check) -> Any:
    """A dataclass field with ``default`` whose values ``check`` judges (:func:`check_fields`)."""
    return dataclasses.field(default=default, metadata={"check": check})


def field_check(config: type, name: str) -> Check | None:
    """The check of ``config``'s field ``name`` (None: the field has none, or no such field)."""
    fields = {f.name: f for f in dataclasses.fields(config)}
    return fields[name].metadata.get("check") if name in fields else None


def check_fields(config: Any) -> None:
    """Run every field check of ``config`` in field order; MpcConfigError naming the first failure.
    An accepted real is stored as a float."""
    for f in dataclasses.fields(config):
        check = f.metadata.get("check")
        if check is None:
            continue
        value = getattr(config, f.name)
        if not check.accepts(value):
            raise MpcConfigError(check.message(f.name, value), field=f.name)
        if check.kind == "real" and value is not None:
            object.__setattr__(config, f.name, float(value))
