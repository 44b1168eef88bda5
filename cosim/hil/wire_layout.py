"""The HIL wire layout, versions 2 and 3: the header, every kind's payload format and the datagram
sizes (``docs/hil-protocol.md``); :mod:`cosim.hil.protocol` encodes and decodes with these and
re-exports them."""

from __future__ import annotations

import struct

from cosim.hil import keys
from cosim.hil.messages import BOOT_ID_BYTES, VERSION, VERSION_3, VERSIONS, Kind
from plant_models.contract import PLAN_POINTS
from plant_models.params import JOINT_NAMES, MOTOR_NAMES, TORQUE_NAMES

MAGIC = b"MIHL"
N_MOTORS = 5
N_TORQUES = 6
N_JOINTS = 8
N_TIP = 3
if (len(MOTOR_NAMES), len(TORQUE_NAMES), len(JOINT_NAMES)) != (N_MOTORS, N_TORQUES, N_JOINTS):
    raise RuntimeError("the wire format's vector sizes no longer match plant_models.params")

HEADER = struct.Struct("<4sBBHIIQ")
TAG_BYTES = keys.TAG_BYTES
U32_MAX = 0xFFFFFFFF
U64_MAX = 0xFFFFFFFFFFFFFFFF


#: Fixed payload layouts of version 2 (after the 24-byte header, before the tag). COMMAND: this
#: head, then n_points x POINT.
PAYLOAD_FORMATS: dict[Kind, struct.Struct] = {
    # step_s, noise_seed, tau_noise_scale, friction_scale, backlash_scale, stiffness_scale, theta0[5], nonce_a
    Kind.HELLO: struct.Struct(f"<di4d{N_MOTORS}d{keys.NONCE_BYTES}s"),
    # nonce_a (echoed), nonce_r
    Kind.WELCOME: struct.Struct(f"<{keys.NONCE_BYTES}s{keys.NONCE_BYTES}s"),
    # cmd_step, t_s, n_points, brake_decel
    Kind.COMMAND: struct.Struct("<IdId"),
    # cmd_seq, cmd_stamp_ns, tick, t_s, theta[5], theta_dot[5], tau[6], q[8], tip[3], rejected, clamped,
    # applied_step, applied_point
    Kind.STATE: struct.Struct(f"<IQId{N_MOTORS}d{N_MOTORS}d{N_TORQUES}d{N_JOINTS}d{N_TIP}dIIiI"),
    Kind.BYE: struct.Struct("<"),
}
#: What version 3 appends to version 2's STATE: sample_lag_ns, missed_commands, interp_clamps, missed_ticks.
_STATE_V3_TAIL = "IIII"
#: Fixed payload layouts of version 3: version 2's, with a longer WELCOME and STATE and the RESTART kind.
PAYLOAD_FORMATS_V3: dict[Kind, struct.Struct] = {
    **PAYLOAD_FORMATS,
    # nonce_a (echoed), nonce_r, tick_ns, refuse_reason, boot_id
    Kind.WELCOME: struct.Struct(f"<{keys.NONCE_BYTES}s{keys.NONCE_BYTES}sII{BOOT_ID_BYTES}s"),
    Kind.STATE: struct.Struct(PAYLOAD_FORMATS[Kind.STATE].format + _STATE_V3_TAIL),
    # boot_id, seen_seq
    Kind.RESTART: struct.Struct(f"<{BOOT_ID_BYTES}sI"),
}
#: The payload layouts of each version.
FORMATS: dict[int, dict[Kind, struct.Struct]] = {VERSION: PAYLOAD_FORMATS, VERSION_3: PAYLOAD_FORMATS_V3}
#: One plan point of a COMMAND: theta[5] (rad), theta_dot[5] (rad/s).
POINT = struct.Struct(f"<{N_MOTORS}d{N_MOTORS}d")
#: Bytes of every datagram besides its payload: header and tag.
FIXED_BYTES = HEADER.size + TAG_BYTES


def formats_of(version: int) -> dict[Kind, struct.Struct]:
    """The payload layouts of ``version``; ValueError for a version not laid out here."""
    try:
        return FORMATS[version]
    except (KeyError, TypeError):
        raise ValueError(f"version: expected one of {list(VERSIONS)}, got {version!r}") from None


def size_of(kind: Kind, n_points: int = PLAN_POINTS, version: int = VERSION) -> int:
    """Whole datagram size of ``kind`` in ``version`` in bytes (a COMMAND's depends on its n_points).

    Raises ValueError for a version it does not lay out, or a kind that version lacks (RESTART in v2).
    """
    formats = formats_of(version)
    if kind not in formats:
        raise ValueError(f"kind: {Kind(kind).name} does not exist in version {version}")
    extra = POINT.size * n_points if kind == Kind.COMMAND else 0
    return FIXED_BYTES + formats[kind].size + extra


#: Size of every fixed-size kind of version 2, and of a full COMMAND.
SIZES: dict[Kind, int] = {k: size_of(k) for k in PAYLOAD_FORMATS}
#: The same for version 3.
SIZES_V3: dict[Kind, int] = {k: size_of(k, version=VERSION_3) for k in PAYLOAD_FORMATS_V3}
MIN_SIZE = min(FIXED_BYTES + f.size for formats in FORMATS.values() for f in formats.values())
MAX_SIZE = max(max(SIZES.values()), max(SIZES_V3.values()))
