"""Dirichlet learning of A, B and D: concentration parameters accumulate posterior-weighted counts.

With a Dirichlet prior ``a`` over each column of a categorical table, the variational update after one step is
``a <- a + eta * o ⊗ q(s)`` for the likelihood, ``b_u <- b_u + eta * q(s_{t+1}) ⊗ q(s_t)`` for the transition of the
control ``u`` taken, ``d <- d + eta * q(s_1)`` for the initial state (Friston et al. 2016, "Active inference and
learning", Neuroscience & Biobehavioral Reviews 68; Da Costa et al. 2020, "Active inference on discrete
state-spaces: a synthesis", J. Math. Psychol. 99, appendix). The table used for inference is the expected value
``E[A] = a / sum_o a``. The expected information gain about the parameters (novelty) enters the expected free
energy as ``-o_tau^T W q(s_tau)`` with ``W = (1/a - 1/a_0) / 2`` elementwise, ``a_0`` the column sums.

Counts land only where the prior concentration is positive: a zero of ``a`` is a structurally impossible entry
and stays zero (SPM's ``da .* (a > 0)``, also pymdp's), whatever the posterior puts on it.

All functions are pure and batched over agents; with several dependencies the outer product runs over the
product of the factor marginals.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


def expected_probabilities(concentration: torch.Tensor, axis: int = 0) -> torch.Tensor:
    """``E[A] = a / sum_axis a``: the mean of the Dirichlet over each slice along ``axis``."""
    return concentration / concentration.sum(dim=axis, keepdim=True)


def _outer(first: torch.Tensor, marginals: Sequence[torch.Tensor]) -> torch.Tensor:
    """``sum_b first_b ⊗ q_1,b ⊗ ... ⊗ q_k,b``: ``first`` ``(B, n)``, marginals ``(B, m_j)`` -> ``(n, *m)``."""
    operands: list = [first, [0, 1]]
    for j, marginal in enumerate(marginals):
        operands += [marginal, [0, 2 + j]]
    return torch.einsum(*operands, list(range(1, 2 + len(marginals))))


def update_likelihood_concentration(
    concentration: torch.Tensor,
    observation: torch.Tensor,
    marginals: Sequence[torch.Tensor],
    learning_rate: float = 1.0,
) -> torch.Tensor:
    """``a <- a + eta (a > 0) ⊙ sum_b o_b ⊗ q_b(s_deps)``.

    Parameters
    ----------
    concentration : ``(r, *m_deps)`` Dirichlet parameters of ``A_g``.
    observation : ``(B, r)`` one-hot (all zeros = missing: no count).
    marginals : the posterior marginals ``(B, m_d)`` of the modality's factors, in their listed order.

    Returns
    -------
    ``(r, *m_deps)``.
    """
    return concentration + learning_rate * _outer(observation, marginals) * (concentration > 0)


def update_transition_concentration(
    concentration: torch.Tensor,
    action: torch.Tensor,
    next_marginal: torch.Tensor,
    previous_marginals: Sequence[torch.Tensor],
    learning_rate: float = 1.0,
) -> torch.Tensor:
    """``b[u] <- b[u] + eta (b[u] > 0) ⊙ sum_{b: u_b = u} q_b(s_{t+1}) ⊗ q_b(s_t,deps)``.

    Parameters
    ----------
    concentration : ``(n, m, *m_deps)`` Dirichlet parameters of ``B_f`` (control first).
    action : ``(B,)`` long, the control each agent took.
    next_marginal : ``(B, m)`` posterior after the step.
    previous_marginals : posterior marginals ``(B, m_d)`` of the transition's factors before the step.

    Returns
    -------
    ``(n, m, *m_deps)``.
    """
    controls = torch.nn.functional.one_hot(action, concentration.shape[0]).to(concentration.dtype)  # (B, n)
    operands: list = [controls, [0, 1], next_marginal, [0, 2]]
    for j, marginal in enumerate(previous_marginals):
        operands += [marginal, [0, 3 + j]]
    counts = torch.einsum(*operands, list(range(1, 3 + len(previous_marginals))))
    return concentration + learning_rate * counts * (concentration > 0)


def update_initial_concentration(
    concentration: torch.Tensor, marginal: torch.Tensor, learning_rate: float = 1.0
) -> torch.Tensor:
    """``d <- d + eta (d > 0) ⊙ sum_b q_b(s_1)``: ``(m,)``, ``(B, m)`` -> ``(m,)``."""
    return concentration + learning_rate * marginal.sum(0) * (concentration > 0)


def novelty_weights(concentration: torch.Tensor, axis: int = 0) -> torch.Tensor:
    """``W = (1/a - 1/a_0) / 2`` with ``a_0 = sum_axis a``: large where few counts were seen, 0 for zero entries."""
    total = concentration.sum(dim=axis, keepdim=True)
    weights = 0.5 * (1.0 / concentration.clamp_min(1e-16) - 1.0 / total.clamp_min(1e-16))
    return weights * (concentration > 0)
