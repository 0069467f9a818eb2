"""Each update rule linearised around a fixed greedy policy: ``dQ = A Q + B R`` (paper eq. 6-9).

Once every robot keeps taking the same action in the same state, ``V = Q`` and the ``n`` entries
of one joint transition move linearly. The matrices are part of the objectives' definition (the
algorithm registry hands them to the theory tool, :mod:`dcm_torchrl.analysis`, which computes
their spectra and bounds; docs/theory.md), so they live here, below both, in double precision.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from dcm_torchrl.objectives.correlation import check_row_stochastic
from dcm_torchrl.objectives.vdn import vdn_entry_rate

DTYPE = torch.float64  # the theory, and its empirical check, run in double precision


# ---------------------------------------------------------------------------- inputs
def as_correlation(matrix, n: int | None = None) -> torch.Tensor:
    """``matrix`` as a float64 correlation matrix ``[n, n]``; a clear error if it is not one.

    Why not just ``check_row_stochastic``: the analysis takes matrices from the command line, so
    the error must show the matrix that was given, not only what is wrong with it.
    """
    try:
        f = torch.as_tensor(matrix, dtype=DTYPE)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"matrix={matrix!r} is not a square matrix of numbers") from None
    if n is not None and tuple(f.shape) != (n, n):
        raise ValueError(
            f"matrix={f.tolist()} has shape {tuple(f.shape)}; {n} robots need an [{n}, {n}] matrix"
        )
    try:
        check_row_stochastic(f)
    except ValueError as err:
        raise ValueError(f"matrix={f.tolist()} is not a correlation matrix: {err}") from None
    return f


# ---------------------------------------------------------------------------- the linear system
class LinearUpdate(NamedTuple):
    """``dQ = A Q + B R`` for the n entries of one joint transition, linearised with ``V = Q``."""

    A: torch.Tensor  # [n, n] state matrix (eq. 8)
    B: torch.Tensor  # [n, n] how the rewards enter: alpha I (DCM), s 1 1^T (VDN)
    W: torch.Tensor  # [n, n] the bootstrap part of A: alpha gamma f (eq. 6)

    @property
    def M(self) -> torch.Tensor:
        """The discrete iteration matrix ``I + A`` ``[n, n]``: ``Q_{k+1} = M Q_k + B R``."""
        return torch.eye(self.A.shape[-1], dtype=self.A.dtype) + self.A


def update_matrix(f, alpha, gamma: float) -> LinearUpdate:
    """DCM-MultiQ (IQL is ``f = I``): ``W = D gamma f``, ``A = W - D``, ``B = D``, ``D = diag(alpha)``.

    ``alpha`` is a scalar (the paper) or a per-robot rate ``[n]``: a hysteretic learner moves
    robot i with ``alpha`` or ``beta`` depending on the sign of its TD error, so each sign pattern
    is one linear piece with its own ``D``. ``gamma = 0`` is the non-bootstrapping case (a
    terminal transition, or ``s' != s`` with ``V(s')`` held fixed).
    """
    f = as_correlation(f)
    D = torch.diag(torch.as_tensor(alpha, dtype=DTYPE).expand(f.shape[-1]))  # [n, n]
    W = float(gamma) * D @ f  # [n, n]
    return LinearUpdate(A=W - D, B=D, W=W)


def vdn_update(n: int, alpha: float, gamma: float, step: str) -> LinearUpdate:
    """VDN: one team TD error ``sum R + gamma sum V - sum Q`` moves every entry by ``s`` times it.

    ``s = vdn_entry_rate(alpha, n, step)``, the rule the learner itself uses. With ``V = Q``:
    ``dQ_i = s (sum_j R_j + (gamma - 1) sum_j Q_j)`` for every i, so ``A = s (gamma - 1) 1 1^T``:
    eigenvalue ``-s n (1 - gamma)`` along ``1`` and 0 on the ``n - 1`` directions orthogonal to
    it, which the update never moves (only the sum is learnt).
    """
    s = vdn_entry_rate(alpha, n, step)
    ones = torch.ones(n, n, dtype=DTYPE)  # [n, n]
    gamma = float(gamma)
    return LinearUpdate(A=s * (gamma - 1.0) * ones, B=s * ones, W=s * gamma * ones)
