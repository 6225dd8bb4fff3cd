"""Elementary maths shared by the discrete Active Inference functions.

One log convention everywhere, as in the research: ``ln(x) := ln(x + e^-16)``. It keeps logs of zero probabilities
finite (``ln 0 -> -16``), which is also what makes a missing observation (an all-zero vector ``o``) carry a constant,
state-independent log-likelihood ``ln(A^T o) = -16``.
"""

from __future__ import annotations

import math

import torch

LOG_EPSILON = math.exp(-16.0)
"""The additive constant of the log convention, ``e^-16``."""

MASKED = -1.0e4
"""Finite log-value given to structurally impossible (padded) entries so that softmax maps them to exactly 0."""


def log_stable(x: torch.Tensor) -> torch.Tensor:
    """``ln(x + e^-16)``, elementwise (the log convention of the research)."""
    return torch.log(x + LOG_EPSILON)


def probability_logits(probabilities: torch.Tensor) -> torch.Tensor:
    """Logits whose softmax gives back ``probabilities`` (any shape): ``ln max(p, 1e-30)``; structural zeros become
    1e-30, i.e. exactly 0 in float32 sums."""
    return torch.log(probabilities.clamp_min(1e-30))


def masked_softmax(logits: torch.Tensor, mask: torch.Tensor | None, dim: int = -1) -> torch.Tensor:
    """``softmax(logits)`` over ``dim`` with entries where ``mask`` is False forced to probability 0."""
    if mask is not None:
        logits = logits.masked_fill(~mask, MASKED)
    return torch.softmax(logits, dim=dim)


def entropy_of_columns(matrix: torch.Tensor) -> torch.Tensor:
    """Column entropies ``H_j = -sum_i M_ij ln(M_ij)`` of ``matrix`` ``(..., r, m)`` -> ``(..., m)``.

    ``-diag(A^T ln A)`` in the notation of the research: the ambiguity of each hidden state.
    """
    return -(matrix * log_stable(matrix)).sum(dim=-2)
