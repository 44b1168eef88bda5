"""The six torque networks as one batched torch module, the training twin of
:class:`fmu_controller.torque_model.TorqueModel`.

The parameters of the six networks are stacked along a leading axis of 6 (network n's parameters
only ever meet network n's target, so they are independent; batching only saves Python overhead).
Needs torch: imported by training code and tests only (:mod:`fmu_controller.torque_training`).
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np
import torch

from fmu_controller.torque_model import N_INPUTS, N_OUTPUTS, TorqueModel


class BatchedTorqueNets(torch.nn.Module):
    """Six independent 10 -> H1 -> H2 -> 1 networks as one module; forward maps (B, 10) -> (B, 6) mN·m.

    Same function as TorqueModel (tanh hidden layers, output tau_max · (2 sigmoid(z) − 1)), with
    the input normalisation held as buffers.
    """

    def __init__(self, *, hidden: tuple[int, int], input_mean: np.ndarray, input_std: np.ndarray,
                 tau_max_mnm: float, generator: torch.Generator | None = None,
                 dtype: torch.dtype = torch.float64) -> None:
        super().__init__()
        h1, h2 = hidden
        n = N_OUTPUTS

        def uniform(shape: tuple[int, ...], fan_in: int, fan_out: int) -> torch.nn.Parameter:
            bound = math.sqrt(6.0 / (fan_in + fan_out))  # Glorot uniform, suited to tanh
            t = (torch.rand(shape, generator=generator, dtype=dtype) * 2.0 - 1.0) * bound
            return torch.nn.Parameter(t)

        self.w1 = uniform((n, h1, N_INPUTS), N_INPUTS, h1)
        self.b1 = torch.nn.Parameter(torch.zeros(n, h1, dtype=dtype))
        self.w2 = uniform((n, h2, h1), h1, h2)
        self.b2 = torch.nn.Parameter(torch.zeros(n, h2, dtype=dtype))
        self.w3 = uniform((n, h2), h2, 1)
        self.b3 = torch.nn.Parameter(torch.zeros(n, dtype=dtype))
        self.register_buffer("input_mean", torch.tensor(np.array(input_mean, dtype=float), dtype=dtype))
        self.register_buffer("input_std", torch.tensor(np.array(input_std, dtype=float), dtype=dtype))
        self.tau_max_mnm = float(tau_max_mnm)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, h1n, _ = self.w1.shape
        u = (x - self.input_mean) / self.input_std
        # Layer 1 of all six networks as one matmul (they share the input), then batched matmuls
        # over the network axis: fewer, larger ops than einsum's, which is what costs on a CPU.
        a1 = torch.addmm(self.b1.reshape(-1), u, self.w1.reshape(n * h1n, -1).T)  # (B, 6·H1)
        h1 = torch.tanh(a1).reshape(-1, n, h1n).transpose(0, 1)  # (6, B, H1)
        h2 = torch.tanh(torch.baddbmm(self.b2.unsqueeze(1), h1, self.w2.transpose(1, 2)))  # (6, B, H2)
        z = torch.bmm(h2, self.w3.unsqueeze(2)).squeeze(2) + self.b3.unsqueeze(1)  # (6, B)
        return self.tau_max_mnm * (2.0 * torch.sigmoid(z.T) - 1.0)

    @classmethod
    def from_model(cls, model: TorqueModel, dtype: torch.dtype = torch.float64) -> "BatchedTorqueNets":
        """The torch twin of a TorqueModel (same weights), e.g. to check evaluators against autograd."""
        net = cls(hidden=model.hidden, input_mean=model.input_mean, input_std=model.input_std,
                  tau_max_mnm=model.tau_max_mnm, dtype=dtype)
        with torch.no_grad():
            for key in ("w1", "b1", "w2", "b2", "w3", "b3"):
                getattr(net, key).copy_(torch.tensor(np.array(getattr(model, key)), dtype=dtype))
        return net

    def to_model(self, metadata: Mapping[str, Any] | None = None) -> TorqueModel:
        """The trained weights as a (numpy, torch-free) TorqueModel."""
        arrays = {k: getattr(self, k).detach().cpu().double().numpy().copy()
                  for k in ("w1", "b1", "w2", "b2", "w3", "b3", "input_mean", "input_std")}
        return TorqueModel(**arrays, tau_max_mnm=self.tau_max_mnm, metadata=dict(metadata or {}))
