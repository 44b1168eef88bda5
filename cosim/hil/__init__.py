"""Hardware in the loop: the wire protocol, the adapter FMU's link, the robot emulator.

Self-contained: it imports nothing else of :mod:`cosim` (only :mod:`plant_models`, the standard
library, fmpy and pythonfmu), so ``HilAdapter.fmu`` bundles this package alone and editing any
other part of ``cosim`` leaves the FMU's bundle digest, and so the master's shared-module check,
unchanged. ``docs/hil-protocol.md`` is the normative description of the protocol.

- :mod:`cosim.hil.protocol`: datagram layout of versions 2 and 3, encode/decode (pure); the message records
  (:mod:`cosim.hil.messages`) re-exported.
- :mod:`cosim.hil.keys`: key files, key derivation, the HMAC tag.
- :mod:`cosim.hil.link`: the adapter's UDP client (protocol v2 or v3: handshake, steps, resume), on its
  datagram layer :mod:`cosim.hil.link_transport`; its settings and samples in :mod:`cosim.hil.link_records`.
- :mod:`cosim.hil.emulator`: the robot side around a plant (``python -m cosim emulate``), with its
  settings (:mod:`cosim.hil.emulator_config`), fault injection (:mod:`cosim.hil.fault_channel`),
  session and plan following with version 3's interpolator (:mod:`cosim.hil.robot_session`), version
  3's driver (:mod:`cosim.hil.robot_driver`), plant (:mod:`cosim.hil.emulated_plant`) and counters
  (:mod:`cosim.hil.emulator_summary`).
- :mod:`cosim.hil.spec`: the adapter FMU's variables; ``adapter_fmu.py`` its pythonfmu wrapper.
"""
