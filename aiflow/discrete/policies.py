"""Planning from a belief: predicted states of every plan, their expected free energy and the plan posterior.

:func:`infer_policies` is the entry point for callers that already hold a state belief (a behaviour tree's
selector, a task-and-motion planner): no observation is needed, ``q(pi) = softmax(ln E - gamma G(pi))``. The
per-plan free energy ``F(pi)`` is left out because, with the future unobserved, it is the same for every plan
(each predicted state is exactly ``B s_{tau-1}``, so every future term of ``F`` is the constant ``-ln(e^-16)``
per modality).

Factors are propagated as a product of marginals (the mean-field factorisation of Friston et al. 2017,
"Active inference: a process theory", and of pymdp): a factor whose transition depends on other factors is
predicted from the marginals of those factors, and a modality that depends on several factors is predicted from
the product of their marginals. This is exact when every factor's transition depends on itself only and the
belief is a product of marginals.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from .maths import entropy_of_columns, log_stable


def expectation(table: torch.Tensor, marginals: Sequence[torch.Tensor], num_kept: int) -> torch.Tensor:
    """``sum_{s_1..s_k} table[..., kept, s_1, .., s_k] prod_j q_j(..., s_j)`` under a product of marginals.

    ``table`` ``(..., *kept, m_1, .., m_k)`` with ``num_kept`` kept axes; each marginal ``(..., m_j)``; leading axes
    broadcast. Returns ``(..., *kept)``.
    """
    kept = list(range(num_kept))
    summed = list(range(num_kept, num_kept + len(marginals)))
    operands: list = [table, [Ellipsis, *kept, *summed]]
    for axis, marginal in zip(summed, marginals, strict=True):
        operands += [marginal, [Ellipsis, axis]]
    return torch.einsum(*operands, [Ellipsis, *kept])


def predict_plan_states(
    belief: Sequence[torch.Tensor],
    transitions: Sequence[torch.Tensor],
    plans: torch.Tensor,
    transition_dependencies: Sequence[Sequence[int]] | None = None,
) -> list[torch.Tensor]:
    """Predicted marginals of every factor along every plan, ``q_f(s_tau | pi)``, for ``tau = 1..L``.

    ``q_f(s'_{tau+1}) = sum_{s_deps} B_f[u_f(pi, tau), s', s_deps] prod_{d in deps(f)} q_d(s_d, tau)``.

    Parameters
    ----------
    belief : F tensors ``(B, m_f)``, the current marginals.
    transitions : F tensors ``(n_f, m_f, *m_deps(f))``; ``B_f[a, s', s_deps]``, columns categorical over ``s'``.
    plans : ``(P, L, F)`` long, per-factor control indices.
    transition_dependencies : the factors each factor's transition depends on (default ``[[0], [1], ...]``).

    Returns
    -------
    F tensors ``(B, P, L, m_f)``.
    """
    num_factors = len(transitions)
    dependencies = transition_dependencies or [[f] for f in range(num_factors)]
    num_plans, length = plans.shape[:2]
    current = [b.unsqueeze(1).expand(-1, num_plans, -1) for b in belief]
    steps: list[list[torch.Tensor]] = [[] for _ in range(num_factors)]
    for tau in range(length):  # sequential in time; plans and agents are batched
        nxt = []
        for f in range(num_factors):
            matrices = transitions[f][plans[:, tau, f]]  # (P, m_f, *m_deps), broadcast over agents
            nxt.append(expectation(matrices, [current[d] for d in dependencies[f]], num_kept=1))
        current = nxt
        for f in range(num_factors):
            steps[f].append(current[f])
    return [torch.stack(s, dim=2) for s in steps]


def infer_policies(
    belief: Sequence[torch.Tensor],
    likelihoods: Sequence[torch.Tensor],
    transitions: Sequence[torch.Tensor],
    log_preferences: Sequence[torch.Tensor],
    plans: torch.Tensor,
    likelihood_dependencies: Sequence[Sequence[int]] | None = None,
    transition_dependencies: Sequence[Sequence[int]] | None = None,
    has_preference: Sequence[bool] | None = None,
    log_habits: torch.Tensor | None = None,
    precision: float | torch.Tensor = 1.0,
    plan_mask: torch.Tensor | None = None,
    plan_states: Sequence[torch.Tensor] | None = None,
    likelihood_novelty: Sequence[torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Plan posterior and expected free energy of every plan, from a state belief.

    ``G(pi) = sum_tau sum_g o_g^T [ln o_g - ln C_g] + H[A_g]^T q(s_deps(g))``, with ``o_g = A_g q(s_deps(g))`` and
    ``q(s_deps)`` the product of the predicted marginals (:func:`predict_plan_states`);
    ``q(pi) = softmax(ln E - gamma G(pi))``.

    Parameters
    ----------
    belief : F tensors ``(B, m_f)``.
    likelihoods : G tensors ``(r_g, *m_deps(g))``, ``A_g[o, s_deps] = P(o | s_deps)``.
    transitions : F tensors ``(n_f, m_f, *m_deps(f))``.
    log_preferences : G tensors ``(r_g,)`` or ``(B, r_g)``, ``ln C_g`` as used in the risk.
    plans : ``(P, L, F)`` long.
    likelihood_dependencies : factors of each modality (default ``[[0], [1], ...]``).
    transition_dependencies : factors of each factor's transition (default ``[[0], [1], ...]``).
    has_preference : per modality; False reads a flat ``ln C`` (no preference): the risk reduces to ``-H[o_g]``, so
        the epistemic value ``H[o_g] - E_q H[A_g]`` is kept.
    log_habits : ``(P,)`` ``ln E`` (default uniform)
    precision : gamma
    plan_mask : ``(B, P)`` bool.
    plan_states : the output of :func:`predict_plan_states`, if already computed.
    likelihood_novelty : G tensors ``W_g`` shaped like ``A_g`` (:func:`aiflow.discrete.dirichlet.novelty_weights`);
        adds ``-o_g^T W_g q(s_deps)`` (the expected information gain about ``A_g``) to ``G``.

    Returns
    -------
    plan posterior ``(B, P)`` and expected free energy ``(B, P)``.
    """
    if plans.ndim != 3 or plans.shape[2] != len(transitions):
        raise ValueError(f"plans: expected shape (P, L, {len(transitions)}), got {tuple(plans.shape)}")
    if len(belief) != len(transitions):
        raise ValueError(f"belief: expected {len(transitions)} factor marginals, got {len(belief)}")
    dependencies = likelihood_dependencies or [[g] for g in range(len(likelihoods))]
    states = plan_states or predict_plan_states(belief, transitions, plans, transition_dependencies)
    total = None
    for g, likelihood in enumerate(likelihoods):
        marginals = [states[d] for d in dependencies[g]]  # each (B, P, L, m_d)
        observations = expectation(likelihood, marginals, num_kept=1)  # (B, P, L, r)
        entropy = entropy_of_columns(likelihood.reshape(likelihood.shape[0], -1)).reshape(likelihood.shape[1:])
        ambiguity = expectation(entropy, marginals, num_kept=0)  # (B, P, L)
        log_c = log_preferences[g]
        log_c = log_c.reshape(-1, 1, 1, log_c.shape[-1]) if log_c.ndim == 2 else log_c
        if has_preference is not None and not has_preference[g]:
            log_c = torch.zeros_like(log_c)
        value = ambiguity + (observations * (log_stable(observations) - log_c)).sum(-1)
        if likelihood_novelty is not None:
            value = value - (observations * expectation(likelihood_novelty[g], marginals, num_kept=1)).sum(-1)
        total = value.sum(-1) if total is None else total + value.sum(-1)
    logits = -precision * total
    if log_habits is not None:
        logits = logits + log_habits
    if plan_mask is not None:
        logits = logits.masked_fill(~plan_mask, float("-inf"))
    return torch.softmax(logits, dim=-1), total
