"""What the tendon plant (:mod:`plant_models.transmission`) reports after a step: one flat vector
named by :data:`OUTPUT_LAYOUT`, with :class:`PlantOutputs` giving its parts as views.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant_models import params as P
from plant_models.layout import Layout

#: Layout of the plant's output vector (the plant spec lists the variables in this order).
OUTPUT_LAYOUT = Layout([("theta", P.N_MOTORS), ("theta_dot", P.N_MOTORS), ("tau_mnm", P.N_TORQUES),
                        ("q", P.N_JOINTS), ("tip", 3)])
N_OUTPUTS = OUTPUT_LAYOUT.size


@dataclass(frozen=True, eq=False)
class PlantOutputs:
    """What the plant reports after a step, as views into one read-only (27,) vector.

    ``theta`` (5,) rad and ``theta_dot`` (5,) rad/s: measured motor positions and velocities of
    R, e1, e2, W, j1. ``tau_mnm`` (6,): measured motor torques, mN·m, TORQUE_NAMES order. ``q`` (8,)
    rad: true joint angles, JOINT_NAMES order. ``tip`` (3,) m: true tip position in the base frame.
    """

    vector: np.ndarray  # (27,) theta, theta_dot, tau_mnm, q, tip (OUTPUT_LAYOUT); read-only

    @property
    def theta(self) -> np.ndarray:
        return self.vector[OUTPUT_LAYOUT["theta"]]

    @property
    def theta_dot(self) -> np.ndarray:
        return self.vector[OUTPUT_LAYOUT["theta_dot"]]

    @property
    def tau_mnm(self) -> np.ndarray:
        return self.vector[OUTPUT_LAYOUT["tau_mnm"]]

    @property
    def q(self) -> np.ndarray:
        return self.vector[OUTPUT_LAYOUT["q"]]

    @property
    def tip(self) -> np.ndarray:
        return self.vector[OUTPUT_LAYOUT["tip"]]
