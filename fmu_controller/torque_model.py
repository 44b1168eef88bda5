"""The learned torque model at run time: six feed-forward networks [theta, theta_dot] -> tau, mN·m.

The paper (section II-B, IV-A, Appendix I) learns the motor torques Gamma_d(theta, theta_dot) with
six independent networks, one per motor (the five controlled motors plus the second jaw motor),
each 10 -> 10 -> 30 -> 1 with a sigmoid output layer scaled to the motor limit. This module
evaluates them with numpy (batched over leading axes), gives the exact input Jacobians by the chain
rule (eq. 3: M_p = dtau/dtheta, M_v = dtau/dtheta_dot), and builds the same function as a casadi
expression. It never imports torch: the controller FMU runs on numpy and casadi alone; training
lives in :mod:`fmu_controller.torque_training`.

Per network n (inputs x = [theta (5) rad, theta_dot (5) rad/s]):

    u   = (x - input_mean) / input_std
    h1  = tanh(W1[n] u  + b1[n])          hidden layer 1 (10)
    h2  = tanh(W2[n] h1 + b2[n])          hidden layer 2 (30)
    z   = w3[n] · h2 + b3[n]
    tau = tau_max_mnm · (2 sigmoid(z) - 1) = tau_max_mnm · tanh(z / 2)

The hidden activation is tanh: smooth (C-infinity), so the Jacobians the MPC linearises with vary
continuously with the state, unlike ReLU's piecewise-constant ones; zero-centred and bounded, so
inputs far outside the training range saturate instead of overflowing. The output form
2·sigmoid − 1 maps every real z into (−tau_max, tau_max): no input, however wild, predicts a torque
beyond the motor limit. It is evaluated as tanh(z/2), the same function without exp overflow.

Evaluation stacks the six networks: layer 1 as one dense (6·H1, 10) matrix (all networks see the
same input), layers 2 and 3 as block-diagonal matrices, so one point costs three small
matrix-vector products forward and three backward for the Jacobians (reverse mode: six scalar
outputs, ten inputs). Measured on the shared 2-core machine: ~45-55 µs per single-point
``linearize`` and ~35 µs per single-point ``evaluate``, where every numpy call costs 1-3 µs on its own.
"""

from __future__ import annotations

import json
import logging
import math
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from fmu_controller.errors import TorqueModelFileError, TorqueModelInputError
from fmu_controller.torque_arrays import N_INPUTS, N_OUTPUTS, check_shapes, evaluator_arrays
from plant_models import params as P

log = logging.getLogger(__name__)

#: Version of the .npz layout written by :meth:`TorqueModel.save`; load rejects other versions.
FORMAT_VERSION = 1
#: The paper's hidden layer sizes.
DEFAULT_HIDDEN: tuple[int, int] = (10, 30)

_POINT = (P.N_MOTORS,)
_ARRAY_KEYS = ("w1", "b1", "w2", "b2", "w3", "b3", "input_mean", "input_std")
_REQUIRED_KEYS = ("format_version", "tau_max_mnm", "metadata_json") + _ARRAY_KEYS


def read_npz(path: Path, keys: tuple[str, ...], *, label: str,
             error: type[Exception]) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The arrays ``keys`` of an .npz file and its parsed ``metadata_json`` ({} if absent).

    Raises ``error`` with a message starting ``"<label> <path>:"`` if the file is missing, not a
    readable .npz archive (e.g. truncated), lacks a key, or its metadata is not valid JSON.
    """
    if not path.is_file():
        raise error(f"{label} {path}: expected an existing .npz file, got none")
    try:
        with np.load(path, allow_pickle=False) as npz:
            missing = [k for k in keys if k not in npz.files]
            if missing:
                raise error(f"{label} {path}: expected keys {list(keys)}, missing {missing}")
            content = {k: npz[k] for k in keys}
            meta_raw = str(npz["metadata_json"]) if "metadata_json" in npz.files else "{}"
    except error:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise error(f"{label} {path}: expected a readable .npz archive, got "
                    f"{type(exc).__name__}: {exc} (truncated, or not this kind of file?)") from exc
    try:
        metadata = json.loads(meta_raw)
    except ValueError as exc:
        raise error(f"{label} {path}: metadata_json is not valid JSON ({exc})") from exc
    return content, metadata


def _tanh(x: np.ndarray) -> np.ndarray:
    """tanh, through exp for large arrays (within 3e-16 of np.tanh): numpy's tanh costs ~30 ns
    per element on this machine, twice exp and the cheap operations around it, while each of
    those operations costs ~2 µs of call overhead (the MPC evaluates its plan's 10 points every
    step: 2400 hidden units). NaN stays NaN, +-inf gives +-1."""
    if x.size < 200:
        return np.tanh(x)
    t = np.exp(-2.0 * np.abs(x))
    return np.copysign((1.0 - t) / (1.0 + t), x)


@dataclass(frozen=True, kw_only=True, eq=False)
class TorqueModel:
    """Six independent torque networks with their input normalisation; immutable.

    Fields (float64 arrays, copied and made read-only at construction):
        w1 (6, H1, 10), b1 (6, H1): first hidden layer of each network.
        w2 (6, H2, H1), b2 (6, H2): second hidden layer.
        w3 (6, H2), b3 (6,): output layer (pre-sigmoid).
        input_mean (10,), input_std (10,): normalisation of [theta rad, theta_dot rad/s].
        tau_max_mnm: output bound, mN·m (the paper's motor limit 4.3 by default).
        metadata: JSON-serialisable facts about where the model came from (data, seed, RMSEs).

    Raises :class:`~fmu_controller.errors.TorqueModelInputError` if shapes disagree or a value is
    non-finite, a std is not positive, or tau_max_mnm is not positive.
    """

    w1: np.ndarray
    b1: np.ndarray
    w2: np.ndarray
    b2: np.ndarray
    w3: np.ndarray
    b3: np.ndarray
    input_mean: np.ndarray
    input_std: np.ndarray
    tau_max_mnm: float = P.TAU_MOTOR_MAX_MNM
    metadata: Mapping[str, Any] = field(default_factory=dict)

    # Derived, stacked forms used by the evaluators (set in __post_init__).
    _l1_w: np.ndarray = field(init=False, repr=False)
    _l1_b: np.ndarray = field(init=False, repr=False)
    _l2_w: np.ndarray = field(init=False, repr=False)
    _l2_b: np.ndarray = field(init=False, repr=False)
    _l3_w: np.ndarray = field(init=False, repr=False)
    _l3_b: np.ndarray = field(init=False, repr=False)
    _l3_w_half: np.ndarray = field(init=False, repr=False)
    _l3_b_half: np.ndarray = field(init=False, repr=False)
    _l1_wt: np.ndarray = field(init=False, repr=False)
    _w2_t: np.ndarray = field(init=False, repr=False)
    _b2_col: np.ndarray = field(init=False, repr=False)
    _w3_col: np.ndarray = field(init=False, repr=False)
    _b3_col: np.ndarray = field(init=False, repr=False)
    _block_mask: np.ndarray = field(init=False, repr=False)
    _half_tau_max: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        arrays = {}
        for key in _ARRAY_KEYS:
            try:
                value = np.array(getattr(self, key), dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise TorqueModelInputError(f"{key}: expected a float array, got {exc}") from exc
            if not np.all(np.isfinite(value)):
                raise TorqueModelInputError(f"{key}: expected finite values, got NaN or inf")
            value.setflags(write=False)
            arrays[key] = value
        check_shapes(arrays)
        if np.any(arrays["input_std"] <= 0.0):
            raise TorqueModelInputError(
                f"input_std: expected all entries > 0, got {arrays['input_std'].tolist()}")
        tau_max = float(self.tau_max_mnm)
        if not (math.isfinite(tau_max) and tau_max > 0.0):
            raise TorqueModelInputError(f"tau_max_mnm: expected a finite value > 0, got {self.tau_max_mnm!r}")
        try:
            metadata = json.loads(json.dumps(dict(self.metadata)))
        except (TypeError, ValueError) as exc:
            raise TorqueModelInputError(f"metadata: expected a JSON-serialisable mapping, got {exc}") from exc
        for key, value in arrays.items():
            object.__setattr__(self, key, value)
        object.__setattr__(self, "tau_max_mnm", tau_max)
        object.__setattr__(self, "_half_tau_max", 0.5 * tau_max)
        object.__setattr__(self, "metadata", metadata)

        for name, value in evaluator_arrays(arrays).items():
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    # --- shape facts ----------------------------------------------------------------------------

    @property
    def hidden(self) -> tuple[int, int]:
        """Hidden layer sizes (H1, H2)."""
        return (self.w1.shape[1], self.w2.shape[1])

    def folded_layer1(self) -> tuple[np.ndarray, np.ndarray]:
        """Layer 1 with the input normalisation folded in, acting on the raw input [theta rad,
        theta_dot rad/s]: W (6, H1, 10) and b (6, H1), read-only (the evaluators' own arrays)."""
        n, h1 = self.b1.shape
        return self._l1_w.reshape(n, h1, N_INPUTS), self._l1_b.reshape(n, h1)

    # --- construction -----------------------------------------------------------------------------

    @classmethod
    def random(cls, seed: int, hidden: tuple[int, int] = DEFAULT_HIDDEN, *,
               tau_max_mnm: float = P.TAU_MOTOR_MAX_MNM) -> "TorqueModel":
        """A seeded stand-in with the trained model's shapes, for tests of code that uses a model.

        Weights are Glorot-scaled normal draws; the output layer is scaled so torques over the
        motor range stay around ±1 mN·m (well inside the limit, not saturated). The normalisation
        spans half the motor position bounds and ±10 rad/s, so the torque varies across the range.
        """
        h1, h2 = (int(h) for h in hidden)
        if h1 < 1 or h2 < 1:
            raise TorqueModelInputError(f"hidden: expected two positive layer sizes, got {hidden!r}")
        rng = np.random.default_rng(seed)
        n = N_OUTPUTS

        def glorot(*shape: int) -> np.ndarray:
            fan_in, fan_out = shape[-1], shape[-2]
            return rng.normal(0.0, math.sqrt(2.0 / (fan_in + fan_out)), size=shape)

        return cls(
            w1=glorot(n, h1, N_INPUTS), b1=rng.normal(0.0, 0.1, (n, h1)),
            w2=glorot(n, h2, h1), b2=rng.normal(0.0, 0.1, (n, h2)),
            w3=rng.normal(0.0, 0.5 / math.sqrt(h2), (n, h2)), b3=rng.normal(0.0, 0.05, n),
            input_mean=np.zeros(N_INPUTS),
            input_std=np.concatenate([0.5 * np.asarray(P.THETA_MAX_RAD), np.full(P.N_MOTORS, 10.0)]),
            tau_max_mnm=tau_max_mnm,
            metadata={"source": "random", "seed": int(seed), "hidden": [h1, h2]},
        )

    # --- files ------------------------------------------------------------------------------------

    def save(self, path: str | Path) -> Path:
        """Write the model as a .npz (format version, weights, normalisation, tau_max_mnm, metadata).

        Creates the parent directory. Returns the path written.
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {key: getattr(self, key) for key in _ARRAY_KEYS}
        # Write through a file object so numpy does not append ".npz" to a differently named path.
        with open(path, "wb") as fh:
            np.savez(fh, format_version=np.array(FORMAT_VERSION), tau_max_mnm=np.array(self.tau_max_mnm),
                     metadata_json=np.array(json.dumps(self.metadata, sort_keys=True)), **arrays)
        log.debug("saved torque model to %s", path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "TorqueModel":
        """Read a model written by :meth:`save`.

        Raises :class:`~fmu_controller.errors.TorqueModelFileError` naming the file if it is
        missing, not a readable .npz (e.g. truncated), of another format version, lacks a key,
        or holds arrays of inconsistent shapes or non-finite values.
        """
        path = Path(path)
        content, metadata = read_npz(path, _REQUIRED_KEYS, label="torque model file", error=TorqueModelFileError)
        version = content["format_version"]
        if version.shape != () or int(version) != FORMAT_VERSION:
            raise TorqueModelFileError(
                f"torque model file {path}: expected format_version {FORMAT_VERSION}, got {version.tolist()}")
        try:
            return cls(**{k: content[k] for k in _ARRAY_KEYS},
                       tau_max_mnm=float(content["tau_max_mnm"]), metadata=metadata)
        except (TorqueModelInputError, TypeError) as exc:
            raise TorqueModelFileError(f"torque model file {path}: {exc}") from exc

    # --- numeric evaluation ---------------------------------------------------------------------

    def _inputs(self, theta: Any, theta_dot: Any) -> tuple[np.ndarray, tuple[int, ...]]:
        theta = np.asarray(theta, dtype=np.float64)
        theta_dot = np.asarray(theta_dot, dtype=np.float64)
        if theta.shape == (P.N_MOTORS,) and theta_dot.shape == (P.N_MOTORS,):  # the MPC's case
            return np.concatenate((theta, theta_dot))[None], ()
        if theta.shape[-1:] != (P.N_MOTORS,) or theta_dot.shape[-1:] != (P.N_MOTORS,):
            raise TorqueModelInputError(
                f"theta, theta_dot: expected arrays with a last axis of {P.N_MOTORS}, "
                f"got shapes {theta.shape} and {theta_dot.shape}")
        if theta.shape != theta_dot.shape:
            theta, theta_dot = np.broadcast_arrays(theta, theta_dot)
        lead = theta.shape[:-1]
        x = np.concatenate([theta, theta_dot], axis=-1).reshape(-1, N_INPUTS)
        return x, lead

    def evaluate(self, theta: Any, theta_dot: Any) -> np.ndarray:
        """Predicted motor torques, mN·m, shape (..., 6) in TORQUE_NAMES order.

        theta (..., 5) rad and theta_dot (..., 5) rad/s, broadcast against each other. Raises
        :class:`~fmu_controller.errors.TorqueModelInputError` on a wrong last axis. Values are
        not checked (this runs every step): a NaN input gives NaN torques.
        """
        x, lead = self._inputs(theta, theta_dot)
        b = x.shape[0]
        h1 = _tanh(x @ self._l1_wt + self._l1_b)  # (B, 6·H1)
        # Layers 2 and 3 per network as batched products (6, B, ·): a third of the block-diagonal
        # product's cost, which multiplies five zero blocks out of six.
        h2 = _tanh(np.matmul(h1.reshape(b, N_OUTPUTS, -1).transpose(1, 0, 2), self._w2_t) + self._b2_col)
        z = np.matmul(h2, self._w3_col)[:, :, 0] + self._b3_col  # (6, B)
        return (self.tau_max_mnm * _tanh(0.5 * z)).T.reshape(lead + (N_OUTPUTS,))

    def linearize(self, theta: Any, theta_dot: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Torques and their exact Jacobians at (theta, theta_dot): eq. (3)'s Gamma, M_p, M_v.

        Returns tau (..., 6) mN·m, M_p = dtau/dtheta (..., 6, 5) mN·m/rad and
        M_v = dtau/dtheta_dot (..., 6, 5) mN·m/(rad/s), by the chain rule through the layers
        (Appendix I). Raises :class:`~fmu_controller.errors.TorqueModelInputError` on a wrong
        last axis.
        """
        if (type(theta) is np.ndarray and type(theta_dot) is np.ndarray and theta.shape == _POINT
                and theta_dot.shape == _POINT and theta.dtype == np.float64 and theta_dot.dtype == np.float64):
            # The MPC's call, once per step: skip the general shape handling.
            tau, jac = self._linearize_point(np.concatenate((theta, theta_dot)))
            return tau, jac[:, :P.N_MOTORS], jac[:, P.N_MOTORS:]
        x, lead = self._inputs(theta, theta_dot)
        if x.shape[0] == 1:
            tau, jac = self._linearize_point(x[0])
        else:
            tau, jac = self._linearize_batch(x)
        tau = tau.reshape(lead + (N_OUTPUTS,))
        jac = jac.reshape(lead + (N_OUTPUTS, N_INPUTS))
        return tau, jac[..., :P.N_MOTORS], jac[..., P.N_MOTORS:]

    # The chain rule runs in reverse (output to input): each network has one scalar output, so
    # propagating the six output gradients back through the stacked layers costs one
    # matrix-vector product per layer, where the forward (input to output) order would carry a
    # 10-column Jacobian through every layer.

    def _linearize_point(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # One point (the MPC calls this once per 10 ms step): matrix-vector products and the
        # fewest ufunc calls we found, since each costs 1-3 us here whatever the array size.
        h1 = np.tanh(self._l1_w @ x + self._l1_b)
        h2 = np.tanh(self._l2_w @ h1 + self._l2_b)
        t = np.tanh(self._l3_w_half @ h2 + self._l3_b_half)  # tanh(z/2)
        # d/dz [tau_max tanh(z/2)] = tau_max (1 - tanh²(z/2)) / 2; times the block-diagonal
        # output row spreads each network's factor over its own H2 block.
        g2 = (self._half_tau_max - self._half_tau_max * (t * t)) @ self._l3_w
        g2 *= 1.0 - h2 * h2  # dtau_n/d(pre-activation 2), block n
        g1 = g2 @ self._l2_w  # layer 2 is block-diagonal: block n stays network n's
        g1 *= 1.0 - h1 * h1
        # Row n of the Jacobian = block n of g1 times block n of layer 1: a masked product.
        return self.tau_max_mnm * t, (self._block_mask * g1) @ self._l1_w

    def _linearize_batch(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n, h1n, h2n = N_OUTPUTS, self.w1.shape[1], self.w2.shape[1]
        b = x.shape[0]
        h1 = np.tanh(x @ self._l1_w.T + self._l1_b)  # (B, 6·H1)
        h2 = np.tanh(h1 @ self._l2_w.T + self._l2_b)  # (B, 6·H2)
        t = np.tanh(0.5 * (h2 @ self._l3_w.T + self._l3_b))  # (B, 6)
        dz = 0.5 * self.tau_max_mnm * (1.0 - t * t)
        g2 = (dz[:, :, None] * self.w3).reshape(b, n * h2n) * (1.0 - h2 * h2)
        g1 = (g2 @ self._l2_w) * (1.0 - h1 * h1)  # (B, 6·H1)
        jac = np.einsum("bni,nij->bnj", g1.reshape(b, n, h1n), self._l1_w.reshape(n, h1n, N_INPUTS))
        return self.tau_max_mnm * t, jac

    # --- symbolic ---------------------------------------------------------------------------------

    def casadi(self, theta_sym: Any, theta_dot_sym: Any) -> Any:
        """The model as a casadi (6, 1) expression of 5-vectors theta_sym and theta_dot_sym.

        Works for SX and MX symbols (or DM values); each network is built separately so SX
        graphs carry no block-diagonal zeros. Raises
        :class:`~fmu_controller.errors.TorqueModelInputError` unless both are 5-vectors.
        """
        import casadi as ca  # symbolic use only

        theta_sym = ca.vertcat(*theta_sym) if isinstance(theta_sym, (list, tuple)) else theta_sym
        theta_dot_sym = ca.vertcat(*theta_dot_sym) if isinstance(theta_dot_sym, (list, tuple)) else theta_dot_sym
        for name, sym in (("theta_sym", theta_sym), ("theta_dot_sym", theta_dot_sym)):
            if sym.numel() != P.N_MOTORS:
                raise TorqueModelInputError(f"{name}: expected a casadi {P.N_MOTORS}-vector, got shape {sym.shape}")
        x = ca.vertcat(ca.reshape(theta_sym, P.N_MOTORS, 1), ca.reshape(theta_dot_sym, P.N_MOTORS, 1))
        u = (x - ca.DM(self.input_mean)) / ca.DM(self.input_std)
        outputs = []
        for n in range(N_OUTPUTS):
            h1 = ca.tanh(ca.mtimes(ca.DM(self.w1[n]), u) + ca.DM(self.b1[n]))
            h2 = ca.tanh(ca.mtimes(ca.DM(self.w2[n]), h1) + ca.DM(self.b2[n]))
            z = ca.dot(ca.DM(self.w3[n]), h2) + float(self.b3[n])
            outputs.append(self.tau_max_mnm * ca.tanh(0.5 * z))
        return ca.vertcat(*outputs)

    def casadi_function(self, kind: str = "SX") -> Any:
        """casadi.Function ``torque(theta[5], theta_dot[5]) -> tau[6]`` (mN·m), built from SX or MX."""
        import casadi as ca

        if kind not in ("SX", "MX"):
            raise TorqueModelInputError(f"kind: expected 'SX' or 'MX', got {kind!r}")
        sym = ca.SX if kind == "SX" else ca.MX
        theta, theta_dot = sym.sym("theta", P.N_MOTORS), sym.sym("theta_dot", P.N_MOTORS)
        return ca.Function("torque_model", [theta, theta_dot], [self.casadi(theta, theta_dot)],
                           ["theta", "theta_dot"], ["tau"])


def default_model_path() -> Path:
    """Where the trained default model ships: fmu_controller/data/torque_ann.npz."""
    return Path(__file__).resolve().parent / "data" / "torque_ann.npz"
