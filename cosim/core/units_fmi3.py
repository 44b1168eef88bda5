"""An FMI 3.0 co-simulation FMU behind the same boundary as an FMI 2.0 one (:class:`Fmu3Unit`).

The master sees scalars (:mod:`cosim.core.interface`: an array is one variable per element); here
they become FMI 3.0 calls. A read gets each array the plan touches whole (``fmi3GetFloat64`` of
its value reference, every element) and picks the elements; a write sets whole arrays too, the
elements no connection feeds keeping their start values (an FMI 3.0 set gives every element of an
array). Types: the FMI 3.0 type of each variable (:attr:`Variable.fmi_type`), one call per type.
Log messages come through a callback of this instance (FMI 3.0's logger has an environment
pointer, not the instance name, so no routing table is needed); statuses are checked in
:meth:`FmuUnit._call` as for FMI 2.0. Without event mode, no early return: after initialization
the instance is in step mode.
"""

from __future__ import annotations

import contextlib
import operator
from typing import Any, Callable, Sequence

from fmpy.fmi3 import (FMU3Slave, fmi3Boolean, fmi3Float32, fmi3Float64, fmi3Int8, fmi3Int16, fmi3Int32, fmi3Int64,
                       fmi3UInt8, fmi3UInt16, fmi3UInt32, fmi3UInt64, fmi3ValueReference)

from cosim.core.errors import FmiCallError
from cosim.core.system_records import FmuComponent
from cosim.core.units import FmuUnit

_CTYPE = {"Float64": fmi3Float64, "Float32": fmi3Float32, "Int8": fmi3Int8, "UInt8": fmi3UInt8, "Int16": fmi3Int16,
          "UInt16": fmi3UInt16, "Int32": fmi3Int32, "UInt32": fmi3UInt32, "Int64": fmi3Int64, "UInt64": fmi3UInt64,
          "Boolean": fmi3Boolean, "Enumeration": fmi3Int64}
#: FMI 3.0 Enumerations are got and set as Int64.
_CALL_TYPE = {"Enumeration": "Int64"}


def _start_of(var: Any) -> Any:
    """A variable's start as the value an FMI 3.0 set takes (0 when it has none)."""
    if var.start is None:
        return "" if var.type == "String" else 0
    if var.type == "Real":
        return float(var.start)
    if var.type == "Boolean":
        return var.start in ("true", "1")
    if var.type == "String":
        return var.start
    return int(var.start)


class Fmu3Unit(FmuUnit):
    """One FMI 3.0 co-simulation instance (fmpy's FMU3Slave; exitInitializationMode, doStep and
    terminate are FmuUnit's: fmpy names them alike)."""

    PREFIX = "fmi3"

    def _load(self, unzip: str) -> Any:
        iface = self.comp.interface
        # per (value reference): the FMI 3.0 type, the element count and each element's start
        self._arrays: dict[int, tuple[str, int, list[Any]]] = {}
        for v in iface.variables.values():
            typ, n, starts = self._arrays.setdefault(v.value_reference, (v.fmi_type, v.elements, [None] * v.elements))
            starts[v.element] = _start_of(v)
        return FMU3Slave(guid=iface.guid, unzipDirectory=unzip, modelIdentifier=iface.model_identifier,
                         instanceName=self.name)

    def _log_message(self, _env: Any, status: int, _category: bytes | None, message: bytes | None) -> None:
        self.on_log(status, (message or b"").decode("utf-8", "replace"))

    def instantiate(self) -> None:
        self._instantiate("fmi3InstantiateCoSimulation",
                          lambda: self.fmu.instantiate(loggingOn=True, logMessage=self._log_message))

    def setup(self, stop_time_s: float) -> None:
        self._call("fmi3EnterInitializationMode", self.fmu.enterInitializationMode, None, 0.0, stop_time_s)
        self.state = "initializing"

    def release(self) -> None:
        """Terminate if needed and free the instance; never unload the library (see FmuUnit.release)."""
        if self.state in ("loaded", "freed", "kept"):
            return
        if self.state in ("initializing", "initialized"):
            try:
                self.fmu.terminate()
            except Exception as exc:  # noqa: BLE001 - already failing: keep the first error
                self.on_log(1, f"fmi3Terminate during cleanup failed: {exc}")
        self.fmu.fmi3FreeInstance(self.fmu.component)
        self.fmu.component = None
        self.state = "freed"

    def _blocks(self, vrs: Sequence[int], elements: Sequence[int]) -> tuple[list[int], int, list[int]]:
        """The arrays ``vrs`` touch (each once, in order), their values in all, and where each
        (vr, element) sits among those values."""
        arrays: list[int] = []
        for vr in vrs:
            if vr not in arrays:
                arrays.append(vr)
        offset, at = {}, 0
        for vr in arrays:
            offset[vr] = at
            at += self._arrays[vr][1]
        elements = list(elements) or [0] * len(vrs)
        return arrays, at, [offset[vr] + e for vr, e in zip(vrs, elements)]

    def _function(self, vr: int, verb: str) -> tuple[str, Callable[..., Any], str]:
        fmi_type = self._arrays[vr][0]
        name = f"fmi3{verb}{_CALL_TYPE.get(fmi_type, fmi_type)}"
        return name, getattr(self.fmu, name), fmi_type

    def get_values(self, typ: str, vrs: list[int], elements: Sequence[int] = ()) -> list[Any]:
        return self.reader(typ, vrs, elements)()

    def reader(self, typ: str, vrs: list[int], elements: Sequence[int] = ()) -> Callable[[], list[Any]]:
        """A getter for the elements ``(vrs[i], elements[i])`` on buffers allocated once."""
        arrays, n, where = self._blocks(vrs, elements)
        name, fn, fmi_type = self._function(arrays[0], "Get")
        if fmi_type == "String":
            getter = self.fmu.getString

            def get_strings() -> list[Any]:
                got = self._call(name, getter, arrays, n)
                return [got[i] for i in where]
            return get_strings
        self._check_one_type(arrays, fmi_type)
        vr = (fmi3ValueReference * len(arrays))(*arrays)
        buf = (_CTYPE[fmi_type] * n)()
        pick, component, call = operator.itemgetter(*where), self.fmu.component, self._call
        single = len(where) == 1

        def get() -> list[Any]:
            call(name, fn, component, vr, len(arrays), buf, n)
            picked = pick(buf)
            return [picked] if single else list(picked)
        return get

    def writer(self, typ: str, vrs: list[int], elements: Sequence[int] = ()) -> Callable[[Sequence[Any]], None]:
        """A setter of whole arrays: the elements given, the others at their starts."""
        arrays, n, where = self._blocks(vrs, elements)
        name, fn, fmi_type = self._function(arrays[0], "Set")
        full = [s for vr in arrays for s in self._arrays[vr][2]]
        if fmi_type == "String":
            setter = self.fmu.setString

            def put_strings(values: Sequence[Any]) -> None:
                for i, v in zip(where, values):
                    full[i] = str(v)
                self._call(name, setter, arrays, full)
            return put_strings
        self._check_one_type(arrays, fmi_type)
        vr = (fmi3ValueReference * len(arrays))(*arrays)
        buf = (_CTYPE[fmi_type] * n)(*full)
        component, call = self.fmu.component, self._call

        def put(values: Sequence[Any]) -> None:
            for i, v in zip(where, values):
                buf[i] = v
            call(name, fn, component, vr, len(arrays), buf, n)
        return put

    def set_values(self, typ: str, vrs: list[int], values: list[Any], elements: Sequence[int] = ()) -> None:
        self.writer(typ, vrs, elements)(values)

    def set_parameters(self) -> None:
        """Each parameter set once; an array parameter's other elements keep their starts (or the
        values set before: they are remembered as its starts)."""
        for name, value in self.comp.parameters.items():
            var = self.comp.interface.variables[name]
            self.set_values(var.type, [var.value_reference], [value], [var.element])
            self._arrays[var.value_reference][2][var.element] = value

    def _check_one_type(self, arrays: Sequence[int], fmi_type: str) -> None:
        other = [vr for vr in arrays if self._arrays[vr][0] != fmi_type]
        if other:
            raise FmiCallError(component=self.name, function=f"fmi3Get/Set{fmi_type}", status=-1,
                               messages=[f"value references {other} are not {fmi_type} (the master groups by "
                                         f"its type names; an FMU mixing Float32 and Float64 is not supported)"])


def fmu_unit(comp: FmuComponent, stack: contextlib.ExitStack) -> FmuUnit:
    """The unit of ``comp``: :class:`Fmu3Unit` for an FMI 3.0 FMU, else (FMI 2.0) :class:`FmuUnit`."""
    return Fmu3Unit(comp, stack) if comp.interface.fmi_version.startswith("3") else FmuUnit(comp, stack)
