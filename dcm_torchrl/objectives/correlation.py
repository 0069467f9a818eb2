"""Correlation matrices ``f``: how much robot i's target listens to robot j's value.

DCM-MultiQ's target is ``y_i = R_i + gamma * sum_j f(i, j) V_j(s'_j)`` with ``f`` row-stochastic
(each row sums to one). The paper uses the uniform ``f = 1/n``; independent Q-learning is
``f = I``. A correlation is an ``nn.Module`` so that a *dynamic* matrix (recomputed from the
robots' positions every step) fits the same slot as a fixed one: ``forward(position [B, n, 2])``
returns ``[n, n]`` (static) or ``[B, n, n]`` (dynamic).

The loss needs ``f`` only through its product with the robots' values, :func:`mix`:
``mix(f, x)_i = sum_j f(i, j) x_j``. As a matrix product that costs ``O(n^2)`` per environment;
the matrices the paper and the baselines use (uniform, identity, self-weighted) all have the form
``a I + b 11^T``, for which the product is ``a x + b sum_j x_j`` (:func:`exchangeable_mix`),
``O(n)``, which keeps the cost of an agent-step flat in ``n`` (the paper's scalability claim).
A correlation module says which form its matrix has in its ``form`` attribute (``(a, b)``, or
None for any other matrix); :class:`StaticCorrelation` detects it exactly, and a test holds the
fast path equal to the matrix product.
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


def uniform(n: int, dtype: torch.dtype | None = None) -> torch.Tensor:
    """The paper's ``f(i, j) = 1/n``."""
    return torch.full((n, n), 1.0 / n, dtype=dtype)


def identity(n: int, dtype: torch.dtype | None = None) -> torch.Tensor:
    """``f = I``: each robot bootstraps on its own value only (independent Q-learning)."""
    return torch.eye(n, dtype=dtype)


def self_weighted(n: int, weight: float, dtype: torch.dtype | None = None) -> torch.Tensor:
    """Own weight ``w`` on the diagonal, ``(1 - w) / (n - 1)`` elsewhere (the paper's future work).

    ``w`` in ``[0, 1]`` (validated by the algorithm config, ``algo.self_weight``).
    """
    if n == 1:
        return torch.ones(1, 1, dtype=dtype)
    off = (1.0 - weight) / (n - 1)
    return torch.full((n, n), off, dtype=dtype) + (weight - off) * torch.eye(n, dtype=dtype)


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


def exchangeable_mix(x: torch.Tensor, a, b) -> torch.Tensor:
    """The fast path of :func:`mix` for ``f = a I + b 11^T``: ``a x + b sum_j x_j``, ``[B, n]``.

    ``a``, ``b``: floats, or ``[B, 1]`` tensors, one form per row (:class:`RunCorrelation`);
    then every row takes the general formula, which gives what the floats' shortcuts give.
    """
    if isinstance(b, torch.Tensor):
        return a * x + b * x.sum(-1, keepdim=True)  # [B, n]
    if b == 0.0:  # identity: no sum, so that a diverged robot does not spread NaN
        return x if a == 1.0 else a * x
    mean_part = b * x.sum(-1, keepdim=True)  # [B, 1]
    if a == 0.0:  # uniform
        return mean_part.expand_as(x)
    return a * x + mean_part  # [B, n]


def mix(f: torch.Tensor, x: torch.Tensor, form: tuple[float, float] | None = None) -> torch.Tensor:
    """``sum_j f(i, j) x_j`` ``[B, n]`` for ``f`` ``[n, n]`` or ``[B, n, n]`` and ``x`` ``[B, n]``.

    ``form=(a, b)`` states that ``f == a I + b 11^T`` (see :func:`exchangeable_form`); the product
    is then :func:`exchangeable_mix`, ``O(n)`` instead of the matrix product's ``O(n^2)``.
    """
    if form is not None:
        return exchangeable_mix(x, *form)
    return apply_matrix(f, x)


class StaticCorrelation(nn.Module):
    """A fixed row-stochastic matrix, kept as a buffer (saved with the learner's state)."""

    reads_positions = False  # f does not depend on where the robots are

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


def _refresh_form(module: StaticCorrelation, incompatible_keys) -> None:
    module.form = exchangeable_form(module.matrix)


class RunCorrelation(nn.Module):
    """One fixed matrix per independent run (a grid's points, :mod:`dcm_torchrl.grid`).

    ``matrices [R, n, n]``, each row-stochastic; the batch is ``R`` blocks of ``rows_per_run``
    environments (run-major). ``forward`` returns ``f`` per row ``[B, n, n]``; when every matrix
    is ``a I + b 11^T``, ``form`` is ``(a [B, 1], b [B, 1])``, the per-row fast path of
    :func:`mix` (so DCM's uniform ``f`` and IQL's ``I`` share a batch at ``O(n)`` a robot).
    """

    reads_positions = False

    def __init__(self, matrices: torch.Tensor, rows_per_run: int):
        super().__init__()
        matrices = check_row_stochastic(matrices.float())  # [R, n, n]
        self.register_buffer("matrix", matrices.repeat_interleave(rows_per_run, 0))  # [B, n, n]
        forms = [exchangeable_form(m) for m in matrices]
        self.form = None
        if all(f is not None for f in forms):
            a, b = (torch.tensor([f[k] for f in forms]) for k in (0, 1))  # [R] each
            rows = (
                x.repeat_interleave(rows_per_run).view(-1, 1).to(matrices.device) for x in (a, b)
            )
            self.form = tuple(rows)  # ([B, 1], [B, 1])

    @property
    def n_agents(self) -> int:
        return self.matrix.shape[-1]

    def forward(self, position: torch.Tensor | None = None) -> torch.Tensor:
        return self.matrix  # [B, n, n]


def neighbors(
    position: torch.Tensor, radius: float, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """Row-normalised "within ``radius``" matrix ``[*B, n, n]`` from positions ``[*B, n, 2]``.

    ``f(i, j) = 1 / |N_i|`` for every robot ``j`` whose Euclidean distance to robot ``i`` is at
    most ``radius`` (``N_i`` always contains ``i`` itself), else 0. Who is within ``radius`` is
    decided exactly; ``dtype`` is the precision of the weights (float64 for the theory tool,
    where float32's ``1/3`` would split a 3-robot cluster's eigenvalue 1 from the others).
    """
    diff = (position.unsqueeze(-2) - position.unsqueeze(-3)).float()  # [*B, n, n, 2]
    within = (diff.pow(2).sum(-1) <= radius * radius).to(dtype)  # [*B, n, n], diagonal 1
    return within / within.sum(-1, keepdim=True)


class NeighborCorrelation(nn.Module):
    """A *dynamic* matrix: robot i averages the values of the robots within ``radius`` of it.

    Recomputed every step from the robots' positions after the step (``[B, n, 2]``), so that
    robots that are close, and therefore likely to interact, share their values.
    """

    form = None  # no fixed structure: applied as a matrix product
    reads_positions = True  # recomputed from the positions after every step

    def __init__(self, n_agents: int, radius: float):
        super().__init__()
        self.n_agents = n_agents
        self.radius = float(radius)

    def forward(self, position: torch.Tensor | None = None) -> torch.Tensor:
        if position is None:
            raise ValueError("the neighbors correlation needs the robots' positions")
        return neighbors(position, self.radius)  # [B, n, n]


#: Registry: config name -> builder ``(n_agents, **options) -> Correlation``.
#: The fixed matrices by config name: ``(n, self_weight, dtype) -> f [n, n]``, in ``dtype`` (the
#: theory tool builds them in float64; :class:`StaticCorrelation` stores float32).
MATRICES = {
    "uniform": lambda n, self_weight, dtype=None: uniform(n, dtype),
    "identity": lambda n, self_weight, dtype=None: identity(n, dtype),
    "self": lambda n, self_weight, dtype=None: self_weighted(n, self_weight, dtype),
}
#: Every correlation a config can name: the fixed matrices and the dynamic ``neighbors``
#: (a list: :func:`register_correlation` adds to it).
CORRELATIONS = [*MATRICES, "neighbors"]


def register_correlation(name: str, build) -> None:
    """Makes ``algo.correlation=<name>`` a fixed matrix: ``build(n, self_weight, dtype=None)``
    returns a row-stochastic ``f [n, n]`` (checked when a learner is built). Training, the
    fast ``a I + b 11^T`` path (found by itself) and the theory tool all read it from here
    (docs/extending.md)."""
    if name in CORRELATIONS and name not in MATRICES:
        raise ValueError(f"correlation {name!r} is built in and dynamic; choose another name")
    MATRICES[name] = build
    if name not in CORRELATIONS:
        CORRELATIONS.append(name)


def make_correlation(
    name: str, n_agents: int, self_weight: float = 0.5, radius: float = 2.0, dtype=None
) -> nn.Module:
    """The correlation module a config names (``algo.correlation``, ``algo.self_weight``,
    ``algo.radius``); ``dtype``: the precision a fixed matrix is computed in."""
    if name == "neighbors":
        return NeighborCorrelation(n_agents, radius)
    if name not in MATRICES:
        raise ValueError(f"unknown correlation {name!r}; choose one of {sorted(CORRELATIONS)}")
    return StaticCorrelation(MATRICES[name](n_agents, self_weight, dtype))
