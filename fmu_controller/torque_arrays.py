"""The weight arrays of the torque model (:mod:`fmu_controller.torque_model`): the check that they
form six 10 -> H1 -> H2 -> 1 networks, and the stacked forms its evaluators use (layer 1 with the
input normalisation folded in, layers 2 and 3 block-diagonal, and per-network copies for batches).
"""

from __future__ import annotations

import numpy as np

from fmu_controller.errors import TorqueModelInputError
from plant_models import params as P

#: Network inputs, in order.
N_INPUTS = 2 * P.N_MOTORS
#: Network outputs (one network each), in TORQUE_NAMES order.
N_OUTPUTS = P.N_TORQUES


def check_shapes(a: dict[str, np.ndarray]) -> None:
    """Raise TorqueModelInputError unless the weights form six 10 -> H1 -> H2 -> 1 networks."""
    w1 = a["w1"]
    if w1.ndim != 3 or w1.shape[0] != N_OUTPUTS or w1.shape[2] != N_INPUTS or w1.shape[1] < 1:
        raise TorqueModelInputError(f"w1: expected shape ({N_OUTPUTS}, H1, {N_INPUTS}), got {w1.shape}")
    h1 = w1.shape[1]
    w2 = a["w2"]
    if w2.ndim != 3 or w2.shape[0] != N_OUTPUTS or w2.shape[2] != h1 or w2.shape[1] < 1:
        raise TorqueModelInputError(f"w2: expected shape ({N_OUTPUTS}, H2, {h1}), got {w2.shape}")
    h2 = w2.shape[1]
    expected = {"b1": (N_OUTPUTS, h1), "b2": (N_OUTPUTS, h2), "w3": (N_OUTPUTS, h2), "b3": (N_OUTPUTS,),
                "input_mean": (N_INPUTS,), "input_std": (N_INPUTS,)}
    for key, shape in expected.items():
        if a[key].shape != shape:
            raise TorqueModelInputError(f"{key}: expected shape {shape}, got {a[key].shape}")


def evaluator_arrays(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The evaluators' arrays (private attributes of a TorqueModel, by name) from checked weights."""
    # Fold the input normalisation into layer 1: W1 ((x - m) / s) + b1 = (W1 / s) x + (b1 - W1 (m / s)).
    n, h1, _ = arrays["w1"].shape
    w1s = arrays["w1"] / arrays["input_std"]
    l1_w = w1s.reshape(n * h1, N_INPUTS)
    l1_b = (arrays["b1"] - w1s @ arrays["input_mean"]).reshape(n * h1)
    l2_w = _block_diag(arrays["w2"])
    l2_b = arrays["b2"].reshape(-1)
    l3_w = _block_diag(arrays["w3"][:, None, :])
    l3_b = arrays["b3"].copy()
    derived = {"_l1_w": l1_w, "_l1_b": l1_b, "_l2_w": l2_w, "_l2_b": l2_b, "_l3_w": l3_w,
               "_l3_b": l3_b, "_l3_w_half": 0.5 * l3_w, "_l3_b_half": 0.5 * l3_b,
               "_block_mask": np.kron(np.eye(n), np.ones((1, h1))),
               # Batched evaluation, network by network (no block-diagonal zeros).
               "_l1_wt": np.ascontiguousarray(l1_w.T),
               "_w2_t": np.ascontiguousarray(np.transpose(arrays["w2"], (0, 2, 1))),
               "_b2_col": arrays["b2"][:, None, :].copy(), "_w3_col": arrays["w3"][:, :, None].copy(),
               "_b3_col": arrays["b3"][:, None].copy()}
    return derived


def _block_diag(blocks: np.ndarray) -> np.ndarray:
    """(n, r, c) stack of blocks -> (n·r, n·c) block-diagonal matrix."""
    n, r, c = blocks.shape
    out = np.zeros((n * r, n * c))
    for i in range(n):
        out[i * r:(i + 1) * r, i * c:(i + 1) * c] = blocks[i]
    return out
