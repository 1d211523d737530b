"""VPT's output heads: categorical action heads with temperature, and the value head with its EWMA normaliser.

State-dict names as OpenAI's (vpt-notes §1.2): ``pi_head.<name>.linear_layer.{weight,bias}``,
``value_head.linear.{weight,bias}``, ``value_head.normalizer.{running_mean,running_mean_sq,debiasing_term}``.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class CategoricalActionHead(nn.Module):
    """Linear -> logits / temperature -> log_softmax (fp32).  Output [..., n] normalised log-probabilities."""

    def __init__(self, input_dim: int, num_actions: int, temperature: float = 1.0):
        super().__init__()
        self.num_actions = num_actions
        self.temperature = float(temperature)
        self.linear_layer = nn.Linear(input_dim, num_actions)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        logits = self.linear_layer(x) / self.temperature
        return F.log_softmax(logits.float(), dim=-1)


class DictActionHead(nn.ModuleDict):
    """One categorical head per action key (MineRL: buttons + camera; Discrete(n): action)."""

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        return {name: head(x) for name, head in self.items()}


class NormalizeEwma(nn.Module):
    """Running mean/variance of value targets (OpenAI's NormalizeEwma; Parameters with requires_grad=False)."""

    def __init__(self, size: int = 1, beta: float = 0.99999, epsilon: float = 1e-5):
        super().__init__()
        self.beta, self.epsilon = beta, epsilon
        self.running_mean = nn.Parameter(torch.zeros(size), requires_grad=False)
        self.running_mean_sq = nn.Parameter(torch.zeros(size), requires_grad=False)
        self.debiasing_term = nn.Parameter(torch.tensor(0.0), requires_grad=False)

    def running_mean_var(self) -> tuple[torch.Tensor, torch.Tensor]:
        debias = self.debiasing_term.clamp(min=self.epsilon)
        mean = self.running_mean / debias
        var = (self.running_mean_sq / debias - mean ** 2).clamp(min=1e-2)
        return mean, var

    @torch.no_grad()
    def update(self, targets: torch.Tensor) -> None:
        """One EWMA step with the batch mean of ``targets`` (any shape; OpenAI averages over B and T)."""
        targets = targets.detach().float()
        w = self.beta
        self.running_mean.mul_(w).add_(targets.mean() * (1.0 - w))
        self.running_mean_sq.mul_(w).add_((targets ** 2).mean() * (1.0 - w))
        self.debiasing_term.mul_(w).add_(1.0 - w)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        mean, var = self.running_mean_var()
        return (x.float() - mean) / torch.sqrt(var)

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        mean, var = self.running_mean_var()
        return x * torch.sqrt(var) + mean


class ScaledMSEHead(nn.Module):
    """Value head: Linear(hid, 1) predicting the *normalised* value; ``normalizer`` maps it back."""

    def __init__(self, input_size: int):
        super().__init__()
        self.linear = nn.Linear(input_size, 1)
        self.normalizer = NormalizeEwma(1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear(x)[..., 0]

    def denormalize(self, v: torch.Tensor) -> torch.Tensor:
        return self.normalizer.denormalize(v)

    def loss(self, v_normalized: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        """MSE in normalised space (OpenAI's ScaledMSEHead.loss, without the implicit EWMA update)."""
        return F.mse_loss(v_normalized, self.normalizer.normalize(targets))


def small_init_(head: nn.Linear, scale: float) -> None:
    """Fan-in init of a fresh head (rows scaled to ``scale``), zero bias: near-uniform initial policy."""
    with torch.no_grad():
        head.weight.mul_(scale / head.weight.norm(dim=1, keepdim=True))
        head.bias.zero_()
