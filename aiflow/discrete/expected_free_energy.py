"""Expected free energy of predicted states: risk (reward seeking) plus ambiguity (information seeking)."""

from __future__ import annotations

import torch

from .maths import entropy_of_columns, log_stable


def predicted_observations(likelihood: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
    """``o_tau = A s_tau``: ``likelihood`` ``(r, m)`` or ``(..., r, m)``, ``states`` ``(..., m)`` -> ``(..., r)``."""
    return torch.einsum("...rm,...m->...r", likelihood, states)


def risk(observations: torch.Tensor, log_preference: torch.Tensor) -> torch.Tensor:
    """Risk ``o^T [ln o - ln C]`` of predicted observations ``(..., r)`` under raw preferences ``ln C`` ``(..., r)``.

    ``C`` is used raw with the log convention (``ln C = ln(C + e^-16)``), as in the research's Example 2:
    ``C = [1, 0]``, ``o = [.86, .14]`` gives 1.84.
    """
    return (observations * (log_stable(observations) - log_preference)).sum(dim=-1)


def ambiguity(likelihood: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
    """Ambiguity ``-diag(A^T ln A)^T s``: expected entropy of the observation given the state, ``(...,)``.

    The research calls it the information term (Example 3: 0.58 vs 0.35).
    """
    return (entropy_of_columns(likelihood) * states).sum(dim=-1)


def expected_free_energy(
    likelihood: torch.Tensor,
    states: torch.Tensor,
    log_preference: torch.Tensor,
    has_preference: torch.Tensor | bool = True,
) -> torch.Tensor:
    """``G(pi, tau) = o_tau^T [ln o_tau - ln C] - diag(A^T ln A)^T s_tau`` with ``o_tau = A s_tau``.

    Parameters
    ----------
    likelihood : ``(..., r, m)``
    states : ``(..., m)``
    log_preference : ``(..., r)`` ``ln(C + e^-16)``.
    has_preference : bool or bool tensor broadcastable to ``(...,)``. False means *no* preference: ``ln C`` is
        flat, the risk reduces to ``-H[o]`` and ``G = -(H[o] - E_s H[A])`` is minus the epistemic value (the
        information the outcome carries about the state), which is kept.

    Returns
    -------
    ``(...,)`` summed over nothing but the outcome and state axes; sum over tau and modalities yourself.
    """
    observations = predicted_observations(likelihood, states)
    if not isinstance(has_preference, bool):
        log_preference = log_preference * has_preference.to(log_preference.dtype).unsqueeze(-1)
    elif not has_preference:
        log_preference = torch.zeros_like(log_preference)
    return risk(observations, log_preference) + ambiguity(likelihood, states)
