"""Correlation matrices ``f``: how much robot i's target listens to robot j's value.

DCM-MultiQ's target is ``y_i = R_i + gamma * sum_j f(i, j) V_j(s'_j)`` with ``f`` row-stochastic
(each row sums to one). The paper uses the uniform ``f = 1/n``; independent Q-learning is
``f = I``. A correlation is an ``nn.Module`` so that a *dynamic* matrix (recomputed from the
robots' positions every step) fits the same slot as a fixed one: ``forward(position [B, n, 2])``
returns ``[n, n]`` (static) or ``[B, n, n]`` (dynamic).

The loss never needs ``f`` itself, only its product with the robots' values, ``mix(x)_i =
sum_j f(i, j) x_j``. Computing that from the matrix costs ``O(n^2)`` per environment; the
matrices the paper and the baselines use (uniform, identity, self-weighted) all have the form
``a I + b 11^T``, for which ``mix(x) = a x + b sum(x)`` costs ``O(n)``, which keeps the cost of an
agent-step flat in ``n`` (the paper's scalability claim). :class:`StaticCorrelation` detects that
form; any other matrix is applied as a matrix product.
"""

from __future__ import annotations

import torch
from torch import nn


def check_row_stochastic(matrix: torch.Tensor, atol: float = 1e-5) -> torch.Tensor:
    """Raises ``ValueError`` unless ``matrix [..., n, n]`` is non-negative with rows summing to 1."""
    if matrix.ndim < 2 or matrix.shape[-1] != matrix.shape[-2]:
        raise ValueError(
            f"a correlation matrix must be square [n, n], got shape {tuple(matrix.shape)}"
        )
    if (matrix < 0).any():
        raise ValueError(
            f"a correlation matrix must be non-negative, got min {matrix.min().item():.4g}"
        )
    rows = matrix.sum(-1)
    if not torch.allclose(rows, torch.ones_like(rows), atol=atol):
        raise ValueError(
            f"each row of a correlation matrix must sum to 1, got row sums {rows.tolist()}"
        )
    return matrix


def uniform(n: int) -> torch.Tensor:
    """The paper's ``f(i, j) = 1/n``."""
    return torch.full((n, n), 1.0 / n)


def identity(n: int) -> torch.Tensor:
    """``f = I``: each robot bootstraps on its own value only (independent Q-learning)."""
    return torch.eye(n)


def self_weighted(n: int, weight: float) -> torch.Tensor:
    """Own weight ``w`` on the diagonal, ``(1 - w) / (n - 1)`` elsewhere (the paper's future work)."""
    if not 0.0 <= weight <= 1.0:
        raise ValueError(f"self weight must be in [0, 1], got {weight}")
    if n == 1:
        return torch.ones(1, 1)
    off = (1.0 - weight) / (n - 1)
    return torch.full((n, n), off) + (weight - off) * torch.eye(n)


def apply_matrix(f: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``sum_j f(i, j) x_j`` for ``f`` ``[n, n]`` or ``[B, n, n]`` and ``x`` ``[B, n]``."""
    f = f.to(x.dtype)  # a float64 table (the theory checks) must not meet a float32 matrix
    if f.ndim == 2:
        return x @ f.T  # [B, n]
    return (f @ x.unsqueeze(-1)).squeeze(-1)  # [B, n]


def exchangeable_form(matrix: torch.Tensor) -> tuple[float, float] | None:
    """``(a, b)`` with ``matrix == a I + b 11^T`` exactly, or None if it has no such form."""
    n = matrix.shape[-1]
    diagonal = matrix.diagonal()
    off = matrix[~torch.eye(n, dtype=torch.bool, device=matrix.device)]
    b = float(off[0]) if n > 1 else 0.0
    if not (bool((diagonal == diagonal[0]).all()) and bool((off == b).all())):
        return None
    return float(diagonal[0]) - b, b


class StaticCorrelation(nn.Module):
    """A fixed row-stochastic matrix, kept as a buffer (saved with the learner's state)."""

    def __init__(self, matrix: torch.Tensor):
        super().__init__()
        self.register_buffer("matrix", check_row_stochastic(matrix.float()))
        self.form = exchangeable_form(self.matrix)  # (a, b) of a I + b 11^T, or None
        # A loaded matrix may have another form than the one built here.
        self.register_load_state_dict_post_hook(_refresh_form)

    @property
    def n_agents(self) -> int:
        return self.matrix.shape[-1]

    def forward(self, position: torch.Tensor | None = None) -> torch.Tensor:
        return self.matrix  # [n, n]

    def mix(self, x: torch.Tensor, position: torch.Tensor | None = None) -> torch.Tensor:
        """``sum_j f(i, j) x_j`` ``[B, n]``; ``O(n)`` for ``f = a I + b 11^T``."""
        if self.form is None:
            return apply_matrix(self.matrix, x)
        a, b = self.form
        if b == 0.0:  # identity: no sum, so that a diverged robot does not spread NaN
            return x if a == 1.0 else a * x
        mean_part = b * x.sum(-1, keepdim=True)  # [B, 1]
        if a == 0.0:  # uniform
            return mean_part.expand_as(x)
        return a * x + mean_part  # [B, n]


def _refresh_form(module: StaticCorrelation, incompatible_keys) -> None:
    module.form = exchangeable_form(module.matrix)


def mix(correlation: nn.Module, x: torch.Tensor, position: torch.Tensor | None) -> torch.Tensor:
    """``sum_j f(i, j) x_j`` ``[B, n]`` for any correlation module.

    Uses the module's own ``mix`` when it has one (the fast path), else the matrix it returns.
    """
    if hasattr(correlation, "mix"):
        return correlation.mix(x, position)
    return apply_matrix(correlation(position), x)


def neighbors(position: torch.Tensor, radius: float) -> torch.Tensor:
    """Row-normalised "within ``radius``" matrix ``[*B, n, n]`` from positions ``[*B, n, 2]``.

    ``f(i, j) = 1 / |N_i|`` for every robot ``j`` whose Euclidean distance to robot ``i`` is at
    most ``radius`` (``N_i`` always contains ``i`` itself), else 0.
    """
    diff = (position.unsqueeze(-2) - position.unsqueeze(-3)).float()  # [*B, n, n, 2]
    within = (diff.pow(2).sum(-1) <= radius * radius).float()  # [*B, n, n], diagonal 1
    return within / within.sum(-1, keepdim=True)


class NeighborCorrelation(nn.Module):
    """A *dynamic* matrix: robot i averages the values of the robots within ``radius`` of it.

    Recomputed every step from the robots' positions after the step (``[B, n, 2]``), so that
    robots that are close, and therefore likely to interact, share their values.
    """

    def __init__(self, n_agents: int, radius: float):
        super().__init__()
        if radius < 0:
            raise ValueError(f"radius must be >= 0, got {radius}")
        self.n_agents = n_agents
        self.radius = float(radius)

    def forward(self, position: torch.Tensor | None = None) -> torch.Tensor:
        if position is None:
            raise ValueError("the neighbors correlation needs the robots' positions")
        return neighbors(position, self.radius)  # [B, n, n]

    def mix(self, x: torch.Tensor, position: torch.Tensor | None = None) -> torch.Tensor:
        return apply_matrix(self(position), x)  # [B, n]


#: Registry: config name -> builder ``(n_agents, **options) -> Correlation``.
CORRELATIONS = {
    "uniform": lambda n, **_: StaticCorrelation(uniform(n)),
    "identity": lambda n, **_: StaticCorrelation(identity(n)),
    "self": lambda n, self_weight=0.5, **_: StaticCorrelation(self_weighted(n, self_weight)),
    "neighbors": lambda n, radius=2.0, **_: NeighborCorrelation(n, radius),
}


def make_correlation(name: str, n_agents: int, **options) -> nn.Module:
    if name not in CORRELATIONS:
        raise ValueError(f"unknown correlation {name!r}; choose one of {sorted(CORRELATIONS)}")
    return CORRELATIONS[name](n_agents, **options)
