"""Plans (policies): enumeration, per-factor decomposition, plan posterior, model average and action selection."""

from __future__ import annotations

import itertools
import math
import numbers
from collections.abc import Sequence

import torch

#: the largest plan set :func:`enumerate_plans` builds (2^20: 20 binary choices; 1 M plans of a few factors take
#: tens of MB per belief tensor)
MAX_PLANS = 2**20


def enumerate_plans(num_controls: Sequence[int], policy_len: int) -> torch.Tensor:
    """Every combination of per-factor controls over ``policy_len`` steps.

    Parameters
    ----------
    num_controls : number of controls ``n_f`` of each of the F factors.

    Returns
    -------
    ``(P, L, F)`` long, ``P = (prod_f n_f)^L`` (e.g. 5 binary-control factors, L = 2 -> 1024 plans). Raises
    ``ValueError`` with the size and how to reduce it when ``P`` exceeds :data:`MAX_PLANS`.
    """
    if isinstance(policy_len, bool) or not isinstance(policy_len, int) or policy_len < 1:
        raise ValueError(f"policy_len: expected an int >= 1, got {policy_len!r}")
    if (
        isinstance(num_controls, str | torch.Tensor)
        or not hasattr(num_controls, "__len__")
        or len(num_controls) == 0
        or any(isinstance(n, bool) or not isinstance(n, numbers.Integral) for n in num_controls)
    ):
        raise ValueError(f"num_controls: expected a list of ints, one per factor, got {num_controls!r}")
    if any(n < 1 for n in num_controls):
        raise ValueError(f"num_controls: expected every factor to have >= 1 control, got {list(num_controls)}")
    count = math.prod(num_controls) ** policy_len
    if count > MAX_PLANS:
        gib = count * policy_len * len(num_controls) * 8 / 2**30
        raise ValueError(
            f"plans: policy_len={policy_len} over controls {list(num_controls)} gives {count} plans "
            f"({gib:.1f} GiB for the plan table alone, more for their beliefs), above the limit of {MAX_PLANS}; "
            "use a shorter policy_len, fewer controllable factors (a factor with one control adds no plans), "
            "or pass a sampled plan set as plans=(P, L, F)"
        )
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


def sequence_prefixes(sequences: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """The prefix tree of every factor's control sequences, so beliefs along them are predicted once per distinct
    prefix: sequences sharing their first tau controls share ``s_tau``.

    Parameters
    ----------
    sequences : ``(F, U, L)`` long (:func:`factor_sequences`).

    Returns
    -------
    For each depth tau = 1 .. L: ``parent`` ``(F, W_tau)`` (the index of a prefix's first tau - 1 controls among
    depth tau - 1's prefixes; 0 at depth 1), ``control`` ``(F, W_tau)`` (its last control) and ``index``
    ``(F, U)`` (the prefix of sequence u at depth tau), with ``W_tau`` the largest count of distinct prefixes of
    a factor (padded with copies of prefix 0). ``s_tau[w] = B_{control[w]} s_{tau-1}[parent[w]]``.
    """
    num_factors, num_sequences, length = sequences.shape
    levels = []
    previous = torch.zeros(num_factors, num_sequences, dtype=torch.long, device=sequences.device)
    for tau in range(1, length + 1):
        inverses = [torch.unique(sequences[f, :, :tau], dim=0, return_inverse=True)[1] for f in range(num_factors)]
        index = torch.stack(inverses)  # (F, U)
        width = int(index.max()) + 1
        parent = torch.zeros(num_factors, width, dtype=torch.long, device=sequences.device)
        control = torch.zeros(num_factors, width, dtype=torch.long, device=sequences.device)
        parent.scatter_(1, index, previous)  # every sequence of a prefix writes the same parent and control
        control.scatter_(1, index, sequences[:, :, tau - 1])
        levels.append((parent, control, index))
        previous = index
    return levels


def joint_controls(plans: torch.Tensor, num_controls: Sequence[int]) -> torch.Tensor:
    """The joint control ``c_tau = sum_f u_f(tau) prod_{f' > f} n_f'`` ``(P, L)`` of every plan and step (C order
    over the factors) from per-factor controls ``plans`` ``(P, L, F)`` and ``num_controls`` ``n_f``."""
    strides = [math.prod(num_controls[f + 1 :]) for f in range(plans.shape[-1])]
    return (plans * torch.tensor(strides, dtype=torch.long, device=plans.device)).sum(-1)


def joint_prefix_tree(plans: torch.Tensor, num_controls: Sequence[int]) -> tuple[list[torch.Tensor], torch.Tensor]:
    """The prefix tree of the plans over joint controls, for a rollout that expands every prefix by every control.

    A plan's joint control at step tau is ``c_tau`` of :func:`joint_controls` (``N = prod_f n_f`` joint
    controls). Expanding each of the ``W_{tau-1}`` prefixes of depth tau - 1 by all N controls gives
    ``N W_{tau-1}`` children, child ``c W_{tau-1} + w`` being prefix w followed by control c (control-major, so
    the children of one control are contiguous); depth tau's prefixes are the children that
    start some plan, numbered in that order.

    Parameters
    ----------
    plans : ``(P, L, F)`` long per-factor controls.
    num_controls : ``n_f`` of each of the F factors.

    Returns
    -------
    select : L tensors ``(W_tau,)`` long, the children (of ``N W_{tau-1}``, ``W_0 = 1``) that are depth tau's
        prefixes, increasing; ``arange(W_tau)`` when every control follows every prefix (as in
        :func:`enumerate_plans`).
    leaf : ``(P,)`` long, the depth-L prefix (the whole plan) of every plan.
    """
    num_plans, length, _ = plans.shape
    joint = joint_controls(plans, num_controls)  # (P, L)
    prefix = torch.zeros(num_plans, dtype=torch.long, device=plans.device)
    width, select = 1, []
    for tau in range(length):
        unique, prefix = torch.unique(joint[:, tau] * width + prefix, sorted=True, return_inverse=True)
        select.append(unique)
        width = unique.shape[0]
    return select, prefix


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
    expected_free_energy, free_energy : ``(..., P)``
    log_habits : ``(P,)`` or ``(..., P)`` ``ln E``;
    precision : policy precision gamma (1 in the research)
    plan_mask : ``(..., P)`` bool, False excludes a plan.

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


def action_marginals(plan_probabilities: torch.Tensor, first_controls: torch.Tensor) -> torch.Tensor:
    """Probability of each factor's next control, ``q_f(u) = sum_{pi: u_f(pi, 1) = u} q(pi)``.

    ``plan_probabilities`` ``(B, P)``, ``first_controls`` ``(P, F, N)`` one-hot first controls -> ``(B, F, N)``.
    """
    return torch.einsum("bp,pfn->bfn", plan_probabilities, first_controls)


ACTION_MODES = ("max_plan", "sample", "marginal", "sample_marginal")


def select_action(
    plan_probabilities: torch.Tensor,
    plans: torch.Tensor,
    mode: str = "max_plan",
    generator: torch.Generator | None = None,
    action_precision: float | torch.Tensor = 1.0,
    first_controls: torch.Tensor | None = None,
) -> torch.Tensor:
    """Each agent's next control per factor.

    - ``"max_plan"`` (the research): first control of the most likely plan; ties go to the lowest index, so list
      Idle first.
    - ``"sample"``: first control of a plan drawn from ``softmax(alpha ln q(pi))``.
    - ``"marginal"``: per factor the most likely control of the action marginal ``q_f(u)``
      (:func:`action_marginals`, pymdp's deterministic mode).
    - ``"sample_marginal"``: per factor a control drawn from ``softmax(alpha ln q_f(u))`` (pymdp's stochastic mode).

    ``alpha`` is the action precision (inverse temperature). ``plan_probabilities`` ``(B, P)``, ``plans``
    ``(P, L, F)``, ``first_controls`` ``(P, F, N)`` (default: one-hot of ``plans[:, 0]``) -> ``(B, F)`` long.
    """
    if mode not in ACTION_MODES:
        raise ValueError(f"mode: expected one of {ACTION_MODES}, got {mode!r}")
    if mode in ("sample", "sample_marginal"):  # multinomial fails on NaN weights with a message naming neither
        if not bool(torch.isfinite(plan_probabilities).all()):
            raise ValueError("plan_probabilities: expected finite probabilities, got NaN or inf")
        alpha = torch.as_tensor(action_precision)
        if not bool(torch.all(torch.isfinite(alpha) & (alpha > 0))):
            raise ValueError(f"action_precision: expected a finite number > 0, got {action_precision!r}")
    if mode == "max_plan":
        return plans[plan_probabilities.argmax(dim=-1), 0, :]
    if mode == "sample":
        weights = torch.softmax(action_precision * torch.log(plan_probabilities), dim=-1)
        chosen = torch.multinomial(weights, 1, generator=generator).squeeze(-1)
        return plans[chosen, 0, :]
    if first_controls is None:
        first_controls = torch.nn.functional.one_hot(plans[:, 0, :]).to(plan_probabilities.dtype)
    marginals = action_marginals(plan_probabilities, first_controls)  # (B, F, N)
    if mode == "marginal":
        return marginals.argmax(dim=-1)
    weights = torch.softmax(action_precision * torch.log(marginals), dim=-1)
    batch, factors, controls = weights.shape
    return torch.multinomial(weights.reshape(-1, controls), 1, generator=generator).reshape(batch, factors)
