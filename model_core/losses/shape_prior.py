"""Losses of the shape prior and of its weak supervision (REFERENCES.md §2).

- :func:`sign_loss`: MSE(tanh(f), sign(SDF)) over query points; the decoder already returns tanh(f).
- :func:`retrieval_loss`: L_ret = ||z - z~||^2, the squared distance of an encoder's embedding to its target (the
  class-mean embedding of the prior, or a random training embedding of the class), summed over the C embedding
  dimensions and averaged over the batch.

Shapes: B batch, M query points, C embedding width.
"""

from __future__ import annotations

import torch


def sign_loss(pred: torch.Tensor, signs: torch.Tensor) -> torch.Tensor:
    """pred (B, M) = tanh(f) in [-1, 1], signs (B, M) in {-1, +1} (-1 inside) -> scalar mean squared error."""
    if pred.shape != signs.shape or pred.ndim != 2:
        raise ValueError(f"pred, signs: expected two (B, M) tensors, got {tuple(pred.shape)} and {tuple(signs.shape)}")
    return (pred - signs).pow(2).mean()


def retrieval_loss(z: torch.Tensor, z_target: torch.Tensor) -> torch.Tensor:
    """z (B, C), z_target (B, C) (no gradient flows into the target) -> scalar mean over B of ||z - z_target||^2."""
    if z.shape != z_target.shape or z.ndim != 2:
        raise ValueError(f"z, z_target: expected two (B, C) tensors, got {tuple(z.shape)} and {tuple(z_target.shape)}")
    return (z - z_target.detach()).pow(2).sum(dim=1).mean()
