"""Categorical generative model with several state factors and observation modalities, as a torch module.

Each state factor f has ``m_f`` states and ``n_f`` controls; each observation modality g has ``r_g`` outcomes.

- **Independent factors** (the research's robotic models): modality g depends on one factor ``f(g)`` through
  ``A_g`` ``(r_g, m_f(g))`` and factor f's transition on itself, ``B_f`` ``(n_f, m_f, m_f)``. Beliefs and expected
  free energy are computed once per distinct control sequence of each factor and summed per plan by one matrix
  product (exact, and why 1024 plans cost little). Factors of different sizes are padded to common sizes;
  padded states and outcomes have probability exactly 0.
- **Dependency lists** (as in pymdp v1): modality g depends on the factors ``likelihood_dependencies[g]`` through
  ``A_g`` ``(r_g, *m_deps(g))``, and factor f's transition on ``transition_dependencies[f]`` through ``B_f``
  ``(n_f, m_f, *m_deps(f))``. The posterior of the current state is exact (the joint over all factors is
  enumerated) while ``prod_f m_f <= joint_limit``, else a mean-field fixed point; predictions along a plan are a
  product of factor marginals (:mod:`aiflow.discrete.policies`), exact when each transition depends on its own
  factor only; beliefs are carried between steps as factor marginals (the mean-field factorisation of Friston et
  al. 2017, "Active inference: a process theory", Neural Computation 29(1), also pymdp's).

Preferences are explicit: ``preference_mode = "probability"`` reads ``C`` as the research's raw preferences
(non-negative, higher is preferred, used as ``ln(C + e^-16)``); ``"log"`` reads pymdp's log-preferences (any real,
used as ``log_softmax(C)``, which changes G by a constant per modality only). No preference for a modality (``None``
or an all-zero raw C) is a flat ``ln C``: its risk reduces to ``-H[o]``, so the epistemic value is kept.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDict
from torch import nn

from .dirichlet import (
    novelty_weights,
    update_initial_concentration,
    update_likelihood_concentration,
    update_transition_concentration,
)
from .expected_free_energy import expected_free_energy
from .inference import log_likelihood
from .maths import log_stable, masked_softmax
from .planning import (
    bayesian_model_average,
    enumerate_plans,
    factor_sequences,
    joint_controls,
    joint_prefix_tree,
    plan_posterior,
    select_action,
    sequence_prefixes,
)
from .policies import expectation, infer_policies, predict_plan_states
from .validation import (
    STOCHASTIC_TOLERANCE,
    as_tensor,
    check_columns_stochastic,
    check_finite_nonnegative,
    check_shape,
)

PARAMETERS = ("A", "B", "C", "D", "E")
PREFERENCE_MODES = ("probability", "log")
TRANSITION_LAYOUTS = ("control_first", "pymdp")


def _log_probabilities(probabilities: torch.Tensor) -> torch.Tensor:
    # logits whose softmax gives back the probabilities (structural zeros become 1e-30, i.e. exactly 0 in float32 sums)
    return torch.log(probabilities.clamp_min(1e-30))


def _stochastic_along(tensor: torch.Tensor, axis: int) -> bool:
    return bool(((tensor.sum(dim=axis) - 1.0).abs() <= STOCHASTIC_TOLERANCE).all()) and bool((tensor >= 0).all())


def _dependency_lists(value, count: int, num_factors: int, name: str) -> list[list[int]] | None:
    if value is None:
        return None
    if isinstance(value, torch.Tensor) or len(value) != count:
        raise ValueError(f"{name}: expected {count} lists of factor indices, got {value!r}")
    lists = []
    for i, deps in enumerate(value):
        try:
            deps = [int(d) for d in deps]
        except TypeError as error:
            raise ValueError(f"{name}[{i}]: expected a list of factor indices, got {deps!r}") from error
        if not deps or len(set(deps)) != len(deps) or any(not 0 <= d < num_factors for d in deps):
            raise ValueError(f"{name}[{i}]: expected distinct factor indices in [0, {num_factors}), got {deps}")
        lists.append(deps)
    return lists


#: the largest stacked table ``(S, N, S + K)`` (entries) of the dense rollout of :meth:`CategoricalModel.lean_step`
DENSE_TABLE_LIMIT = 2**20

#: the dense rollout expands every prefix by every joint control; it is used while these children number at most
#: this many times the distinct prefixes
DENSE_EXPANSION_LIMIT = 4

#: matrix products of the dense lean step with an inner size and an output up to these are written as a broadcast
#: product and sum, which inductor fuses with their neighbours (at batch 1 a library call costs more than the product)
SMALL_PRODUCT = (32, 2**14)


def _product(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a @ b`` for ``(n, k) @ (k, m)``; a fused multiply-and-sum when ``k`` and ``n m`` are small."""
    if a.shape[-1] > SMALL_PRODUCT[0] or a.shape[0] * b.shape[-1] > SMALL_PRODUCT[1]:
        return a @ b
    return (a.unsqueeze(-1) * b.unsqueeze(0)).sum(1)


#: a probability below this is treated as 0 when the composed lean step groups equal transitions and outcome rows: an
#: outcome ``o < 1e-20`` adds ``|o ln(o + e^-16)| < 2e-19`` to a plan's expected free energy, and beliefs or rows
#: equal but for such entries give terms equal to within as little, far below float32 resolution (structural zeros
#: are stored as logits of 1e-30)
NEGLIGIBLE = 1e-20

def _block_likelihood(A: torch.Tensor) -> torch.Tensor:
    """The block-diagonal likelihood ``(G R, G S)`` of the joint-state tables ``A`` ``(G, R, S)``: ``A_g`` in block
    ``(g, g)``, so one product with the stacked observations ``(B, G R)`` gives every ``A_g^T o_g`` ``(B, G S)``."""
    G, R, S = A.shape
    return torch.einsum("grs,gh->grhs", A, torch.eye(G, dtype=A.dtype, device=A.device)).reshape(G * R, G * S)


_SUBNORMAL, _ONE = 5e-324, 1.0  # a subnormal double, 0 once multiplied where the CPU flushes subnormals

#: compiled graphs of :meth:`CategoricalModel.lean_step` kept (over all models) before torch gives up
LEAN_RECOMPILE_LIMIT = 64


class CategoricalModel(nn.Module):
    """POMDP generative model ``(A, B, C, D, E)`` with batched inference, expected free energy and plan selection.

    Parameters
    ----------
    likelihoods : G tensors ``A_g`` ``(r_g, *m_deps(g))``, ``A_g[o, s_deps] = P(o | s_deps)``, columns categorical.
    transitions : F tensors ``B_f`` ``(n_f, m_f, *m_deps(f))``, ``B_f[a, s', s_deps] = P(s' | s_deps, a)``, columns
        categorical (a ``(m, m)`` matrix is a factor with one control). ``transition_layout = "pymdp"`` reads
        ``(m_f, *m_deps(f), n_f)`` instead.
    preferences : G preference vectors ``C_g`` ``(r_g,)`` (``None`` entries: no preference), read as
        ``preference_mode`` says; required with it. Default: no preferences.
    preference_mode : ``"probability"`` (the research's raw C, non-negative, used as ``ln(C + e^-16)``) or ``"log"``
        (pymdp's log-preferences, used as ``log_softmax(C)``). Required when ``preferences`` is given.
    initial_states : F priors ``D_f`` ``(m_f,)``. Default uniform.
    modality_factors : the factor ``f(g)`` of each modality (independent factors). Default ``g -> g``.
    likelihood_dependencies, transition_dependencies : dependency lists (pymdp v1); the default is independent.
    plans : ``(P, L, F)`` long per-factor control indices. Default :func:`enumerate_plans` with ``policy_len``.
    habits : ``(P,)`` prior over plans ``E``. Default uniform.
    policy_precision : gamma in ``softmax(ln E - gamma G - F)``.
    action_precision : alpha, the inverse temperature of the sampled action modes (:func:`select_action`).
    transition_layout : ``"control_first"`` (``B[a, s', s]``, default) or ``"pymdp"`` (``B[s', s, a]``). A square
        tensor that is categorical in both layouts raises a ``ValueError`` unless the layout is given.
    joint_limit : the largest joint state space ``prod_f m_f`` enumerated exactly for state inference.
    likelihood_concentration, transition_concentration, initial_concentration : Dirichlet parameters ``a_g``,
        ``b_f`` (control first, like ``transitions``), ``d_f`` (pymdp's ``pA``, ``pB``, ``pD``), shaped like the
        tables they govern; the tables used are then their expected values, and :meth:`update_dirichlet` learns
        them (:mod:`aiflow.discrete.dirichlet`).
    novelty : with ``likelihood_concentration``, add the novelty term ``-o^T W q(s)`` (parameter information
        gain) to the expected free energy.
    learn : which of ``"A", "B", "C", "D", "E"`` get ``requires_grad`` (all are stored as unconstrained logits, so any
        gradient step keeps them valid distributions).
    """

    def __init__(
        self,
        likelihoods: Sequence,
        transitions: Sequence,
        preferences: Sequence | None = None,
        initial_states: Sequence | None = None,
        modality_factors: Sequence[int] | None = None,
        plans: torch.Tensor | None = None,
        policy_len: int = 1,
        habits=None,
        policy_precision: float = 1.0,
        learn: Sequence[str] = (),
        dtype: torch.dtype = torch.float32,
        *,
        preference_mode: str | None = None,
        likelihood_dependencies: Sequence[Sequence[int]] | None = None,
        transition_dependencies: Sequence[Sequence[int]] | None = None,
        action_precision: float = 1.0,
        transition_layout: str | None = None,
        joint_limit: int = 4096,
        likelihood_concentration: Sequence | None = None,
        transition_concentration: Sequence | None = None,
        initial_concentration: Sequence | None = None,
        novelty: bool = True,
    ) -> None:
        super().__init__()
        if isinstance(transitions, torch.Tensor) or len(transitions) == 0:
            raise ValueError("transitions: expected a list with one tensor per state factor")
        if isinstance(likelihoods, torch.Tensor) or len(likelihoods) == 0:
            raise ValueError("likelihoods: expected a list with one tensor per observation modality")
        unknown = set(learn) - set(PARAMETERS)
        if unknown:
            raise ValueError(f"learn: unknown parameter names {sorted(unknown)}; expected a subset of {PARAMETERS}")
        if transition_layout is not None and transition_layout not in TRANSITION_LAYOUTS:
            raise ValueError(f"transition_layout: expected one of {TRANSITION_LAYOUTS}, got {transition_layout!r}")
        if preferences is not None and preference_mode not in PREFERENCE_MODES:
            raise ValueError(
                f"preference_mode: expected 'probability' (the research's raw C, used as ln(C + e^-16)) or 'log' "
                f"(pymdp's log-preferences) when preferences are given, got {preference_mode!r}"
            )
        if preference_mode is not None and preference_mode not in PREFERENCE_MODES:
            raise ValueError(f"preference_mode: expected one of {PREFERENCE_MODES}, got {preference_mode!r}")
        self.preference_mode = preference_mode or "probability"
        self._dtype = dtype
        num_factors = len(transitions)

        B = [as_tensor(b, f"transitions[{f}]", dtype) for f, b in enumerate(transitions)]
        for f, b in enumerate(B):
            if b.ndim == 2:
                B[f] = b = b.unsqueeze(0 if transition_layout != "pymdp" else -1)  # a single control
            if b.ndim < 3:
                raise ValueError(f"transitions[{f}]: expected shape (n_controls, m, *m_deps), got {tuple(b.shape)}")
            if transition_layout == "pymdp":
                B[f] = b = b.movedim(-1, 0)
            elif (transition_layout is None and b.shape[0] == b.shape[1] > 1 and _stochastic_along(b, 0)
                  and _stochastic_along(b, 1)):
                raise ValueError(
                    f"transitions[{f}]: shape {tuple(b.shape)} is categorical both as B[a, s', s] and as pymdp's "
                    f"B[s', s, a]; say which with transition_layout='control_first' or 'pymdp' (or use from_pymdp)"
                )
        self.state_sizes = [b.shape[1] for b in B]
        self.num_controls = [b.shape[0] for b in B]
        for f, b in enumerate(B):
            check_finite_nonnegative(b, f"transition B[factor={f}]")
            if transition_layout is None and not _stochastic_along(b, 1) and _stochastic_along(b, 0):
                raise ValueError(
                    f"transitions[{f}]: expected B[a, s', s] with columns categorical over s' (axis 1); this tensor "
                    f"is categorical over axis 0 like pymdp's B[s', s, a]: pass transition_layout='pymdp' or use "
                    f"from_pymdp"
                )
            for a in range(b.shape[0]):
                check_columns_stochastic(b[a].reshape(b.shape[1], -1), f"transition B[factor={f}, control={a}]", axis=0)

        if modality_factors is not None and likelihood_dependencies is not None:
            raise ValueError("modality_factors, likelihood_dependencies: give one of them, not both")
        if modality_factors is not None:
            modality_factors = [int(f) for f in modality_factors]
            if len(modality_factors) != len(likelihoods):
                raise ValueError(
                    f"modality_factors: expected one factor per modality ({len(likelihoods)}), "
                    f"got {len(modality_factors)}"
                )
            for g, f in enumerate(modality_factors):
                if not 0 <= f < num_factors:
                    raise ValueError(f"modality_factors[{g}]: expected a factor index in [0, {num_factors}), got {f}")
            likelihood_dependencies = [[f] for f in modality_factors]
        A_deps = _dependency_lists(likelihood_dependencies, len(likelihoods), num_factors, "likelihood_dependencies")
        if A_deps is None:
            if len(likelihoods) != num_factors:
                raise ValueError(
                    f"modality_factors: needed when the number of modalities ({len(likelihoods)}) differs from the "
                    f"number of factors ({num_factors})"
                )
            A_deps = [[g] for g in range(num_factors)]
        B_deps = _dependency_lists(transition_dependencies, num_factors, num_factors, "transition_dependencies")
        if B_deps is None:
            B_deps = [[f] for f in range(num_factors)]
        for f, (b, deps) in enumerate(zip(B, B_deps, strict=True)):
            expected = (self.num_controls[f], self.state_sizes[f], *[self.state_sizes[d] for d in deps])
            if tuple(b.shape) != expected:
                raise ValueError(
                    f"transitions[{f}]: expected shape (n_controls, m_{f}, *m of factors {deps}) = {expected}, "
                    f"got {tuple(b.shape)}"
                )
        A = [as_tensor(a, f"likelihoods[{g}]", dtype) for g, a in enumerate(likelihoods)]
        for g, (a, deps) in enumerate(zip(A, A_deps, strict=True)):
            sizes = tuple(self.state_sizes[d] for d in deps)
            if a.ndim != 1 + len(deps) or tuple(a.shape[1:]) != sizes:
                factors = f"factor {deps[0]}" if len(deps) == 1 else f"factors {deps}"
                raise ValueError(f"likelihoods[{g}]: expected shape (r, {', '.join(map(str, sizes))}) for {factors}, "
                                 f"got {tuple(a.shape)}")
            check_columns_stochastic(a.reshape(a.shape[0], -1), f"likelihood A[modality={g}]", axis=0)
        self.outcome_sizes = [a.shape[0] for a in A]
        self.likelihood_dependencies, self.transition_dependencies = A_deps, B_deps
        self.concentration_names: dict[str, list[str]] = {}
        A = self._register_concentrations("A", likelihood_concentration, A, 0, dtype) or A
        B = self._register_concentrations("B", transition_concentration, B, 1, dtype) or B
        self.novelty = bool(novelty) and "A" in self.concentration_names
        self.independent = all(len(d) == 1 for d in A_deps) and all(d == [f] for f, d in enumerate(B_deps))
        self.joint_limit = int(joint_limit)
        num_modalities = len(A)

        if initial_states is None:
            D = [torch.full((m,), 1.0 / m, dtype=dtype) for m in self.state_sizes]
        else:
            if isinstance(initial_states, torch.Tensor) or len(initial_states) != num_factors:
                raise ValueError(f"initial_states: expected a list of {num_factors} vectors")
            D = [as_tensor(d, f"initial_states[{f}]", dtype) for f, d in enumerate(initial_states)]
            for f, d in enumerate(D):
                check_shape(d, (self.state_sizes[f],), f"initial_states[{f}]")
                check_columns_stochastic(d.unsqueeze(-1), f"initial state D[factor={f}]", axis=0)
        D = self._register_concentrations("D", initial_concentration, D, 0, dtype) or D
        if preferences is None:
            preferences = [None] * num_modalities
        if isinstance(preferences, torch.Tensor) or len(preferences) != num_modalities:
            raise ValueError(f"preferences: expected a list of {num_modalities} vectors (None = no preference)")
        C = []
        for g, c in enumerate(preferences):
            if c is None:
                C.append(None)
                continue
            c = as_tensor(c, f"preferences[{g}]", dtype)
            check_shape(c, (self.outcome_sizes[g],), f"preferences[{g}]")
            C.append(c)

        if plans is None:
            plans = enumerate_plans(self.num_controls, policy_len)
        plans = torch.as_tensor(plans, dtype=torch.long)
        if plans.ndim != 3 or plans.shape[2] != num_factors or plans.shape[0] < 1 or plans.shape[1] < 1:
            raise ValueError(f"plans: expected shape (P, L, {num_factors}) with P, L >= 1, got {tuple(plans.shape)}")
        for f in range(num_factors):
            column = plans[:, :, f]
            if column.min() < 0 or column.max() >= self.num_controls[f]:
                raise ValueError(f"plans: controls of factor {f} must lie in [0, {self.num_controls[f]})")
        num_plans = plans.shape[0]
        if habits is None:
            E = torch.full((num_plans,), 1.0 / num_plans, dtype=dtype)
        else:
            E = as_tensor(habits, "habits", dtype)
            check_shape(E, (num_plans,), "habits")
            check_columns_stochastic(E.unsqueeze(-1), "habit E", axis=0)
        for name, value in (("policy_precision", policy_precision), ("action_precision", action_precision)):
            number = not isinstance(value, bool) and isinstance(value, int | float)
            if not (number and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a finite number > 0, got {value!r}")

        M, R, N = max(self.state_sizes), max(self.outcome_sizes), max(self.num_controls)
        state_mask = torch.zeros(num_factors, M, dtype=torch.bool)
        for f, m in enumerate(self.state_sizes):
            state_mask[f, :m] = True
        outcome_mask = torch.zeros(num_modalities, R, dtype=torch.bool)
        for g, r in enumerate(self.outcome_sizes):
            outcome_mask[g, :r] = True
        D_pad = torch.zeros(num_factors, M, dtype=dtype)
        for f, d in enumerate(D):
            D_pad[f, : d.shape[0]] = d
        self.register_buffer("state_mask", state_mask)
        self.register_buffer("outcome_mask", outcome_mask)
        C_pad = torch.zeros(num_modalities, R, dtype=dtype)
        for g, c in enumerate(C):
            if c is not None:
                C_pad[g, : c.shape[0]] = c
        given = torch.tensor([c is not None for c in C])
        log_c = self.read_preferences(C_pad, "preferences").masked_fill(~given[:, None], 0.0)

        def parameter(value: torch.Tensor, name: str) -> nn.Parameter:
            return nn.Parameter(value, requires_grad=name in learn)

        modality_factors = [deps[0] for deps in A_deps]
        self.register_buffer("modality_factor", torch.tensor(modality_factors, dtype=torch.long))
        self.register_buffer("plans", plans)
        if self.independent:
            A_pad = torch.zeros(num_modalities, R, M, dtype=dtype)
            for g, a in enumerate(A):
                A_pad[g, : a.shape[0], : a.shape[1]] = a
            B_pad = torch.zeros(num_factors, N, M, M, dtype=dtype)
            for f, b in enumerate(B):
                B_pad[f, : b.shape[0], : b.shape[1], : b.shape[2]] = b
            self.register_buffer(
                "modality_to_factor", nn.functional.one_hot(self.modality_factor, num_factors).to(dtype)
            )
            sequences, plan_index = factor_sequences(plans)
            self.register_buffer("sequences", sequences)
            self.register_buffer("plan_index", plan_index)
            self._prefix_names = []
            for tau, level in enumerate(sequence_prefixes(sequences), start=1):
                names = tuple(f"_prefix_{part}_{tau}" for part in ("parent", "control", "index"))
                for name, value in zip(names, level, strict=True):
                    self.register_buffer(name, value)
                self._prefix_names.append(names)
            # incidence matrices turn "sum over factors of the sequence each plan uses" into one matrix product
            num_sequences = sequences.shape[1]
            factor_incidence = torch.zeros(num_factors, num_sequences, num_plans, dtype=dtype)
            factor_incidence[torch.arange(num_factors)[None, :], plan_index, torch.arange(num_plans)[:, None]] = 1.0
            self.register_buffer("factor_incidence", factor_incidence.reshape(num_factors * num_sequences, num_plans))
            self.register_buffer(
                "modality_incidence",
                factor_incidence[self.modality_factor].reshape(num_modalities * num_sequences, num_plans),
            )
            self.likelihood_logits = parameter(_log_probabilities(A_pad), "A")
            self.transition_logits = parameter(_log_probabilities(B_pad), "B")
        else:
            self.likelihood_logits_list = nn.ParameterList([parameter(_log_probabilities(a), "A") for a in A])
            self.transition_logits_list = nn.ParameterList([parameter(_log_probabilities(b), "B") for b in B])
        self.log_preference = parameter(log_c, "C")
        self.initial_state_logits = parameter(_log_probabilities(D_pad), "D")
        self.log_habits = parameter(torch.log(E), "E")
        self.register_buffer("log_policy_precision", torch.tensor(float(policy_precision), dtype=dtype).log())
        self.register_buffer("log_action_precision", torch.tensor(float(action_precision), dtype=dtype).log())
        first_controls = nn.functional.one_hot(plans[:, 0, :], N).to(dtype)  # (P, F, N)
        self.register_buffer("first_controls", first_controls)
        self._setup_dense()

    def _setup_dense(self) -> None:
        """Decide whether :meth:`lean_step` rolls the plans out densely over the joint state (``_lean_dense``) and
        store its prefix tree (:func:`~aiflow.discrete.planning.joint_prefix_tree`) as buffers (not persistent:
        derived from the plans, so state dicts stay as they were)."""
        self._dense = self._composed = False
        self._dense_select: list[str | None] = []
        own = all(d == [f] for f, d in enumerate(self.transition_dependencies))
        if not own or (self.independent and self.num_factors > 1):
            return  # coupled transitions; independent factors are cheaper factor by factor
        S, N = math.prod(self.state_sizes), math.prod(self.num_controls)
        K = sum(self.outcome_sizes) * (2 if self.novelty else 1) + 1
        if S > self.joint_limit or S * N * (S + K) > DENSE_TABLE_LIMIT:
            return
        select, leaf = joint_prefix_tree(self.plans, self.num_controls)
        widths = [1] + [int(s.shape[0]) for s in select]
        if sum(w * N for w in widths[:-1]) > DENSE_EXPANSION_LIMIT * sum(widths[1:]):
            return
        self._dense = True
        for tau, (level, width) in enumerate(zip(select, widths[:-1], strict=True), start=1):
            if level.shape[0] == width * N:  # increasing and complete: every child is a prefix, in order
                self._dense_select.append(None)
            else:
                self.register_buffer(f"_dense_select_{tau}", level, persistent=False)
                self._dense_select.append(f"_dense_select_{tau}")
        self.register_buffer("_dense_leaf", leaf, persistent=False)
        # (S, G S + F M): picks, for joint state s, ln(A_g^T o_g)(s) of every modality and ln prior_f(s_f)
        states = torch.stack(torch.unravel_index(torch.arange(S), tuple(self.state_sizes)), -1)  # (S, F)
        M, G = self.state_mask.shape[1], self.num_modalities
        gather = torch.zeros(S, G * S + self.num_factors * M, dtype=self._dtype)
        for g in range(G):
            gather[torch.arange(S), g * S + torch.arange(S)] = 1.0
        for f in range(self.num_factors):
            gather[torch.arange(S), G * S + f * M + states[:, f]] = 1.0
        self.register_buffer("_dense_gather", gather, persistent=False)
        first = joint_controls(self.plans, self.num_controls)[:, 0]  # (P,) each plan's first joint control
        self.register_buffer("_dense_first", first, persistent=False)
        length = self.plans.shape[1]
        reversal = torch.arange(N**length).reshape([N] * length).permute(*reversed(range(length))).reshape(-1)
        # the enumerated plans in lexicographic order: the leaves are the plans with their controls' order reversed
        self._dense_reversed = all(name is None for name in self._dense_select) and torch.equal(leaf, reversal)
        if not self.novelty:
            self._composed_tree = (select, leaf)
            self._composed = self._setup_composed(gate=True)

    def _table_logits(self) -> torch.Tensor:
        """The parameters the tables of :meth:`_setup_composed` are computed from (the logits of ``A`` and ``B``,
        ``ln C``, the logits of ``E``), flattened into one vector."""
        if self.independent:
            sources = (self.likelihood_logits, self.transition_logits)
        else:
            sources = (*self.likelihood_logits_list, *self.transition_logits_list)
        return torch.cat([p.reshape(-1) for p in (*sources, self.log_preference, self.log_habits)])

    @torch.no_grad()
    def _setup_composed(self, gate: bool = False) -> bool:
        """Group the plans' predictions by what they equal and tabulate them, for :meth:`_lean_composed`; returns
        whether to use it.

        Every prefix w of the plans (depth tau, controls ``c_1 .. c_tau``) predicts ``s_w = M_w X_0`` from the
        product of posterior marginals ``X_0``, with the composed transition ``M_w = T_{c_tau} .. T_{c_1}``
        ``(S, S)``, and outcomes ``o_w = A M_w X_0`` (``A`` ``(O, S)``, all modalities). The expected free energy of
        a plan is ``G(pi) = sum_{w in pi} [sum_k o_wk ln o_wk + h^T M_w X_0]`` (``_lean_dense``, with
        ``h = sum_g H[A_g] - A^T ln C``): so prefixes with equal ``M_w`` share everything (e.g. absorbing states,
        or moves that forget where they came from), and outcome rows ``(A M_w)_k`` equal over prefixes and outcomes
        share ``o ln o``; rows whose entries are all below :data:`NEGLIGIBLE` add nothing. With the ``U`` distinct
        rows ``Z`` ``(U, S)``, the count ``Count[pi, u]`` of the (prefix, outcome) pairs of plan pi whose row is
        ``Z_u``, and the linear part ``H[pi] = sum_{w in pi} h^T M_w`` ``(P, S)``,
        ``G = Count (Z X_0 ∘ ln Z X_0) + H X_0`` exactly (to float32 rounding): one log per distinct row and agent
        instead of one per prefix, outcome and agent.

        The tables (``Z``, ``H``, the transitions ``T`` ``(N S, S)`` of the first controls stacked below them, the
        block-diagonal likelihood of state inference and ``ln E``) do not depend on the agents and are computed
        here, in float64, and stored as buffers (not persistent) with a copy of the parameters they come from;
        which rows and transitions are equal depends on the values of ``A`` and ``B``, so the lean step compares
        the parameters with that copy and calls this again when they differ (:meth:`_lean_checked`). Returns
        False (nothing stored) when the plans' tables would exceed :data:`DENSE_TABLE_LIMIT` entries or, with
        ``gate``, when the per-agent work is not under half of the tree's (:meth:`_lean_dense`).
        """
        select, leaf = self._composed_tree
        T = self._joint_transition().double()
        N, S = T.shape[:2]
        device = T.device
        widths = [1] + [int(level.shape[0]) for level in select]
        if gate and sum(widths[1:]) * S * S > DENSE_TABLE_LIMIT:
            return False
        M = torch.eye(S, dtype=T.dtype, device=device).unsqueeze(0)
        states, parents = [], []
        for tau, level in enumerate(select):
            level = level.to(device)
            parent = level % widths[tau]
            M = T[level // widths[tau]] @ M[parent]  # (W_tau, S, S) every prefix's M_w
            states.append(M)
            parents.append(parent)
        offsets = [sum(widths[1:tau + 1]) for tau in range(len(select))]
        composed = torch.cat(states)  # (W, S, S) over all depths
        count = composed.shape[0]
        cleaned = composed.masked_fill(composed < NEGLIGIBLE, 0.0).reshape(count, -1)
        _, same_state = torch.unique(cleaned, dim=0, return_inverse=True)  # (W,) the distinct M of each prefix
        D, P = int(same_state.max()) + 1, self.num_plans
        if P * D > DENSE_TABLE_LIMIT:  # the plans' incidence table would be too large
            return False
        position = torch.arange(count, device=device)
        first = torch.full((D,), count, device=device).scatter_reduce(0, same_state, position, "amin")  # (D,)
        M = composed[first]  # (D, S, S)
        A_pad, entropy, _ = self._joint_tables()  # (G, R, S) padded
        A = torch.cat([A_pad[g, :r] for g, r in enumerate(self.outcome_sizes)]).double()  # (O, S)
        O = A.shape[0]
        rows = (A @ M).reshape(D * O, S)  # (D O, S): row (d, k) = (A M_d)_k
        live = torch.nonzero(rows.amax(-1) >= NEGLIGIBLE).flatten()
        _, same_row = torch.unique(rows[live].masked_fill(rows[live] < NEGLIGIBLE, 0.0), dim=0, return_inverse=True)
        U = int(same_row.max()) + 1
        if P * U > DENSE_TABLE_LIMIT:
            return False
        first_row = torch.full((U,), D * O, device=device).scatter_reduce(0, same_row, live, "amin")  # (U,)
        row_count = torch.zeros(D, U, dtype=T.dtype, device=device)  # rows of A M_d equal to Z_u
        row_count.index_put_((live // O, same_row), torch.ones_like(live, dtype=T.dtype), accumulate=True)
        # each plan's prefix at every depth, from its leaf upwards, and its distinct transition
        prefix = [leaf.to(device)]
        for tau in range(len(select) - 1, 0, -1):
            prefix.insert(0, parents[tau][prefix[0]])
        plan_state = torch.stack([same_state[offsets[tau] + p] for tau, p in enumerate(prefix)], 1)  # (P, L)
        incidence = torch.zeros(self.num_plans, D, dtype=T.dtype, device=device)  # prefixes of plan pi with M_d
        incidence.scatter_add_(1, plan_state, torch.ones_like(plan_state, dtype=T.dtype))
        if gate:
            K, tree = O + 1, 0
            for tau in range(len(select)):
                tree += N * widths[tau] * ((K + (S if tau < len(select) - 1 else 0)) * S + 4 * O)
            if (U + P + N * S) * S + P * U + 4 * U > tree / 2:
                return False
        log_c = torch.cat([self.log_preference[g, :r] for g, r in enumerate(self.outcome_sizes)]).double()
        h = entropy.double() - log_c @ A  # (S,)
        table = torch.cat([rows[first_row], incidence @ (h @ M), T.reshape(N * S, S)])  # (U + P + N S, S)
        dtype = self._dtype
        self.register_buffer("_composed_table", table.to(dtype), persistent=False)
        self.register_buffer("_composed_count", (incidence @ row_count).to(dtype), persistent=False)  # (P, U)
        self.register_buffer("_composed_block", _block_likelihood(A_pad), persistent=False)
        log_habits = torch.log_softmax(self.log_habits, -1).unsqueeze(-1)  # (P, 1)
        self.register_buffer("_composed_log_habits", log_habits, persistent=False)
        self.register_buffer("_composed_tables", self._table_logits().detach().clone(), persistent=False)
        return True

    def _lean_checked(self, step, observation: torch.Tensor, prior: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``step(observation, prior)`` (:meth:`_lean_forward`, compiled or not) without its last output, the flag
        of the composed step saying that the parameters (``A``, ``B``, ``C``, ``E``) changed since
        :meth:`_setup_composed` tabulated them: then the tables are made again (or, if the grouping no longer
        pays, the dense rollout is used from then on) and the step run again."""
        *out, stale = step(observation, prior)
        if stale is not None and bool(stale):
            self._composed = self._setup_composed(gate=True)  # the tree again if grouping no longer pays
            *out, _ = step(observation, prior)
        return tuple(out)

    # ------------------------------------------------------------------ normalised parameters
    @property
    def num_factors(self) -> int:
        return len(self.state_sizes)

    @property
    def num_modalities(self) -> int:
        return len(self.outcome_sizes)

    @property
    def num_plans(self) -> int:
        return self.plans.shape[0]

    def _register_concentrations(self, key: str, values, tables: list, axis: int, dtype) -> list | None:
        """Store Dirichlet parameters shaped like ``tables`` as buffers; return their expected values."""
        if values is None:
            return None
        name = {"A": "likelihood_concentration", "B": "transition_concentration", "D": "initial_concentration"}[key]
        if isinstance(values, torch.Tensor) or len(values) != len(tables):
            raise ValueError(f"{name}: expected a list of {len(tables)} tensors shaped like the tables they govern")
        expected, names = [], []
        for i, (value, table) in enumerate(zip(values, tables, strict=True)):
            value = as_tensor(value, f"{name}[{i}]", dtype)
            check_shape(value, tuple(table.shape), f"{name}[{i}]")
            check_finite_nonnegative(value, f"{name}[{i}]")
            if (value.sum(dim=axis) <= 0).any():
                raise ValueError(f"{name}[{i}]: every column needs a positive total concentration")
            self.register_buffer(f"{name}_{i}", value.clone())
            names.append(f"{name}_{i}")
            expected.append(value / value.sum(dim=axis, keepdim=True))
        self.concentration_names[key] = names
        return expected

    def concentration(self, key: str) -> list[torch.Tensor]:
        """The Dirichlet parameters of ``"A"``, ``"B"`` or ``"D"`` (a list, one per modality / factor)."""
        if key not in self.concentration_names:
            raise ValueError(f"concentration: no Dirichlet parameters for {key!r}; give them to the constructor")
        return [getattr(self, name) for name in self.concentration_names[key]]

    @torch.no_grad()
    def update_dirichlet(
        self,
        observation: torch.Tensor,
        posterior: torch.Tensor,
        previous_posterior: torch.Tensor | None = None,
        action: torch.Tensor | None = None,
        learning_rate: float = 1.0,
        initial: bool = False,
    ) -> None:
        """Accumulate the counts of one step of B agents and refresh the tables from them.

        ``a_g <- a_g + eta sum_b o_g ⊗ q(s_deps(g))``; with ``previous_posterior`` and ``action``
        ``b_f[u] <- b_f[u] + eta sum_b q(s_f') ⊗ q(s_deps(f))``; with ``initial`` ``d_f <- d_f + eta sum_b q(s_f)``
        (:mod:`aiflow.discrete.dirichlet`). Shapes: observation ``(B, G, R)``, posteriors ``(B, F, M)``,
        action ``(B, F)``.
        """
        observation = self.check_observation(observation)
        posterior = self.check_belief(posterior, "posterior", observation.shape[0])
        marginals = self._factor_marginals(posterior)
        if "A" in self.concentration_names:
            for g, name in enumerate(self.concentration_names["A"]):
                deps = self.likelihood_dependencies[g]
                o = observation[:, g, : self.outcome_sizes[g]]
                value = update_likelihood_concentration(getattr(self, name), o, [marginals[d] for d in deps],
                                                        learning_rate)
                setattr(self, name, value)
                self._write_table("A", g, value / value.sum(0, keepdim=True))
        if "B" in self.concentration_names and previous_posterior is not None and action is not None:
            previous = self._factor_marginals(self.check_belief(previous_posterior, "previous_posterior",
                                                                observation.shape[0]))
            action = torch.as_tensor(action, dtype=torch.long)
            for f, name in enumerate(self.concentration_names["B"]):
                deps = self.transition_dependencies[f]
                value = update_transition_concentration(getattr(self, name), action[:, f], marginals[f],
                                                        [previous[d] for d in deps], learning_rate)
                setattr(self, name, value)
                self._write_table("B", f, value / value.sum(1, keepdim=True))
        if "D" in self.concentration_names and initial:
            for f, name in enumerate(self.concentration_names["D"]):
                value = update_initial_concentration(getattr(self, name), marginals[f], learning_rate)
                setattr(self, name, value)
                self._write_table("D", f, value / value.sum())

    def _write_table(self, key: str, index: int, table: torch.Tensor) -> None:
        logits = _log_probabilities(table)
        if key == "D":
            self.initial_state_logits.data[index, : table.shape[0]] = logits
        elif key == "A" and self.independent:
            self.likelihood_logits.data[index, : table.shape[0], : table.shape[1]] = logits
        elif key == "B" and self.independent:
            self.transition_logits.data[index, : table.shape[0], : table.shape[1], : table.shape[2]] = logits
        elif key == "A":
            self.likelihood_logits_list[index].data.copy_(logits)
        else:
            self.transition_logits_list[index].data.copy_(logits)

    def likelihood_novelty(self) -> list[torch.Tensor] | None:
        """``W_g = (1/a_g - 1/a_g,0) / 2`` per modality (``None`` without novelty)."""
        if not self.novelty:
            return None
        return [novelty_weights(a, axis=0) for a in self.concentration("A")]

    def _require_independent(self, name: str) -> None:
        if not self.independent:
            raise ValueError(f"{name}: only defined for independent factors; use factor_likelihood / factor_transition")

    @property
    def likelihood(self) -> torch.Tensor:
        """``A`` ``(G, R, M)`` (padded, independent factors), columns categorical over the real outcomes."""
        self._require_independent("likelihood")
        columns = self.state_mask[self.modality_factor].unsqueeze(1)
        return masked_softmax(self.likelihood_logits, self.outcome_mask.unsqueeze(-1), dim=1) * columns

    @property
    def transition(self) -> torch.Tensor:
        """``B`` ``(F, N, M, M)`` (padded, independent factors), ``B[f, a, s', s]``, columns categorical."""
        self._require_independent("transition")
        rows = self.state_mask[:, None, :, None]
        return masked_softmax(self.transition_logits, rows, dim=2) * self.state_mask[:, None, None, :]

    @property
    def initial_state(self) -> torch.Tensor:
        """``D`` ``(F, M)`` (padded)."""
        return masked_softmax(self.initial_state_logits, self.state_mask, dim=-1)

    def factor_likelihood(self, g: int) -> torch.Tensor:
        """Unpadded ``A_g`` ``(r_g, *m_deps(g))``."""
        if not self.independent:
            return torch.softmax(self.likelihood_logits_list[g], dim=0)
        return self.likelihood[g, : self.outcome_sizes[g], : self.state_sizes[self.likelihood_dependencies[g][0]]]

    def factor_transition(self, f: int) -> torch.Tensor:
        """Unpadded ``B_f`` ``(n_f, m_f, *m_deps(f))``."""
        if not self.independent:
            return torch.softmax(self.transition_logits_list[f], dim=1)
        m = self.state_sizes[f]
        return self.transition[f, : self.num_controls[f], :m, :m]

    # ------------------------------------------------------------------ inputs
    def check_observation(self, observation: torch.Tensor) -> torch.Tensor:
        """Validate and batch an observation ``(G, R)`` or ``(B, G, R)`` (padded; all zeros = missing)."""
        observation = as_tensor(observation, "observation", self._dtype)
        if observation.ndim == 2:
            observation = observation.unsqueeze(0)
        expected = (self.num_modalities, self.outcome_mask.shape[1])
        if observation.ndim != 3 or tuple(observation.shape[1:]) != expected:
            raise ValueError(
                f"observation: expected shape (B, {expected[0]}, {expected[1]}), got {tuple(observation.shape)}"
            )
        if not bool(torch.isfinite(observation).all()):
            batch, g = (int(i) for i in torch.nonzero(~torch.isfinite(observation))[0][:2])
            raise ValueError(
                f"observation: NaN or inf in modality {g} of agent {batch}; use an all-zero vector for missing"
            )
        if (observation < 0).any():
            raise ValueError("observation: negative entries; expected one-hot vectors (all zeros = missing)")
        return observation

    def check_belief(self, belief, name: str = "belief", batch: int | None = None) -> torch.Tensor:
        """A factorised belief as ``(B, F, M)`` (padded), from ``(B, F, M)``, ``(F, M)`` or a list of F vectors
        ``(m_f,)`` / ``(B, m_f)``; ``batch`` broadcasts an unbatched belief."""
        M = self.state_mask.shape[1]
        if isinstance(belief, (list, tuple)):
            if len(belief) != self.num_factors:
                raise ValueError(f"{name}: expected {self.num_factors} factor vectors, got {len(belief)}")
            parts = []
            for f, vector in enumerate(belief):
                vector = as_tensor(vector, f"{name}[{f}]", self._dtype)
                if vector.shape[-1:] != (self.state_sizes[f],) or vector.ndim > 2:
                    raise ValueError(f"{name}[{f}]: expected shape ({self.state_sizes[f]},) or (B, "
                                     f"{self.state_sizes[f]}), got {tuple(vector.shape)}")
                parts.append(nn.functional.pad(vector, (0, M - self.state_sizes[f])))
            batch_size = max(p.shape[0] if p.ndim == 2 else 1 for p in parts)
            belief = torch.stack([p.expand(batch_size, M) for p in parts], dim=1)
        else:
            belief = as_tensor(belief, name, self._dtype)
        if belief.ndim == 2:
            belief = belief.unsqueeze(0)
        expected = (self.num_factors, M)
        if belief.ndim != 3 or tuple(belief.shape[1:]) != expected:
            raise ValueError(f"{name}: expected shape (B, {expected[0]}, {expected[1]}), got {tuple(belief.shape)}")
        if batch is not None:
            if belief.shape[0] not in (1, batch):
                raise ValueError(f"{name}: expected a batch of {batch} (or 1), got {belief.shape[0]}")
            belief = belief.expand(batch, -1, -1)
        check_finite_nonnegative(belief, name)
        return belief

    def observation_from_indices(self, indices: torch.Tensor) -> torch.Tensor:
        """One-hot observations ``(B, G, R)`` from outcome indices ``(B, G)`` (``-1`` = missing)."""
        indices = torch.as_tensor(indices, dtype=torch.long)
        if indices.ndim == 1:
            indices = indices.unsqueeze(0)
        limits = torch.tensor(self.outcome_sizes)
        if indices.shape[-1] != self.num_modalities or ((indices < -1) | (indices >= limits)).any():
            raise ValueError(f"indices: expected (B, {self.num_modalities}) outcome indices in [-1, r_g)")
        one_hot = nn.functional.one_hot(indices.clamp_min(0), self.outcome_mask.shape[1])
        return (one_hot * (indices >= 0).unsqueeze(-1)).to(self._dtype)

    def read_preferences(self, preferences: torch.Tensor, name: str = "preferences") -> torch.Tensor:
        """``ln C`` ``(..., G, R)`` from preferences ``(..., G, R)`` (padded) in this model's ``preference_mode``.

        ``"probability"``: ``ln(C + e^-16)`` of non-negative raw preferences (the research); ``"log"``:
        ``log_softmax(C)`` over each modality's real outcomes (pymdp's log-preferences, shifted by a constant).
        Padded outcomes get 0 (they have probability 0).
        """
        preferences = as_tensor(preferences, name, self._dtype)
        if tuple(preferences.shape[-2:]) != tuple(self.outcome_mask.shape):
            raise ValueError(
                f"{name}: expected shape (..., {self.num_modalities}, {self.outcome_mask.shape[1]}), "
                f"got {tuple(preferences.shape)}"
            )
        if not torch.isfinite(preferences).all():
            raise ValueError(f"{name}: expected finite values")
        if self.preference_mode == "probability":
            if (preferences < 0).any():
                g = int(torch.nonzero(preferences < 0)[0][-2])
                raise ValueError(
                    f"preference C[modality={g}]: negative value, but preference_mode='probability' expects "
                    f"non-negative raw preferences; for pymdp-style log-preferences use preference_mode='log'"
                )
            return log_stable(preferences).masked_fill(~self.outcome_mask, 0.0)
        logits = preferences.masked_fill(~self.outcome_mask, float("-inf"))
        return torch.log_softmax(logits, dim=-1).masked_fill(~self.outcome_mask, 0.0)

    def log_preference_of(self, preferences: torch.Tensor | None) -> torch.Tensor:
        """``ln C`` ``(G, R)`` or ``(B, G, R)``: the stored one, or ``preferences`` read in ``preference_mode``."""
        if preferences is None:
            return self.log_preference
        return self.read_preferences(preferences)

    # ------------------------------------------------------------------ inference
    def state_log_likelihood(self, observation: torch.Tensor) -> torch.Tensor:
        """``sum_{g: f(g) = f} ln(A_g^T o_g)`` per factor: ``(B, G, R)`` -> ``(B, F, M)`` (independent factors)."""
        per_modality = log_likelihood(self.likelihood, observation)  # (B, G, M)
        return torch.einsum("bgm,gf->bfm", per_modality, self.modality_to_factor)

    def _factor_marginals(self, belief: torch.Tensor) -> list[torch.Tensor]:
        return [belief[:, f, :m] for f, m in enumerate(self.state_sizes)]

    def _pad_marginals(self, marginals: Sequence[torch.Tensor]) -> torch.Tensor:
        M = self.state_mask.shape[1]
        return torch.stack([nn.functional.pad(q, (0, M - q.shape[-1])) for q in marginals], dim=-2)

    def _joint_posterior(self, observation: torch.Tensor, prior: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior marginals ``(B, F, M)`` and free energy ``(B,)`` with dependency lists.

        Exact: ``q(s) ∝ prod_f prior_f(s_f) prod_g A_g(o_g | s_deps(g))`` over the joint (while
        ``prod m_f <= joint_limit``), marginalised, ``F = -ln p(o)``. Otherwise the mean-field fixed point
        ``ln q_f = ln prior_f + sum_{g: f in deps(g)} E_{q_-f}[ln A_g(o_g | s_deps)]`` (16 sweeps) and its free
        energy ``sum_f q_f ln(q_f / prior_f) - sum_g E_q[ln A_g(o_g | s)]``.
        """
        batch, F = observation.shape[0], self.num_factors
        log_prior = [log_stable(q) for q in self._factor_marginals(prior)]
        # ln A_g(o_g | s_deps) for each agent, the modality's factors in their listed order: (B, *m_deps)
        log_evidence = []
        for g, deps in enumerate(self.likelihood_dependencies):
            A = self.factor_likelihood(g)
            o = observation[:, g, : self.outcome_sizes[g]]
            log_evidence.append(log_stable(torch.einsum(A, [0, *range(2, 2 + len(deps))], o, [1, 0],
                                                        [1, *range(2, 2 + len(deps))])))
        if math.prod(self.state_sizes) <= self.joint_limit:
            axes = list(range(1, F + 1))
            operands: list = []
            for f, lp in enumerate(log_prior):
                operands.append(lp.reshape(batch, *[self.state_sizes[f] if i == f else 1 for i in range(F)]))
            for g, deps in enumerate(self.likelihood_dependencies):
                order = sorted(range(len(deps)), key=lambda j: deps[j])
                term = log_evidence[g].permute(0, *[1 + j for j in order])
                shape = [self.state_sizes[i] if i in deps else 1 for i in range(F)]
                operands.append(term.reshape(batch, *shape))
            log_joint = sum(operands[1:], operands[0])
            log_joint = log_joint.expand(batch, *self.state_sizes)
            log_evidence_total = torch.logsumexp(log_joint.reshape(batch, -1), dim=-1)
            joint = (log_joint - log_evidence_total.reshape(batch, *[1] * F)).exp()
            marginals = [joint.sum(dim=[a for a in axes if a != f + 1]) for f in range(F)]
            return self._pad_marginals(marginals), -log_evidence_total
        marginals = [lp.softmax(-1) for lp in log_prior]
        for _ in range(16):
            for f in range(F):
                logits = log_prior[f].clone()
                for g, deps in enumerate(self.likelihood_dependencies):
                    if f not in deps:
                        continue
                    j = deps.index(f)
                    table = log_evidence[g].movedim(1 + j, -1)  # (B, *other deps, m_f)
                    others = [marginals[d] for d in deps if d != f]
                    logits = logits + expectation(table.movedim(-1, 1), others, num_kept=1)
                marginals[f] = logits.softmax(-1)
        energy = sum((q * (log_stable(q) - lp)).sum(-1) for q, lp in zip(marginals, log_prior, strict=True))
        for g, deps in enumerate(self.likelihood_dependencies):
            energy = energy - expectation(log_evidence[g], [marginals[d] for d in deps], num_kept=0)
        return self._pad_marginals(marginals), energy

    def infer_states(self, observation: torch.Tensor, prior) -> torch.Tensor:
        """Posterior of the current state ``q(s) = σ(ln prior + ln(A^T o))`` ``(B, F, M)``.

        With the plan's future unobserved this is the exact marginal of the whole window (see
        :func:`aiflow.discrete.inference.infer_states`), so it is shared by all plans. With dependency lists see
        ``_joint_posterior``.
        """
        observation = self.check_observation(observation)
        prior = self.check_belief(prior, "prior", observation.shape[0])
        if not self.independent:
            return self._joint_posterior(observation, prior)[0]
        logits = log_stable(prior) + self.state_log_likelihood(observation)
        return masked_softmax(logits, self.state_mask, dim=-1)

    def predict_next(self, belief: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``q(s_{t+1}) = B_{a} q(s_t)`` per factor (marginals of the dependencies): ``(B, F, M)``, ``(B, F)``."""
        if self.independent:
            factor = torch.arange(self.num_factors, device=action.device)
            return torch.einsum("bfij,bfj->bfi", self.transition[factor, action], belief)
        marginals = self._factor_marginals(belief)
        nxt = [expectation(self.factor_transition(f)[action[:, f]], [marginals[d] for d in deps], num_kept=1)
               for f, deps in enumerate(self.transition_dependencies)]
        return self._pad_marginals(nxt)

    def _prefix_levels(self, posterior: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Beliefs at every distinct sequence prefix (:func:`~aiflow.discrete.planning.sequence_prefixes`): per
        depth tau = 1 .. L, ``(s_tau (B, F, W_tau, M), index (F, U))``, ``s_tau[w] = B_{u_w} s_{tau-1}[parent_w]``
        (one batched product per depth over the prefixes, not over the U sequences)."""
        factor = torch.arange(self.num_factors, device=posterior.device)[:, None]
        level, levels = posterior.unsqueeze(2), []
        for parent_name, control_name, index_name in self._prefix_names:
            parent, control = getattr(self, parent_name), getattr(self, control_name)
            previous = level.gather(2, parent[None, :, :, None].expand(level.shape[0], -1, -1, level.shape[-1]))
            level = torch.einsum("fwij,bfwj->bfwi", self.transition[factor, control], previous)
            levels.append((level, getattr(self, index_name)))
        return levels

    @staticmethod
    def _gather_sequences(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """Per-prefix ``values`` ``(B, X, W, ...)`` gathered to per-sequence ``(B, X, U, ...)`` by ``index``
        ``(X, U)``."""
        index = index[None].expand(values.shape[0], -1, -1)
        if values.ndim == 4:
            index = index[..., None].expand(-1, -1, -1, values.shape[-1])
        return values.gather(2, index)

    def predict_sequences(self, posterior: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Beliefs along every factor's control sequence: ``s_{tau+1} = B_{u_tau} s_tau`` (independent factors).

        ``posterior`` ``(B, F, M)`` -> states ``(B, F, U, L + 1, M)`` (index 0 = now) and the transition matrices
        ``(F, U, L, M, M)`` used.
        """
        factor = torch.arange(self.num_factors, device=self.sequences.device)[:, None, None]
        matrices = self.transition[factor, self.sequences]  # (F, U, L, M, M)
        return self._sequence_states(posterior, self._prefix_levels(posterior)), matrices

    def _sequence_states(self, posterior: torch.Tensor, levels) -> torch.Tensor:
        now = posterior.unsqueeze(2).expand(-1, -1, self.sequences.shape[1], -1)
        return torch.stack([now] + [self._gather_sequences(level, index) for level, index in levels], dim=3)

    def _plan_expected_free_energy(
        self, belief: torch.Tensor, preferences: torch.Tensor | None, modalities: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Beliefs along every factor's sequence ``(B, F, U, L + 1, M)`` and ``G(pi)`` ``(B, P)`` from the current
        belief ``(B, F, M)``; the expected free energy is evaluated once per distinct prefix and summed along each
        sequence's path."""
        levels = self._prefix_levels(belief)
        log_c = self.log_preference_of(preferences)[..., None, :]  # (G | B G, 1, R)
        A = self.likelihood[:, None]  # (G, 1, R, M)
        novelty = self.likelihood_novelty()
        if novelty is not None:
            W = torch.zeros_like(self.likelihood)
            for g, w in enumerate(novelty):
                W[g, : w.shape[0], : w.shape[1]] = w
        G_sequence = 0.0
        for level, index in levels:
            modality_states = level[:, self.modality_factor]  # (B, G, W, M)
            G_step = expected_free_energy(A, modality_states, log_c)  # (B, G, W)
            if novelty is not None:  # G -= o^T W s, the expected information gain about A
                o = torch.einsum("grm,bgwm->bgwr", self.likelihood, modality_states)
                G_step = G_step - torch.einsum("bgwr,grm,bgwm->bgw", o, W, modality_states)
            G_sequence = G_sequence + self._gather_sequences(G_step, index[self.modality_factor])  # (B, G, U)
        if modalities is not None:
            G_sequence = G_sequence * modalities.to(G_sequence.dtype).expand(belief.shape[0], -1).unsqueeze(-1)
        G = G_sequence.reshape(belief.shape[0], -1) @ self.modality_incidence  # G(pi) = sum_g G_g(u_f(g)(pi))
        return self._sequence_states(belief, levels), G

    def _general_expected_free_energy(
        self, belief: torch.Tensor, preferences: torch.Tensor | None, modalities: torch.Tensor | None = None
    ) -> tuple[list[torch.Tensor], torch.Tensor]:
        log_c = self.log_preference_of(preferences)
        A = [self.factor_likelihood(g) for g in range(self.num_modalities)]
        B = [self.factor_transition(f) for f in range(self.num_factors)]
        marginals = self._factor_marginals(belief)
        states = predict_plan_states(marginals, B, self.plans, self.transition_dependencies)
        log_cs = [log_c[..., g, : r] for g, r in enumerate(self.outcome_sizes)]
        novelty = self.likelihood_novelty()
        if modalities is not None:
            keep = modalities.bool().expand(belief.shape[0], -1)
            if not bool((keep == keep[:1]).all()):
                raise ValueError("modalities: with dependency lists, expected the same modalities for every agent")
            chosen = [g for g in range(self.num_modalities) if keep[0, g]]
            A, log_cs = [A[g] for g in chosen], [log_cs[g] for g in chosen]
            deps = [self.likelihood_dependencies[g] for g in chosen]
            novelty = None if novelty is None else [novelty[g] for g in chosen]
        else:
            deps = self.likelihood_dependencies
        if not A:
            return states, belief.new_zeros(belief.shape[0], self.num_plans)
        _, G = infer_policies(marginals, A, B, log_cs, self.plans, deps, self.transition_dependencies,
                              plan_states=states, likelihood_novelty=novelty)
        return states, G

    def infer_policies(
        self,
        belief,
        preferences: torch.Tensor | None = None,
        plan_mask: torch.Tensor | None = None,
        modalities: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Plan posterior and expected free energy of every plan from a state belief (no new observation).

        ``q(pi) = softmax(ln E - gamma G(pi))``, ``G(pi) = sum_g sum_{tau >= 1} G_g(pi, tau)``; the same numbers as
        :func:`aiflow.discrete.policies.infer_policies` on the unpadded tensors (with independent factors computed
        once per distinct control sequence of each factor). ``F(pi)`` is omitted: with the future unobserved it is
        equal for all plans.

        Parameters
        ----------
        belief : ``(B, F, M)`` or ``(F, M)`` padded factor marginals ``q(s)`` (or a list of F vectors).
        preferences : ``C`` ``(G, R)`` or ``(B, G, R)`` overriding the stored one, read in ``preference_mode``.
        plan_mask : ``(B, P)`` or ``(P,)`` bool.
        modalities : ``(G,)`` or ``(B, G)`` bool, the modalities whose expected free energy counts (default all);
            e.g. a behaviour tree scores actions by the factors it states a preference for.

        Returns
        -------
        plan posterior ``(B, P)`` and expected free energy ``(B, P)``.
        """
        belief = self.check_belief(belief)
        if modalities is not None:
            modalities = torch.as_tensor(modalities, dtype=torch.bool)
            if modalities.shape[-1] != self.num_modalities:
                raise ValueError(
                    f"modalities: expected (..., {self.num_modalities}) bool, got {tuple(modalities.shape)}"
                )
        if self.independent:
            G = self._plan_expected_free_energy(belief, preferences, modalities)[1]
        else:
            G = self._general_expected_free_energy(belief, preferences, modalities)[1]
        if plan_mask is not None:
            plan_mask = self._check_plan_mask(plan_mask, belief.shape[0])
        q_pi = plan_posterior(G, torch.zeros_like(G), torch.log_softmax(self.log_habits, -1),
                              self.log_policy_precision.exp(), plan_mask)
        return q_pi, G

    def _check_plan_mask(self, plan_mask: torch.Tensor, batch: int) -> torch.Tensor:
        plan_mask = torch.as_tensor(plan_mask, dtype=torch.bool).expand(batch, self.num_plans)
        if not plan_mask.any(-1).all():
            raise ValueError("plan_mask: every agent needs at least one allowed plan")
        return plan_mask

    def evaluate_plans(
        self,
        observation: torch.Tensor,
        prior: torch.Tensor,
        preferences: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Posterior, per-plan ``F(pi)`` and ``G(pi)`` and the beliefs along the plans, for a batch of agents.

        Independent factors: ``F(pi) = sum_f F_f(u_f(pi))`` over the window [now, L future steps] (future
        observations missing), and ``sequence_states`` ``(B, F, U, L + 1, M)``. Dependency lists: ``F(pi)`` is the
        free energy of the current posterior (the same for every plan) and ``plan_states`` are F tensors
        ``(B, P, L, m_f)``. ``G(pi) = sum_g sum_{tau >= 1} G_g(pi, tau)`` (:func:`expected_free_energy`).
        """
        if not self.independent:
            posterior, energy = self._joint_posterior(observation, prior)
            states, G = self._general_expected_free_energy(posterior, preferences)
            return {"posterior": posterior, "plan_states": states, "expected_free_energy": G,
                    "free_energy": energy.unsqueeze(-1).expand_as(G)}
        ll_now = self.state_log_likelihood(observation)  # (B, F, M)
        log_prior = log_stable(prior)
        posterior = masked_softmax(log_prior + ll_now, self.state_mask, dim=-1)
        states, G = self._plan_expected_free_energy(posterior, preferences)  # (B, F, U, T, M), (B, P)
        batch, _, num_sequences, steps, _ = states.shape

        # Free energy of each factor's sequence, F = sum_tau s_tau^T [ln s_tau - ln(B s_{tau-1}) - ln(A^T o_tau)]
        # (:func:`free_energy`). Along a sequence s_tau = B_{u_tau} s_{tau-1} exactly (predict_sequences), so
        # the transition terms vanish and a missing future observation contributes -ln(e^-16) per modality:
        # F_f(u) = s_0^T [ln s_0 - ln D - ln A^T o_0] - ln(e^-16) n_f sum_{tau >= 1} 1^T s_tau, computed without
        # the O(U L M^2) plan-specific predictions (which dominated large state spaces).
        missing = log_stable(torch.zeros((), dtype=ll_now.dtype)) * self.modality_to_factor.sum(0)  # (F,)
        now = (posterior * (log_stable(posterior) - log_prior - ll_now)).sum(-1)  # (B, F)
        F_sequence = now.unsqueeze(-1) - states[:, :, :, 1:].sum(dim=(-2, -1)) * missing[:, None]  # (B, F, U)
        F = F_sequence.reshape(batch, -1) @ self.factor_incidence
        return {"posterior": posterior, "sequence_states": states, "expected_free_energy": G, "free_energy": F}

    def forward(
        self,
        observation: torch.Tensor,
        prior=None,
        preferences: torch.Tensor | None = None,
        plan_mask: torch.Tensor | None = None,
        action_mode: str = "max_plan",
        generator: torch.Generator | None = None,
    ) -> TensorDict:
        """One perception-action step for a batch of B agents.

        Parameters
        ----------
        observation : ``(B, G, R)`` one-hot per modality (all zeros = missing) or ``(G, R)``.
        prior : ``(B, F, M)`` belief about the current state before the observation (or ``(F, M)``, or a list of F
            vectors); default ``D``.
        preferences : ``C`` ``(G, R)`` or ``(B, G, R)`` overriding the stored one (e.g. set by a BT), read in the
            model's ``preference_mode``.
        plan_mask : ``(B, P)`` or ``(P,)`` bool; False removes a plan from the candidates.
        action_mode : see :func:`select_action` (``"max_plan"``, ``"sample"``, ``"marginal"``,
            ``"sample_marginal"``); the sampled modes use the model's ``action_precision``.

        Returns
        -------
        TensorDict (batch ``B``): ``posterior`` ``(B, F, M)``, ``free_energy`` and ``expected_free_energy`` and
        ``plan_posterior`` ``(B, P)``, ``average_states`` ``(B, F, L + 1, M)`` (Bayesian model average),
        ``action`` ``(B, F)`` (first control of the chosen plan), ``prior_next`` ``(B, F, M)`` = ``B_a q(s)``.
        """
        observation = self.check_observation(observation)
        batch = observation.shape[0]
        prior = self.initial_state.expand(batch, -1, -1) if prior is None else self.check_belief(prior, "prior", batch)
        out = self.evaluate_plans(observation, prior, preferences)
        if plan_mask is not None:
            plan_mask = self._check_plan_mask(plan_mask, batch)
        q_pi = plan_posterior(
            out["expected_free_energy"], out["free_energy"], torch.log_softmax(self.log_habits, -1),
            self.log_policy_precision.exp(), plan_mask,
        )
        if self.independent:
            marginals = (q_pi @ self.factor_incidence.T).reshape(batch, self.num_factors, -1)  # q_f(u)
            average = bayesian_model_average(marginals, out["sequence_states"])
        else:
            future = [torch.einsum("bp,bplm->blm", q_pi, s) for s in out["plan_states"]]
            average = torch.cat([out["posterior"].unsqueeze(2), self._pad_marginals(future).transpose(1, 2)], dim=2)
        action = select_action(q_pi, self.plans, action_mode, generator, self.log_action_precision.exp(),
                               self.first_controls)
        return TensorDict(
            {
                "posterior": out["posterior"],
                "free_energy": out["free_energy"],
                "expected_free_energy": out["expected_free_energy"],
                "plan_posterior": q_pi,
                "average_states": average,
                "action": action,
                "prior_next": self.predict_next(out["posterior"], action),
            },
            batch_size=[batch],
        )

    def _joint_tables(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Every modality over the joint state ``s = (s_1, .., s_F)`` (C order): ``A`` ``(G, R, S)`` (padded
        outcomes are 0), column entropies summed over modalities ``(S,)``, and novelty weights ``(G, R, S)``."""
        F = self.num_factors
        tables, weights = [], []
        novelty = self.likelihood_novelty()
        for g, deps in enumerate(self.likelihood_dependencies):
            order = sorted(range(len(deps)), key=lambda j: deps[j])
            shape = [self.state_sizes[f] if f in deps else 1 for f in range(F)]

            tables.append(self._to_joint(self.factor_likelihood(g), order, shape))
            if novelty is not None:
                weights.append(self._to_joint(novelty[g], order, shape))
        A = torch.stack(tables)
        entropy = -(A * log_stable(A)).sum(dim=(0, 1))
        W = torch.stack(weights) if weights else torch.zeros_like(A)
        return A, entropy, W

    def _to_joint(self, table: torch.Tensor, order: list[int], shape: list[int]) -> torch.Tensor:
        r = table.shape[0]
        table = table.permute(0, *[1 + j for j in order]).reshape(r, *shape).expand(r, *self.state_sizes)
        return nn.functional.pad(table.reshape(r, -1), (0, 0, 0, self.outcome_mask.shape[1] - r))

    def _lean_posterior(self, observation: torch.Tensor, prior: torch.Tensor
                        ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """The posterior ``(B, F, M)`` of :meth:`forward` and its unpadded factor marginals: independent factors
        ``q_f = softmax(ln prior_f + sum_{g: f(g) = f} ln(A_g^T o_g))``, dependency lists the marginals of the
        enumerated joint ``q(s) ∝ prod_f prior_f(s_f) prod_g A_g(o_g | s_deps(g))``."""
        if self.independent:
            posterior = masked_softmax(log_stable(prior) + self.state_log_likelihood(observation), self.state_mask,
                                       dim=-1)
            return posterior, self._factor_marginals(posterior)
        batch, F = observation.shape[0], self.num_factors
        A = self._joint_tables()[0]  # (G, R, S)
        log_prior = 0.0
        for f, m in enumerate(self.state_sizes):
            view = [batch] + [m if i == f else 1 for i in range(F)]
            log_prior = log_prior + log_stable(prior[:, f, :m]).reshape(view)
        log_prior = log_prior.expand(batch, *self.state_sizes).reshape(batch, -1)
        log_joint = log_prior + log_stable(torch.einsum("bgr,grs->bgs", observation, A)).sum(1)
        joint = torch.softmax(log_joint, dim=-1).reshape(batch, *self.state_sizes)
        marginals = [joint.sum(dim=[1 + i for i in range(F) if i != f]) for f in range(F)]
        return self._pad_marginals(marginals), marginals

    def _lean_joint(self, observation: torch.Tensor, prior: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The step of :meth:`forward` over the joint state space (dependency lists, self-dependent transitions):
        the posterior as in ``_joint_posterior``, plans rolled out from the product of its marginals through
        ``B_1[u_1] ⊗ .. ⊗ B_F[u_F]``, and G from all modalities at once; a few large operations."""
        batch, F = observation.shape[0], self.num_factors
        A, entropy, W = self._joint_tables()  # (G, R, S), (S,), (G, R, S)
        posterior, marginals = self._lean_posterior(observation, prior)
        # Along a plan the predicted state stays the product of its factor marginals (the transitions act factor by
        # factor), so each factor's marginal is rolled out alone, plan-major (P, B, m_f): one batched product per
        # factor and step, and only the outcome prediction forms the joint (P, B, S).
        log_c = self.log_preference  # (G, R)
        plans = self.plans.shape[0]
        rolled = [m.unsqueeze(0).expand(plans, batch, m.shape[-1]) for m in marginals]
        total = 0.0
        for tau in range(self.plans.shape[1]):
            for f in range(F):
                matrices = self.factor_transition(f)[self.plans[:, tau, f]]  # (P, m', m)
                rolled[f] = torch.bmm(rolled[f], matrices.transpose(1, 2))
            flat = rolled[0]
            for f in range(1, F):
                flat = (flat.unsqueeze(-1) * rolled[f].unsqueeze(-2)).reshape(plans, batch, -1)
            o = (flat.reshape(plans * batch, -1) @ A.reshape(-1, A.shape[-1]).T).reshape(plans, batch, *A.shape[:2])
            risk = (o * (log_stable(o) - log_c)).sum(dim=(-2, -1))
            value = risk + flat @ entropy
            if self.novelty:
                predicted = (flat.reshape(plans * batch, -1) @ W.reshape(-1, W.shape[-1]).T).reshape(o.shape)
                value = value - (o * predicted).sum(dim=(-2, -1))
            total = total + value.T  # (B, P)
        q_pi = plan_posterior(total, torch.zeros_like(total), torch.log_softmax(self.log_habits, -1),
                              self.log_policy_precision.exp())
        action = self.plans[q_pi.argmax(dim=-1), 0, :]
        return action, self.predict_next(posterior, action), posterior, q_pi

    def _joint_transition(self) -> torch.Tensor:
        """``T[c] = B_1[c_1] ⊗ .. ⊗ B_F[c_F]`` ``(N, S, S)`` over the joint controls ``c`` and states (C order;
        self-dependent transitions)."""
        T = self.factor_transition(0)
        for f in range(1, self.num_factors):
            b = self.factor_transition(f)
            n, m = b.shape[:2]
            T = (T[:, None, :, None, :, None] * b[None, :, None, :, None, :]).reshape(T.shape[0] * n, T.shape[1] * m,
                                                                                      T.shape[2] * m)
        return T

    def _dense_table(self, A: torch.Tensor, entropy: torch.Tensor, W: torch.Tensor) -> torch.Tensor:
        """The stacked table of the dense rollout, ``(N S + K N, S)`` (column: the parent state ``j``), from the joint
        tables ``A``, ``entropy``, ``W`` of ``_joint_tables``.

        Rows ``(s', c)``: ``T[c, s', j]`` (the child state under joint control c); then rows ``(k, c)`` of
        ``(R T[c])[k, j]`` for the K rows of ``R = [A; W; h^T]``: the outcomes of all modalities (``A`` ``(O, S)``,
        ``O = sum_g r_g``), with novelty its weights ``W`` ``(O, S)``, and ``h = sum_g H[A_g] - A^T ln C``, the part
        of the expected free energy linear in the state.
        """
        T = self._joint_transition()  # (N, S, S)
        N, S = T.shape[:2]
        A = torch.cat([A[g, :r] for g, r in enumerate(self.outcome_sizes)])  # (O, S)
        log_c = torch.cat([self.log_preference[g, :r] for g, r in enumerate(self.outcome_sizes)])  # (O,)
        rows = [A]
        if self.novelty:
            rows.append(torch.cat([W[g, :r] for g, r in enumerate(self.outcome_sizes)]))
        rows.append((entropy - log_c @ A).unsqueeze(0))
        predicted = torch.matmul(torch.cat(rows), T)  # (N, K, S)
        return torch.cat([T.transpose(0, 1).reshape(S * N, S), predicted.transpose(0, 1).reshape(-1, S)])

    def _lean_dense(self, observation: torch.Tensor, prior: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The step of :meth:`forward` rolled out densely over the joint state (one factor, or dependency lists with
        self-dependent transitions, and a small joint): one matrix product per plan depth for all prefixes.

        Agents are the last (fastest) axis throughout. The posterior over the joint state is
        ``q(s) = softmax_s(sum_f ln prior_f(s_f) + sum_g ln(A_g^T o_g)(s))`` (all modalities in one product with a
        block-diagonal ``A^T``), its marginals ``q_f`` are the posterior, and the rollout starts from their product
        ``X_0 = q_1 ⊗ .. ⊗ q_F`` ``(S, B)``. Depth tau expands each of the ``W`` prefixes of depth tau - 1 by every
        joint control c at once, ``[s_tau ; o_tau ; W s_tau ; h^T s_tau] = [T_c ; A T_c ; W T_c ; h^T T_c] X_{tau-1}``,
        one ``(N (S + K), S) @ (S, W B)`` product (``_dense_table``; the last depth skips the state rows), and each
        child's expected free energy is
        ``G_tau = o_tau^T ln o_tau + h^T s_tau [- o_tau^T W s_tau] = sum_g (o_g^T [ln o_g - ln C_g] + H[A_g]^T s_tau)``
        (risk and ambiguity of :func:`~aiflow.discrete.expected_free_energy.expected_free_energy`, and novelty),
        accumulated down the tree, ``G(child) = G(parent) + G_tau(child)``. The children that begin some plan are
        kept (:func:`~aiflow.discrete.planning.joint_prefix_tree`; all of them for the enumerated plans) and the
        whole plans give ``G(pi)``. ``q(pi) = softmax(ln E - gamma G(pi))``: the free energy of the current
        posterior is the same for every plan (the transitions keep ``1^T s_tau = 1``), so it is left out. The next
        prior ``B_a q`` is the marginals of the depth-1 child ``T_a X_0`` of the chosen control.
        """
        batch = observation.shape[0]
        A, entropy, W = self._joint_tables()  # (G, R, S) padded, (S,), (G, R, S)
        S = A.shape[2]
        posterior, _, X = self._dense_posterior(observation, prior, _block_likelihood(A))

        N, O = math.prod(self.num_controls), sum(self.outcome_sizes)
        table = self._dense_table(A, entropy, W)
        K = table.shape[0] // N - S
        G = X.new_zeros(1, batch)  # (W, B)
        depth = len(self._dense_select)
        for tau, name in enumerate(self._dense_select):
            last = tau == depth - 1 and depth > 1
            width = G.shape[0]
            Y = _product(table[S * N:] if last else table, X)  # ([N S +] K N, W B)
            out = Y[Y.shape[0] - K * N:].reshape(K, N * width, batch)
            o = out[:O]
            value = (o * log_stable(o)).sum(0) + out[-1]
            if self.novelty:
                value = value - (o * out[O:2 * O]).sum(0)
            G = (G.unsqueeze(0) + value.reshape(N, width, batch)).reshape(N * width, batch)
            if not last:
                X = Y[:S * N].reshape(S, N * width, batch)
                if tau == 0:
                    children = X  # (S, N, B): T_c X_0 for every joint control c
            if name is not None:
                select = getattr(self, name)
                G = G[select]
                if not last:
                    X = X[:, select]
            X = X.reshape(S, -1)
        log_habits = torch.log_softmax(self.log_habits, -1)
        if self._dense_reversed:  # the posterior over the leaves (agents last), then the plans' order
            reverse = [*reversed(range(depth))]
            log_habits = log_habits.reshape([N] * depth).permute(*reverse).reshape(-1, 1)
            q_pi = torch.softmax(log_habits - self.log_policy_precision.exp() * G, dim=0)  # plan_posterior, F = 0
            q_pi = q_pi.reshape([N] * depth + [batch]).permute(depth, *reverse).reshape(batch, -1)  # (B, P)
        else:
            G = G.T[:, self._dense_leaf]  # (B, P)
            q_pi = plan_posterior(G, torch.zeros_like(G), log_habits, self.log_policy_precision.exp())
        best = q_pi.argmax(dim=-1)
        control = self._dense_first[best]
        child = children.gather(1, control.reshape(1, 1, batch).expand(S, 1, batch)).reshape(S, batch)
        prior_next = self._pad_marginals([q.T for q in self._joint_marginals(child)])
        return self.plans[best, 0, :], prior_next, posterior, q_pi

    def _dense_posterior(self, observation: torch.Tensor, prior: torch.Tensor, block: torch.Tensor
                         ) -> tuple[torch.Tensor, list[torch.Tensor], torch.Tensor]:
        """The posterior of the dense lean steps: ``(B, F, M)``, its marginals ``q_f`` ``(m_f, B)`` and their product
        ``X_0 = q_1 ⊗ .. ⊗ q_F`` ``(S, B)`` (see :meth:`_lean_dense`), from the block-diagonal likelihood ``block``
        ``(G R, G S)`` (``A_g`` ``(R, S)`` over the joint state on the diagonal)."""
        batch = observation.shape[0]
        evidence = _product(observation.reshape(batch, -1), block)  # (B, G S): A_g^T o_g of every modality
        logs = torch.cat([log_stable(evidence), log_stable(prior.reshape(batch, -1))], dim=-1)
        # ln q(s) + const = sum_g ln(A_g^T o_g)(s) + sum_f ln prior_f(s_f): one product with a 0/1 matrix, agents last
        joint = torch.softmax(_product(self._dense_gather, logs.T), dim=0)  # (S, B)
        marginals = self._joint_marginals(joint)  # (m_f, B)
        posterior = self._pad_marginals([q.T for q in marginals])  # (B, F, M)
        X = marginals[0]
        for q in marginals[1:]:
            X = (X.unsqueeze(1) * q.unsqueeze(0)).reshape(-1, batch)  # (S, B)
        return posterior, marginals, X

    def _lean_composed(self, observation: torch.Tensor, prior: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The step of :meth:`_lean_dense` with the plans' predictions grouped by what they equal and tabulated
        (:meth:`_setup_composed`): all plans from one product with the root belief ``X_0`` ``(S, B)``.

        The posterior as in :meth:`_lean_dense` (:meth:`_dense_posterior`); then ``[y; g; x'] = [Z; H; T] X_0``
        (``U`` distinct outcome rows, the ``P`` plans' part of the expected free energy linear in ``X_0``, the ``N``
        depth-1 children), ``G = Count (y ∘ ln y) + g`` ``(P, B)``, ``q(pi) = softmax(ln E - gamma G)`` and the next
        prior, the marginals of the child ``x'`` of the chosen first control. Returns, after the four outputs of
        :meth:`lean_step`, whether the parameters changed since the tables were computed (:meth:`_lean_checked`).
        """
        batch = observation.shape[0]
        posterior, _, X = self._dense_posterior(observation, prior, self._composed_block)
        U, S = self._composed_count.shape[1], X.shape[0]
        P = self._composed_count.shape[0]
        Y = _product(self._composed_table, X)  # (U + P + N S, B)
        y = Y[:U]
        G = _product(self._composed_count, y * log_stable(y)) + Y[U:U + P]  # (P, B)
        logits = self._composed_log_habits - self.log_policy_precision.exp() * G  # (P, B)
        q_pi = torch.softmax(logits.T, dim=-1)  # (B, P), contiguous (cheaper than a softmax over P and a copy)
        best = q_pi.argmax(dim=-1)
        control = self._dense_first[best]
        children = Y[U + P:].reshape(-1, S, batch)  # (N, S, B)
        child = children.gather(0, control.reshape(1, 1, batch).expand(1, S, batch)).reshape(S, batch)
        prior_next = self._pad_marginals([q.T for q in self._joint_marginals(child)])
        stale = (self._table_logits() != self._composed_tables).any()  # the tables no longer hold
        return self.plans[best, 0, :], prior_next, posterior, q_pi, stale

    def _joint_marginals(self, joint: torch.Tensor) -> list[torch.Tensor]:
        """Factor marginals ``(m_f, B)`` of joint beliefs ``(S, B)`` (C order over the factors)."""
        if self.num_factors == 1:
            return [joint]
        joint = joint.reshape(*self.state_sizes, joint.shape[-1])
        return [joint.sum(dim=[i for i in range(self.num_factors) if i != f]) for f in range(self.num_factors)]

    def _lean_forward(self, observation: torch.Tensor, prior: torch.Tensor) -> tuple[torch.Tensor, ...]:
        if self._composed and not torch.is_grad_enabled():  # its tables are constants: no gradient to the parameters
            return self._lean_composed(observation, prior)
        if self._dense:
            return *self._lean_dense(observation, prior), None
        joint_ok = all(d == [f] for f, d in enumerate(self.transition_dependencies))
        if not self.independent and joint_ok and math.prod(self.state_sizes) <= self.joint_limit:
            return *self._lean_joint(observation, prior), None
        out = self.evaluate_plans(observation, prior)
        q_pi = plan_posterior(out["expected_free_energy"], out["free_energy"], torch.log_softmax(self.log_habits, -1),
                              self.log_policy_precision.exp())
        action = self.plans[q_pi.argmax(dim=-1), 0, :]
        return action, self.predict_next(out["posterior"], action), out["posterior"], q_pi, None

    def lean_step(self, compile: bool = True):
        """A fast perception-action step ``(observation, prior) -> (action, prior_next, posterior, plan_posterior)``.

        The same numbers as :meth:`forward` with ``action_mode="max_plan"`` and no plan mask, without input checks
        or the TensorDict, and (``compile=True``) fused by ``torch.compile`` (with inductor's C++ wrapper) into a
        few kernels: what one agent's step costs is then the work, not the count of small tensor operations. One
        factor, or dependency lists whose transitions depend on their own factor only, over a small joint state
        roll the plans out densely (all prefixes of one depth in one matrix product, ``_lean_dense``), or, where
        the plans' predictions repeat (absorbing states, moves that forget where they came from), from one product
        with tables of the distinct predictions computed ahead (``_setup_composed``, ``_lean_composed``; the step
        compares the parameters with the ones the tables came from and recomputes them when they changed; with
        gradients enabled the dense rollout runs instead, differentiable in the parameters); with
        independent factors it leaves out the free energy of the window, the same for every plan. Shapes as in
        :meth:`forward` (observation ``(B, G, R)``, prior ``(B, F, M)``, both already valid). The first call per
        batch size compiles (seconds); call under ``torch.inference_mode()`` or ``torch.no_grad()``.

        torch.compile keeps one compiled graph per model, batch size and kind of input tensor (inference or not)
        for the one code object of this method, and stops at ``torch._dynamo.config.recompile_limit`` (8) graphs
        in all; a process with several models (e.g. a benchmark over models and batch sizes) passes it quickly.
        The returned step raises that limit to :data:`LEAN_RECOMPILE_LIMIT` for its own calls only.

        Beliefs carried from step to step keep probabilities near ``e^-64`` whose products (e.g. of two factor
        marginals) are subnormal floats, which the CPU computes many times slower than normal ones. The compiled
        step flushes subnormal values to zero during its own call (``torch.set_flush_denormal``, restored
        afterwards; values below ``1.2e-38`` in float32), which leaves every result unchanged at any tolerance the
        tests use.
        """
        if not compile:

            def eager(observation: torch.Tensor, prior: torch.Tensor) -> tuple[torch.Tensor, ...]:
                return self._lean_checked(self._lean_forward, observation, prior)

            return eager
        # the C++ wrapper calls the kernels without the Python wrapper's per-buffer overhead (what a small batch pays)
        compiled = torch.compile(self._lean_forward, fullgraph=True, dynamic=False, options={"cpp_wrapper": True})

        def step(observation: torch.Tensor, prior: torch.Tensor) -> tuple[torch.Tensor, ...]:
            flushing = _SUBNORMAL * _ONE == 0.0  # this thread already flushes subnormal numbers
            if not flushing:
                torch.set_flush_denormal(True)
            config = torch._dynamo.config  # set and restored directly: config.patch costs ~0.1 ms a call
            limit = config.recompile_limit
            if limit < LEAN_RECOMPILE_LIMIT:
                config.recompile_limit = LEAN_RECOMPILE_LIMIT
            try:
                return self._lean_checked(compiled, observation, prior)
            finally:
                if limit < LEAN_RECOMPILE_LIMIT:
                    config.recompile_limit = limit
                if not flushing:
                    torch.set_flush_denormal(False)

        return step


class ActiveInferenceAgent(nn.Module):
    """B agents acting under one :class:`CategoricalModel`: the perception-action loop with its belief carried over.

    One step is three calls, as in pymdp (``infer_states``, ``infer_policies``, ``sample_action``):

    1. :meth:`infer_states` ``q(s_t) = softmax(ln prior_t + ln(A^T o_t))`` from the carried prior;
    2. :meth:`infer_policies` ``q(pi) = softmax(ln E - gamma G(pi))`` from that posterior;
    3. :meth:`sample_action` picks each agent's action and sets ``prior_{t+1} = B_{a_t} q(s_t)``.

    :meth:`step` does all three at once through :meth:`CategoricalModel.forward` (one batched call).
    """

    def __init__(self, model: CategoricalModel, batch_size: int = 1) -> None:
        super().__init__()
        if batch_size < 1:
            raise ValueError(f"batch_size: expected >= 1, got {batch_size}")
        self.model = model
        self.batch_size = batch_size
        self.register_buffer("prior", model.initial_state.detach().expand(batch_size, -1, -1).clone())
        self.posterior: torch.Tensor | None = None
        self.plan_probabilities: torch.Tensor | None = None

    def reset(self) -> None:
        """Set every agent's belief back to ``D``."""
        self.prior = self.model.initial_state.detach().expand(self.batch_size, -1, -1).clone()
        self.posterior = self.plan_probabilities = None

    def infer_states(self, observation: torch.Tensor) -> torch.Tensor:
        """Posterior ``q(s_t)`` ``(B, F, M)`` from observations ``(B, G, R)`` (all zeros = missing)."""
        observation = self.model.check_observation(observation)
        if observation.shape[0] != self.batch_size:
            raise ValueError(f"observation: expected a batch of {self.batch_size}, got {observation.shape[0]}")
        self.posterior = self.model.infer_states(observation, self.prior)
        return self.posterior

    def infer_policies(
        self, preferences: torch.Tensor | None = None, plan_mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Plan posterior ``(B, P)`` and expected free energy ``(B, P)`` from the last posterior."""
        if self.posterior is None:
            raise ValueError("infer_policies: call infer_states(observation) first")
        self.plan_probabilities, G = self.model.infer_policies(self.posterior, preferences, plan_mask)
        return self.plan_probabilities, G

    def sample_action(self, mode: str = "max_plan", generator: torch.Generator | None = None) -> torch.Tensor:
        """Action ``(B, F)`` (see :func:`select_action`); moves the carried prior to ``B_a q(s_t)``."""
        if self.plan_probabilities is None or self.posterior is None:
            raise ValueError("sample_action: call infer_states and infer_policies first")
        model = self.model
        action = select_action(self.plan_probabilities, model.plans, mode, generator,
                               model.log_action_precision.exp(), model.first_controls)
        self.prior = model.predict_next(self.posterior, action).detach()
        return action

    def step(self, observation: torch.Tensor, **kwargs) -> TensorDict:
        """Infer, plan and act for every agent; keyword arguments go to :meth:`CategoricalModel.forward`."""
        result = self.model(observation, self.prior, **kwargs)
        self.posterior, self.plan_probabilities = result["posterior"], result["plan_posterior"]
        self.prior = result["prior_next"].detach()
        return result
