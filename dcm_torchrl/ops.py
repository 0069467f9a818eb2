"""Tensor ops written the way that is fast on a CPU, shared by the hot paths that need them."""

from __future__ import annotations

import torch


def take_rows(source: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``source[index]`` along dim 0 for an ``index`` of any shape: ``[*index.shape, ...]``.

    By ``index_select``, not advanced indexing: the same values, 2-5x faster on a CPU (advanced
    indexing goes through a general TensorIterator gather; this copies whole rows). A grid
    move's deltas, a Q table's rows and the update's single entries all go through it.
    """
    values = source.index_select(0, index.reshape(-1))  # [prod(index.shape), ...]
    return values.view(*index.shape, *source.shape[1:])
