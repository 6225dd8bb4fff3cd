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

The model is one class over five rooms: this module (the parameters, their checks, state inference and
``forward``), :mod:`aiflow.discrete.plan_tree` (the differentiable plan evaluation), :mod:`aiflow.discrete.tabulated`
(the step ``forward`` takes when no gradient is needed), :mod:`aiflow.discrete.lean` (the compiled lean steps: dense
and composed), :mod:`aiflow.discrete.learning` (Dirichlet learning);
:class:`ActiveInferenceAgent` lives in :mod:`aiflow.discrete.agent` and is re-exported here.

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

from aiflow._validation import floating_dtype, positive_int

from .inference import log_likelihood
from .lean import LeanSteps
from .learning import DirichletLearning
from .maths import log_stable, masked_softmax, probability_logits
from .plan_tree import PlanEvaluation
from .planning import (
    bayesian_model_average,
    enumerate_plans,
    factor_sequences,
    plan_posterior,
    select_action,
    sequence_prefixes,
)
from .policies import expectation
from .tabulated import TabulatedStep
from .validation import (
    LOG_PREFERENCE_LIMIT,
    STOCHASTIC_TOLERANCE,
    as_tensor,
    check_columns_stochastic,
    check_finite_nonnegative,
    check_shape,
    precision,
)

PARAMETERS = ("A", "B", "C", "D", "E")
PREFERENCE_MODES = ("probability", "log")
TRANSITION_LAYOUTS = ("control_first", "pymdp")

#: TensorDict's constructor without its checks of the entries' batch dimensions and devices (a third of its cost,
#: microseconds per step) where the library has it; the public constructor otherwise
_new_tensordict = getattr(TensorDict, "_new_unsafe", TensorDict)


def _stochastic_along(tensor: torch.Tensor, axis: int) -> bool:
    return bool(((tensor.sum(dim=axis) - 1.0).abs() <= STOCHASTIC_TOLERANCE).all()) and bool((tensor >= 0).all())


def _dependency_lists(value, count: int, num_factors: int, name: str) -> list[list[int]] | None:
    if value is None:
        return None
    if isinstance(value, torch.Tensor | str) or len(value) != count:
        raise ValueError(f"{name}: expected {count} lists of factor indices, got {value!r}")
    lists = []
    for i, deps in enumerate(value):
        try:
            if isinstance(deps, str):
                raise TypeError(deps)
            deps = [int(d) for d in deps]
        except (TypeError, ValueError) as error:
            raise ValueError(f"{name}[{i}]: expected a list of factor indices, got {deps!r}") from error
        if not deps or len(set(deps)) != len(deps) or any(not 0 <= d < num_factors for d in deps):
            raise ValueError(f"{name}[{i}]: expected distinct factor indices in [0, {num_factors}), got {deps}")
        lists.append(deps)
    return lists


class CategoricalModel(TabulatedStep, LeanSteps, PlanEvaluation, DirichletLearning, nn.Module):
    """POMDP generative model ``(A, B, C, D, E)`` with batched inference, expected free energy and plan selection.

    Its methods live in the rooms of its concepts: plan evaluation (``infer_policies``, ``evaluate_plans``,
    ``predict_next``) in :class:`~aiflow.discrete.plan_tree.PlanEvaluation`, the compiled step (``lean_step``) in
    :class:`~aiflow.discrete.lean.LeanSteps`, Dirichlet learning (``update_dirichlet``, ``concentration``) in
    :class:`~aiflow.discrete.learning.DirichletLearning`.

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
        ``b_f``, ``d_f`` (pymdp's ``pA``, ``pB``, ``pD``), shaped like the tables they govern, ``b_f`` control first
        whatever ``transition_layout`` (:func:`~aiflow.discrete.from_pymdp` moves pymdp's ``pB``); a ``None`` entry
        leaves that table fixed. The tables used are then their expected values, and :meth:`update_dirichlet`
        learns them (:mod:`aiflow.discrete.dirichlet`).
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
        if isinstance(transitions, torch.Tensor | str) or not hasattr(transitions, "__len__") or len(transitions) == 0:
            raise ValueError("transitions: expected a list with one tensor per state factor")
        if isinstance(likelihoods, torch.Tensor | str) or not hasattr(likelihoods, "__len__") or len(likelihoods) == 0:
            raise ValueError("likelihoods: expected a list with one tensor per observation modality")
        dtype = floating_dtype(dtype)
        if learn is None or not all(isinstance(name, str) for name in learn):
            raise ValueError(f"learn: expected a subset of {PARAMETERS}, got {learn!r}")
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
            elif (
                transition_layout is None
                and b.shape[0] == b.shape[1] > 1
                and _stochastic_along(b, 0)
                and _stochastic_along(b, 1)
            ):
                raise ValueError(
                    f"transitions[{f}]: shape {tuple(b.shape)} is categorical both as B[a, s', s] and as pymdp's "
                    f"B[s', s, a]; say which with transition_layout='control_first' or 'pymdp' (or use from_pymdp)"
                )
        self.state_sizes = [b.shape[1] for b in B]
        self.num_controls = [b.shape[0] for b in B]
        for f, b in enumerate(B):
            if 0 in b.shape[1:]:
                raise ValueError(f"transitions[{f}]: expected every state axis of size >= 1, got {tuple(b.shape)}")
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
        for g, a in enumerate(A):
            if a.ndim >= 1 and a.shape[0] == 0:
                raise ValueError(f"likelihoods[{g}]: expected at least one outcome (r >= 1), got {tuple(a.shape)}")
        for g, (a, deps) in enumerate(zip(A, A_deps, strict=True)):
            sizes = tuple(self.state_sizes[d] for d in deps)
            if a.ndim != 1 + len(deps) or tuple(a.shape[1:]) != sizes:
                factors = f"factor {deps[0]}" if len(deps) == 1 else f"factors {deps}"
                raise ValueError(
                    f"likelihoods[{g}]: expected shape (r, {', '.join(map(str, sizes))}) for {factors}, "
                    f"got {tuple(a.shape)}"
                )
            check_columns_stochastic(a.reshape(a.shape[0], -1), f"likelihood A[modality={g}]", axis=0)
        self.outcome_sizes = [a.shape[0] for a in A]
        self.likelihood_dependencies, self.transition_dependencies = A_deps, B_deps
        self.concentration_names: dict[str, list[str]] = {}
        A = self._register_concentrations("A", likelihood_concentration, A, 0, dtype) or A
        B = self._register_concentrations("B", transition_concentration, B, 1, dtype) or B
        self.novelty = bool(novelty) and "A" in self.concentration_names
        self.independent = all(len(d) == 1 for d in A_deps) and all(d == [f] for f, d in enumerate(B_deps))
        self.joint_limit = positive_int(joint_limit, "joint_limit")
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
        plans = as_tensor(plans, "plans", None)
        if plans.is_floating_point() and not bool((plans == plans.round()).all()):  # a cast would truncate 0.5 to 0
            raise ValueError("plans: expected integer control indices, got fractional values")
        plans = plans.to(torch.long)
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
        policy_precision = precision(policy_precision, "policy_precision")
        action_precision = precision(action_precision, "action_precision")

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
            self.likelihood_logits = parameter(probability_logits(A_pad), "A")
            self.transition_logits = parameter(probability_logits(B_pad), "B")
        else:
            self.likelihood_logits_list = nn.ParameterList([parameter(probability_logits(a), "A") for a in A])
            self.transition_logits_list = nn.ParameterList([parameter(probability_logits(b), "B") for b in B])
        self.log_preference = parameter(log_c, "C")
        self.initial_state_logits = parameter(probability_logits(D_pad), "D")
        self.log_habits = parameter(torch.log(E), "E")
        self.register_buffer("log_policy_precision", torch.tensor(float(policy_precision), dtype=dtype).log())
        self.register_buffer("log_action_precision", torch.tensor(float(action_precision), dtype=dtype).log())
        first_controls = nn.functional.one_hot(plans[:, 0, :], N).to(dtype)  # (P, F, N)
        self.register_buffer("first_controls", first_controls)
        self._setup_dense()
        self._setup_tabulated()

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
        if observation.ndim != 3 or tuple(observation.shape[1:]) != expected or observation.shape[0] == 0:
            raise ValueError(
                f"observation: expected shape (B, {expected[0]}, {expected[1]}) with B >= 1, got "
                f"{tuple(observation.shape)}"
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
                    raise ValueError(
                        f"{name}[{f}]: expected shape ({self.state_sizes[f]},) or (B, "
                        f"{self.state_sizes[f]}), got {tuple(vector.shape)}"
                    )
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
        given = torch.as_tensor(indices)
        if given.dtype == torch.bool or given.is_complex():
            raise ValueError(f"indices: expected integer outcome indices, got dtype {given.dtype}")
        if given.is_floating_point() and not bool((given == given.round()).all()):
            raise ValueError("indices: expected integer outcome indices, got fractional or non-finite values")
        indices = given.to(torch.long)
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
        if self.preference_mode == "log" and bool((preferences.abs() > LOG_PREFERENCE_LIMIT).any()):
            largest = float(preferences.abs().max())
            raise ValueError(f"{name}: expected log-preferences within +-{LOG_PREFERENCE_LIMIT:g} nats (larger ones "
                             f"overflow the expected free energy), got {largest:.3g}")  # fmt: skip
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
            log_evidence.append(
                log_stable(torch.einsum(A, [0, *range(2, 2 + len(deps))], o, [1, 0], [1, *range(2, 2 + len(deps))]))
            )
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

        When no gradient is needed (gradients disabled, or no parameter and neither input requiring one) and the
        model has a tabulated step (:mod:`aiflow.discrete.tabulated`: transitions that depend on their own factor
        only, over a small joint state), the inputs are checked in one reduction each and the step runs from tables
        computed ahead from the parameters (the same numbers to float32 rounding, a few tens of tensor operations);
        with ``preferences``, gradients, or a model without one, :meth:`differentiable_forward` runs.
        """
        tables = None if preferences is not None or not self._tabulated else self._tabulated_tables()
        if tables is not None:
            out = self._tabulated_forward(tables, observation, prior, plan_mask, action_mode, generator)
            if out is not None:  # the step's own tensors, of the batch's size: no checks needed
                return _new_tensordict(out, torch.Size([out["plan_posterior"].shape[0]]))
        return self.differentiable_forward(observation, prior, preferences, plan_mask, action_mode, generator)

    def differentiable_forward(
        self,
        observation: torch.Tensor,
        prior=None,
        preferences: torch.Tensor | None = None,
        plan_mask: torch.Tensor | None = None,
        action_mode: str = "max_plan",
        generator: torch.Generator | None = None,
    ) -> TensorDict:
        """:meth:`forward` through the differentiable evaluation of the plans (:mod:`aiflow.discrete.plan_tree`):
        gradients reach every parameter, and it takes any model and ``preferences``; same arguments and outputs.
        """

        observation = self.check_observation(observation)
        batch = observation.shape[0]
        prior = self.initial_state.expand(batch, -1, -1) if prior is None else self.check_belief(prior, "prior", batch)
        out = self.evaluate_plans(observation, prior, preferences)
        if plan_mask is not None:
            plan_mask = self._check_plan_mask(plan_mask, batch)
        q_pi = plan_posterior(
            out["expected_free_energy"],
            out["free_energy"],
            torch.log_softmax(self.log_habits, -1),
            self.log_policy_precision.exp(),
            plan_mask,
        )
        if self.independent:
            marginals = (q_pi @ self.factor_incidence.T).reshape(batch, self.num_factors, -1)  # q_f(u)
            average = bayesian_model_average(marginals, out["sequence_states"])
        else:
            future = [torch.einsum("bp,bplm->blm", q_pi, s) for s in out["plan_states"]]
            average = torch.cat([out["posterior"].unsqueeze(2), self._pad_marginals(future).transpose(1, 2)], dim=2)
        action = select_action(
            q_pi, self.plans, action_mode, generator, self.log_action_precision.exp(), self.first_controls
        )
        return TensorDict(
            {
                "posterior": out["posterior"],
                "free_energy": out["free_energy"],
                "expected_free_energy": out["expected_free_energy"],
                "plan_posterior": q_pi,
                "average_states": average,
                "action": action,
                "prior_next": self._predict_next(out["posterior"], action),
            },
            batch_size=[batch],
        )


from .agent import ActiveInferenceAgent  # noqa: E402, F401  (re-exported: this module was its home)
