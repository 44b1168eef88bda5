"""Training the six torque networks with torch: robust loss, seeded split, early stopping.

Imported only by training code (the CLI's ``train`` step, reports, tests): the controller runs the
result through :class:`fmu_controller.torque_model.TorqueModel`, which needs numpy alone.

The six networks are trained at once as one batched torch module whose parameters are stacked
along a leading axis of 6 (:class:`fmu_controller.torque_nets_torch.BatchedTorqueNets`, re-exported
here). Each network keeps its own best validation epoch.

Robust loss. The paper learns with an outlier-insensitive method. We use the Cauchy (Lorentzian)
M-estimator, rho(r) = c²/2 · log(1 + (r/c)²), per network, with c = 2.385 · sigma_hat (95 %
efficiency at Gaussian noise) and sigma_hat = 1.4826 · MAD of that network's current training
residuals, re-estimated every ``scale_every`` epochs. Why Cauchy rather than Huber: its influence
function redescends (psi(r) -> 0 as |r| -> inf), so a gross sensor spike ends up with almost no pull
on the fit, while Huber's influence stays at its clip level and every outlier keeps biasing the
fit. Its non-convexity is tamed by the scale schedule: at the start the residuals (and so c) are
large and the loss is nearly the mean square; as the fit improves c shrinks to the noise level and
outliers are progressively ignored (a graduated non-convexity). Huber and plain MSE are available
for comparison.

Early stopping: on the validation split, every epoch, by mean absolute error for the robust losses
(stationary, unlike a loss whose scale moves, and not dominated by outliers) and by mean square
error for ``loss="mse"``.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from fmu_controller.errors import TrainingConfigError, TrainingDataError
from fmu_controller.torque_model import DEFAULT_HIDDEN, N_OUTPUTS, TorqueModel, read_npz
from fmu_controller.torque_nets_torch import BatchedTorqueNets
from plant_models import params as P

log = logging.getLogger(__name__)

SPLITS = ("train", "validation", "test")
LOSSES = ("cauchy", "huber", "mse")
#: Keys a training data set (.npz) must hold; tau in mN·m.
DATASET_KEYS = ("theta", "theta_dot", "tau_mnm")
_MAD_TO_SIGMA = 1.4826
_CAUCHY_C = 2.385  # 95 % asymptotic efficiency at Gaussian noise
_HUBER_C = 1.345  # 95 % asymptotic efficiency at Gaussian noise
_MIN_SCALE_MNM = 1e-5  # floor of sigma_hat: a perfect fit must not divide by zero


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """How to train. Defaults train the paper's 10-30 networks on ~17 k samples in < 60 s on 2 cores.

    hidden: hidden layer sizes. split: train/validation/test fractions (sum 1). loss: one of
    LOSSES. max_epochs / patience: epochs at most, and without validation improvement before a
    network stops. batch_size: samples per Adam step (None: full batch). learning_rate, lr_final:
    Adam step size, decayed geometrically from the first to the second over max_epochs.
    scale_every: epochs between robust-scale re-estimates. threads: torch intra-op threads (1:
    these matmuls are too small to split; measured on the shared 2-core machine, 2 threads made
    a step 1.5-4x slower, so the second core is better left to the rest of the team).
    float32: train in single precision (about twice as fast on this CPU; the exported model is
    float64 and evaluated in float64 either way).
    """

    hidden: tuple[int, int] = DEFAULT_HIDDEN
    split: tuple[float, float, float] = (0.75, 0.15, 0.10)
    loss: str = "cauchy"
    max_epochs: int = 350
    patience: int = 60
    batch_size: int | None = 512
    learning_rate: float = 1e-2
    lr_final: float = 3e-4
    scale_every: int = 5
    threads: int = 1
    float32: bool = True
    tau_max_mnm: float = P.TAU_MOTOR_MAX_MNM

    def __post_init__(self) -> None:
        if len(self.hidden) != 2 or any(int(h) != h or h < 1 for h in self.hidden):
            raise TrainingConfigError(f"hidden: expected two positive integers, got {self.hidden!r}")
        if (len(self.split) != 3 or any(not (0.0 < f < 1.0) for f in self.split)
                or abs(sum(self.split) - 1.0) > 1e-9):
            raise TrainingConfigError(f"split: expected three fractions in (0, 1) summing to 1, got {self.split!r}")
        if self.loss not in LOSSES:
            raise TrainingConfigError(f"loss: expected one of {LOSSES}, got {self.loss!r}")
        for name in ("max_epochs", "patience", "scale_every", "threads"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise TrainingConfigError(f"{name}: expected a positive integer, got {value!r}")
        if self.batch_size is not None and (not isinstance(self.batch_size, int) or self.batch_size < 1):
            raise TrainingConfigError(f"batch_size: expected None or a positive integer, got {self.batch_size!r}")
        for name in ("learning_rate", "lr_final", "tau_max_mnm"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise TrainingConfigError(f"{name}: expected a finite number > 0, got {value!r}")


@dataclass(frozen=True, kw_only=True)
class Dataset:
    """Samples for training: theta (N, 5) rad, theta_dot (N, 5) rad/s, tau_mnm (N, 6) mN·m."""

    theta: np.ndarray
    theta_dot: np.ndarray
    tau_mnm: np.ndarray
    metadata: Mapping[str, Any] = field(default_factory=dict)
    source: str = "<arrays>"

    def __post_init__(self) -> None:
        n = None
        for key, width in (("theta", P.N_MOTORS), ("theta_dot", P.N_MOTORS), ("tau_mnm", N_OUTPUTS)):
            value = np.asarray(getattr(self, key), dtype=np.float64)
            if value.ndim != 2 or value.shape[1] != width:
                raise TrainingDataError(f"{self.source}: {key}: expected shape (N, {width}), got {value.shape}")
            if n is not None and value.shape[0] != n:
                raise TrainingDataError(
                    f"{self.source}: {key}: expected {n} rows like theta, got {value.shape[0]}")
            n = value.shape[0]
            bad = ~np.isfinite(value)
            if bad.any():
                rows = np.unique(np.nonzero(bad)[0])
                raise TrainingDataError(
                    f"{self.source}: {key}: expected finite values, got {int(bad.sum())} NaN/inf entries "
                    f"(first rows {rows[:5].tolist()})")
            object.__setattr__(self, key, value)
        if n is not None and n < 10:
            raise TrainingDataError(f"{self.source}: expected at least 10 samples, got {n}")

    @property
    def n_samples(self) -> int:
        return self.theta.shape[0]

    @property
    def inputs(self) -> np.ndarray:
        """(N, 10) network inputs [theta, theta_dot]."""
        return np.concatenate([self.theta, self.theta_dot], axis=1)


def load_dataset(path: str | Path) -> Dataset:
    """Read a data set .npz with keys DATASET_KEYS (and optional ``metadata_json``).

    Raises :class:`~fmu_controller.errors.TrainingDataError` naming the file if it is missing,
    unreadable, lacks a key, or holds wrong shapes or non-finite values.
    """
    path = Path(path)
    arrays, metadata = read_npz(path, DATASET_KEYS, label="data set file", error=TrainingDataError)
    return Dataset(**arrays, metadata=metadata, source=f"data set file {path}")


def split_indices(n: int, fractions: tuple[float, float, float], seed: int) -> dict[str, np.ndarray]:
    """Seeded random split of range(n) into train/validation/test index arrays (sorted)."""
    perm = np.random.default_rng(seed).permutation(n)
    n_train = int(round(fractions[0] * n))
    n_val = int(round(fractions[1] * n))
    parts = (perm[:n_train], perm[n_train:n_train + n_val], perm[n_train + n_val:])
    return {name: np.sort(p) for name, p in zip(SPLITS, parts)}


# --- losses -------------------------------------------------------------------------------------

def robust_scale(residual: torch.Tensor) -> torch.Tensor:
    """Per-column sigma_hat = 1.4826 · MAD of (B, 6) residuals, floored at _MIN_SCALE_MNM."""
    med = residual.median(dim=0).values
    mad = (residual - med).abs().median(dim=0).values
    return torch.clamp(_MAD_TO_SIGMA * mad, min=_MIN_SCALE_MNM)


def loss_per_network(residual: torch.Tensor, loss: str, sigma: torch.Tensor) -> torch.Tensor:
    """Mean loss of each column of (B, 6) residuals (mN·m) → (6,); sigma (6,) is the robust scale."""
    if loss == "mse":
        return (residual ** 2).mean(dim=0)
    if loss == "cauchy":
        c = _CAUCHY_C * sigma
        return (0.5 * c ** 2 * torch.log1p((residual / c) ** 2)).mean(dim=0)
    if loss == "huber":
        c = _HUBER_C * sigma
        a = residual.abs()
        return torch.where(a <= c, 0.5 * residual ** 2, c * (a - 0.5 * c)).mean(dim=0)
    raise TrainingConfigError(f"loss: expected one of {LOSSES}, got {loss!r}")


# --- fitting ------------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class FitResult:
    """A fitted model and how the fit went: epochs run, best epoch per network, final robust scale."""

    model: TorqueModel
    epochs: int
    best_epoch: tuple[int, ...]
    sigma_hat_mnm: tuple[float, ...]
    wall_time_s: float


_NET_PARAMETERS = ("w1", "b1", "w2", "b2", "w3", "b3")


def _input_scale(x_train: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(10,) mean and std of the training inputs; a zero std is replaced by 1."""
    mean = x_train.mean(axis=0)
    std = x_train.std(axis=0)
    return mean, np.where(std > 1e-12, std, 1.0)


def _targets(y_train: np.ndarray, dtype: torch.dtype, tau_max_mnm: float) -> torch.Tensor:
    """The training torques as a tensor, clipped just inside ±tau_max_mnm where they reach it."""
    yt = torch.as_tensor(y_train, dtype=dtype)
    if torch.any(yt.abs() >= tau_max_mnm):
        # The sigmoid output cannot reach the bound: clip such targets just inside it (they can only
        # be measurement spikes, the motor cannot deliver more) so their gradient stays finite.
        yt = yt.clamp(-0.999 * tau_max_mnm, 0.999 * tau_max_mnm)
    return yt


class _BestWeights:
    """Per network, the weights of its best validation epoch (early stopping is per network)."""

    def __init__(self, net: BatchedTorqueNets, dtype: torch.dtype) -> None:
        self.weights = {k: getattr(net, k).detach().clone() for k in _NET_PARAMETERS}
        self.score = torch.full((N_OUTPUTS,), math.inf, dtype=dtype)
        self.epoch = torch.zeros(N_OUTPUTS, dtype=torch.long)

    def update(self, net: BatchedTorqueNets, score: torch.Tensor, epoch: int) -> None:
        """Keep the weights of each network whose (6,) validation ``score`` improved."""
        improved = score < self.score
        if improved.any():
            self.score = torch.where(improved, score, self.score)
            self.epoch = torch.where(improved, torch.tensor(epoch), self.epoch)
            for k in _NET_PARAMETERS:
                self.weights[k][improved] = getattr(net, k).detach()[improved]

    def restore(self, net: BatchedTorqueNets) -> None:
        for k in _NET_PARAMETERS:
            getattr(net, k).copy_(self.weights[k])


def _train_epoch(net: BatchedTorqueNets, opt: Any, xt: torch.Tensor, yt: torch.Tensor, *, batch: int,
                 loss: str, sigma: torch.Tensor, gen: torch.Generator) -> None:
    """One pass over the training set in seeded random mini-batches of ``batch`` rows."""
    n = xt.shape[0]
    perm = torch.randperm(n, generator=gen)
    for start in range(0, n, batch):
        idx = perm[start:start + batch]
        opt.zero_grad(set_to_none=True)
        per_net = loss_per_network(net(xt[idx]) - yt[idx], loss, sigma)
        per_net.sum().backward()  # disjoint parameters: each network gets only its own gradient
        opt.step()


def fit(x_train: np.ndarray, y_train: np.ndarray, x_val: np.ndarray, y_val: np.ndarray, *,
        seed: int, config: TrainConfig = TrainConfig(), metadata: Mapping[str, Any] | None = None) -> FitResult:
    """Fit the six networks to (N, 10) inputs and (N, 6) torques in mN·m; early-stop on (x_val, y_val).

    Input normalisation comes from the training inputs (a zero std is replaced by 1). Seeded: the
    same seed, data and config give the same weights (same torch build and thread count).
    """
    t_start = time.perf_counter()
    torch.set_num_threads(config.threads)
    gen = torch.Generator().manual_seed(int(seed))
    mean, std = _input_scale(x_train)
    dtype = torch.float32 if config.float32 else torch.float64
    net = BatchedTorqueNets(hidden=config.hidden, input_mean=mean, input_std=std,
                            tau_max_mnm=config.tau_max_mnm, generator=gen, dtype=dtype)
    xt = torch.as_tensor(x_train, dtype=dtype)
    yt = _targets(y_train, dtype, config.tau_max_mnm)
    xv = torch.as_tensor(x_val, dtype=dtype)
    yv = torch.as_tensor(y_val, dtype=dtype)
    opt = torch.optim.Adam(net.parameters(), lr=config.learning_rate)
    gamma = (config.lr_final / config.learning_rate) ** (1.0 / max(config.max_epochs - 1, 1))
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=gamma)
    batch = xt.shape[0] if config.batch_size is None else min(config.batch_size, xt.shape[0])

    best = _BestWeights(net, dtype)
    with torch.no_grad():
        sigma = robust_scale(net(xt) - yt)
    epoch = 0
    for epoch in range(1, config.max_epochs + 1):
        _train_epoch(net, opt, xt, yt, batch=batch, loss=config.loss, sigma=sigma, gen=gen)
        sched.step()
        with torch.no_grad():
            rv = net(xv) - yv
            best.update(net, (rv ** 2).mean(dim=0) if config.loss == "mse" else rv.abs().mean(dim=0), epoch)
            if config.loss != "mse" and epoch % config.scale_every == 0:
                sigma = robust_scale(net(xt) - yt)
        if bool(((epoch - best.epoch) >= config.patience).all()):
            break
    with torch.no_grad():
        best.restore(net)
        sigma = robust_scale(net(xt) - yt)
    wall = time.perf_counter() - t_start
    meta = dict(metadata or {})
    meta.update({"loss": config.loss, "seed": int(seed), "hidden": list(config.hidden), "epochs": epoch,
                 "best_epoch": best.epoch.tolist(), "sigma_hat_mnm": sigma.tolist()})
    log.info("fitted %d networks in %.1f s (%d epochs, loss %s)", N_OUTPUTS, wall, epoch, config.loss)
    return FitResult(model=net.to_model(meta), epochs=epoch, best_epoch=tuple(best.epoch.tolist()),
                     sigma_hat_mnm=tuple(sigma.tolist()), wall_time_s=wall)


# --- the whole step -----------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class TrainReport:
    """What train() did: RMSE (mN·m) per split per motor (TORQUE_NAMES order), sizes, timing, paths."""

    rmse_mnm: Mapping[str, tuple[float, ...]]
    n_samples: Mapping[str, int]
    sigma_hat_mnm: tuple[float, ...]
    epochs: int
    wall_time_s: float
    model_path: Path
    data_path: Path
    seed: int
    loss: str

    def as_dict(self) -> dict[str, Any]:
        return {"rmse_mnm": {k: list(v) for k, v in self.rmse_mnm.items()},
                "n_samples": dict(self.n_samples), "sigma_hat_mnm": list(self.sigma_hat_mnm),
                "epochs": self.epochs, "wall_time_s": self.wall_time_s, "model_path": str(self.model_path),
                "data_path": str(self.data_path), "seed": self.seed, "loss": self.loss}


def rmse_per_motor(model: TorqueModel, x: np.ndarray, y: np.ndarray) -> tuple[float, ...]:
    """Root mean square error of model on (N, 10) inputs vs (N, 6) torques, per motor, mN·m."""
    pred = model.evaluate(x[:, :P.N_MOTORS], x[:, P.N_MOTORS:])
    return tuple(float(v) for v in np.sqrt(np.mean((pred - y) ** 2, axis=0)))


def train(data_path: str | Path, out_path: str | Path, seed: int, config: TrainConfig = TrainConfig()) -> TrainReport:
    """Train on the data set at data_path, write the model to out_path, return RMSEs per split.

    The split is seeded (config.split, default 75/15/10). The model file's metadata records the
    data file, its metadata, the split sizes and the RMSEs. Raises TrainingDataError for a bad
    data set and TrainingConfigError for a bad config.
    """
    data = load_dataset(data_path)
    x, y = data.inputs, data.tau_mnm
    idx = split_indices(data.n_samples, config.split, seed)
    if min(len(v) for v in idx.values()) < 1:
        raise TrainingDataError(f"{data.source}: expected enough samples for a {config.split} split, "
                                f"got {data.n_samples}")
    result = fit(x[idx["train"]], y[idx["train"]], x[idx["validation"]], y[idx["validation"]],
                 seed=seed, config=config)
    rmse = {name: rmse_per_motor(result.model, x[i], y[i]) for name, i in idx.items()}
    n_samples = {name: int(len(i)) for name, i in idx.items()}
    meta = dict(result.model.metadata)
    meta.update({"data_path": str(data_path), "data_metadata": dict(data.metadata), "n_samples": n_samples,
                 "rmse_mnm": {k: list(v) for k, v in rmse.items()}, "torque_names": list(P.TORQUE_NAMES),
                 "split": list(config.split)})
    model = TorqueModel(w1=result.model.w1, b1=result.model.b1, w2=result.model.w2, b2=result.model.b2,
                        w3=result.model.w3, b3=result.model.b3, input_mean=result.model.input_mean,
                        input_std=result.model.input_std, tau_max_mnm=result.model.tau_max_mnm, metadata=meta)
    out = model.save(out_path)
    log.info("trained torque model in %.1f s; test RMSE %s mN.m", result.wall_time_s,
             [round(v, 4) for v in rmse["test"]])
    return TrainReport(rmse_mnm=rmse, n_samples=n_samples, sigma_hat_mnm=result.sigma_hat_mnm,
                       epochs=result.epochs, wall_time_s=result.wall_time_s, model_path=out,
                       data_path=Path(data_path), seed=int(seed), loss=config.loss)
