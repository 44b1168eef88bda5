"""The plant's true tip position from its joint angles, in plain floats (the plant computes it
every step; :mod:`plant_models.kinematics` holds the same chain, generic and symbolic).
"""

from __future__ import annotations

import math
from typing import Sequence

from plant_models import params as P

# The chain of plant_models.kinematics (roll about z, then pitch y, y, yaw x, x, wrist pitch y,
# jaw yaw x about the mean of both jaws) in plain floats: right-multiplying the frame by a rotation
# about one local axis mixes only two of its columns. 6x faster than the generic version on
# floats; tests/plant_models/test_transmission.py checks it against
# kinematics.tip_position_from_joints.
_CHAIN = (("y", P.ELBOW_LINK_M), ("y", P.ELBOW_LINK_M), ("x", P.ELBOW_LINK_M), ("x", P.ELBOW_LINK_M),
          ("y", P.WRIST_LINK_M))


def tip_from_joints(q: Sequence[float]) -> list[float]:
    """True tip position [x, y, z] m of joint angles ``q`` (8, JOINT_NAMES order, rad)."""
    c, s = math.cos(q[0]), math.sin(q[0])  # roll about z: the link after it has length 0
    col0, col1, col2 = (c, s, 0.0), (-s, c, 0.0), (0.0, 0.0, 1.0)
    px = py = pz = 0.0
    for (axis, link), angle in zip(_CHAIN, q[1:6]):
        c, s = math.cos(angle), math.sin(angle)
        if axis == "y":
            col0, col2 = ((c * col0[0] - s * col2[0], c * col0[1] - s * col2[1], c * col0[2] - s * col2[2]),
                          (s * col0[0] + c * col2[0], s * col0[1] + c * col2[1], s * col0[2] + c * col2[2]))
        else:
            col1, col2 = ((c * col1[0] + s * col2[0], c * col1[1] + s * col2[1], c * col1[2] + s * col2[2]),
                          (c * col2[0] - s * col1[0], c * col2[1] - s * col1[1], c * col2[2] - s * col1[2]))
        px, py, pz = px + col2[0] * link, py + col2[1] * link, pz + col2[2] * link
    jaw = 0.5 * (q[6] + q[7])  # jaw yaw about x
    c, s = math.cos(jaw), math.sin(jaw)
    tip_dir = (c * col2[0] - s * col1[0], c * col2[1] - s * col1[1], c * col2[2] - s * col1[2])
    return [px + tip_dir[0] * P.JAW_LENGTH_M, py + tip_dir[1] * P.JAW_LENGTH_M, pz + tip_dir[2] * P.JAW_LENGTH_M]
