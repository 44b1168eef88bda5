"""What each output of an FMU depends on: the facts its modelDescription's ModelStructure states.

Every FMU of the project declares one :class:`Dependencies` per output in its variable spec
(``plant_models.plant_spec``, ``fmu_controller.controller_spec``, ``cosim.hil.spec``), and
``cosim.packaging.fmu_build`` writes them: ``step`` as the output's ``dependencies`` under
``ModelStructure/Outputs``, ``initial`` under ``ModelStructure/InitialUnknowns``.

Why it matters: FMI 2.0 reads a missing ``dependencies`` attribute as "depends on every known".
An importer that orders initialization by these facts (OMSimulator does) then sees a loop through
every connection of the system, Booleans included, and its loop solver fails on it. Declared
exactly, the plant slot's initial outputs depend on no input, so the controller's initial
command (which reads the measured positions) is computed after them, without a loop.

- ``step``: the inputs the output reads at the same communication point (direct feed-through:
  ``setReal`` then ``getReal`` without a ``doStep`` in between). Empty for every output here:
  outputs change only in ``doStep`` and ``exitInitializationMode``.
- ``initial``: the knowns ``exitInitializationMode`` reads to compute the output, inputs and
  parameters (FMI 2.0 counts parameters, ``initial="exact"``, among the knowns). Decision:
  parameters are listed, every parameter the initialization reads, for every output it writes:
  a rejected parameter leaves every such output unset, so each of them depends on all of them.
  An output initialization does not write (a constant start such as ``applied_step = -1``)
  depends on nothing.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, kw_only=True)
class Dependencies:
    """What one output depends on: ``step`` (inputs, direct feed-through within a communication
    point) and ``initial`` (inputs and parameters read by ``exitInitializationMode``), by name."""

    step: tuple[str, ...] = ()
    initial: tuple[str, ...] = ()


#: An output that initialization leaves at its constant start and no input feeds through.
CONSTANT = Dependencies()
