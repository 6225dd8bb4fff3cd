"""Plans (policies): enumeration, per-factor decomposition, plan posterior, model average and action selection."""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import torch


def enumerate_plans(num_controls: Sequence[int], policy_len: int) -> torch.Tensor:
    """Every combination of per-factor controls over ``policy_len`` steps.

    Parameters
    ----------
    num_controls : number of controls ``n_f`` of each of the F factors.

    Returns
    -------
    ``(P, L, F)`` long, ``P = (prod_f n_f)^L`` (e.g. 5 binary-control factors, L = 2 -> 1024 plans).
    """
    if policy_len < 1:
        raise ValueError(f"policy_len: expected >= 1, got {policy_len}")
    if any(n < 1 for n in num_controls):
        raise ValueError(f"num_controls: expected every factor to have >= 1 control, got {list(num_controls)}")
    step_actions = list(itertools.product(*[range(n) for n in num_controls]))
    plans = list(itertools.product(step_actions, repeat=policy_len))
    return torch.tensor(plans, dtype=torch.long).reshape(len(plans), policy_len, len(num_controls))


def factor_sequences(plans: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Decompose plans into the distinct control sequences of each factor.

    With independent factors the beliefs of factor f under a plan depend only on that factor's control sequence,
    so inference and expected free energy are computed once per distinct sequence ``u`` and gathered per plan:
    ``G(pi) = sum_f G_f(u_f(pi))``. This is exact, and turns ``P * F`` rollouts into ``sum_f U_f``.

    Parameters
    ----------
    plans : ``(P, L, F)`` long.

    Returns
    -------
    sequences : ``(F, U, L)`` long, the distinct sequences of each factor, padded to ``U = max_f U_f`` by repeating
        the first one.
    plan_index : ``(P, F)`` long, ``plan_index[p, f]`` the row of ``sequences[f]`` that plan p uses.
    """
    num_plans, length, num_factors = plans.shape
    uniques, inverses = [], []
    for f in range(num_factors):
        unique, inverse = torch.unique(plans[:, :, f], dim=0, return_inverse=True)
        uniques.append(unique)
        inverses.append(inverse)
    width = max(u.shape[0] for u in uniques)
    sequences = torch.stack([torch.cat([u, u[:1].expand(width - u.shape[0], length)]) for u in uniques])
    return sequences, torch.stack(inverses, dim=1)


def plan_posterior(
    expected_free_energy: torch.Tensor,
    free_energy: torch.Tensor,
    log_habits: torch.Tensor,
    precision: torch.Tensor | float = 1.0,
    plan_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """``pi = softmax(ln E - gamma * G - F)`` over plans.

    Parameters
    ----------
    expected_free_energy, free_energy : ``(..., P)``; log_habits : ``(P,)`` or ``(..., P)`` ``ln E``;
    precision : policy precision gamma (1 in the research); plan_mask : ``(..., P)`` bool, False excludes a plan.

    Returns
    -------
    ``(..., P)`` summing to one.
    """
    logits = log_habits - precision * expected_free_energy - free_energy
    if plan_mask is not None:
        logits = logits.masked_fill(~plan_mask, float("-inf"))
    return torch.softmax(logits, dim=-1)


def sequence_marginals(plan_probabilities: torch.Tensor, plan_index: torch.Tensor, num_sequences: int) -> torch.Tensor:
    """Probability of each factor's control sequence: ``q_f(u) = sum_{pi: u_f(pi) = u} q(pi)``.

    ``plan_probabilities`` ``(B, P)``, ``plan_index`` ``(P, F)`` -> ``(B, F, U)``.
    """
    batch = plan_probabilities.shape[0]
    num_factors = plan_index.shape[1]
    out = plan_probabilities.new_zeros(batch, num_factors, num_sequences)
    index = plan_index.T.unsqueeze(0).expand(batch, -1, -1)
    return out.scatter_add_(2, index, plan_probabilities.unsqueeze(1).expand(-1, num_factors, -1))


def bayesian_model_average(sequence_probabilities: torch.Tensor, sequence_states: torch.Tensor) -> torch.Tensor:
    """``s_tau = sum_pi q(pi) s_tau^pi``, computed per factor through the sequence marginals.

    ``sequence_probabilities`` ``(B, F, U)``, ``sequence_states`` ``(B, F, U, T, m)`` -> ``(B, F, T, m)``.
    """
    return torch.einsum("bfu,bfutm->bftm", sequence_probabilities, sequence_states)


def select_action(
    plan_probabilities: torch.Tensor,
    plans: torch.Tensor,
    mode: str = "max_plan",
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """First control of the chosen plan for each agent.

    ``mode = "max_plan"`` (the research): the most likely plan; ties go to the lowest index, so list Idle first.
    ``mode = "sample"``: a plan sampled from its posterior.

    ``plan_probabilities`` ``(B, P)``, ``plans`` ``(P, L, F)`` -> ``(B, F)`` long.
    """
    if mode == "max_plan":
        chosen = plan_probabilities.argmax(dim=-1)
    elif mode == "sample":
        chosen = torch.multinomial(plan_probabilities, 1, generator=generator).squeeze(-1)
    else:
        raise ValueError(f"mode: expected 'max_plan' or 'sample', got {mode!r}")
    return plans[chosen, 0, :]
