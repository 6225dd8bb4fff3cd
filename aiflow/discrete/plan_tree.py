"""The differentiable plan evaluation of :class:`~aiflow.discrete.model.CategoricalModel`: predictions along the
distinct control-sequence prefixes of every factor (one batched product per depth), their expected free energy,
summed per plan by one matrix product with the factor incidence (exact, and why 1024 plans cost little), and the
plan posterior (:meth:`PlanEvaluation.infer_policies`, :meth:`PlanEvaluation.evaluate_plans`)."""

from __future__ import annotations

import torch

from .expected_free_energy import expected_free_energy
from .maths import log_stable, masked_softmax
from .planning import (
    plan_posterior,
)
from .policies import expectation, infer_policies, predict_plan_states
from .validation import as_tensor


class PlanEvaluation:
    """Predictions, expected free energy and plan posterior of a
    :class:`~aiflow.discrete.model.CategoricalModel` (a mixin: it reads the model's parameters)."""

    def predict_next(self, belief: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``q(s_{t+1}) = B_{a} q(s_t)`` per factor (marginals of the dependencies): ``(B, F, M)``, ``(B, F)``; the
        action is checked (:meth:`check_action`)."""
        return self._predict_next(belief, self.check_action(action, belief.shape[0]))

    def _predict_next(self, belief: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """:meth:`predict_next` of an action known to be valid (the steps' own; no data-dependent check, so
        ``torch.compile(fullgraph=True)`` and ``torch.export`` trace it)."""
        if self.independent:
            factor = torch.arange(self.num_factors, device=action.device)
            return torch.einsum("bfij,bfj->bfi", self.transition[factor, action], belief)
        marginals = self._factor_marginals(belief)
        nxt = [
            expectation(self.factor_transition(f)[action[:, f]], [marginals[d] for d in deps], num_kept=1)
            for f, deps in enumerate(self.transition_dependencies)
        ]
        return self._pad_marginals(nxt)

    def check_action(self, action, batch: int) -> torch.Tensor:
        """``action`` as ``(B, F)`` long control indices ``0 <= a_f < n_f`` (``(F,)`` is one agent); raises
        ``ValueError`` naming what was expected (an index out of range or a fraction failed inside torch)."""
        if not (isinstance(action, torch.Tensor) and action.dtype == torch.long):
            action = as_tensor(action, "action", None)
            fractional = action.is_floating_point() and not bool((action == action.round()).all())
            if action.dtype == torch.bool or fractional:
                raise ValueError(f"action: expected integer control indices, got {action.dtype} {action.tolist()}")
            action = action.to(torch.long)
        if action.ndim == 1:
            action = action[None]
        controls = torch.tensor(self.num_controls, device=action.device)
        if action.shape not in ((batch, self.num_factors), (1, self.num_factors)) or bool(
            ((action < 0) | (action >= controls)).any()
        ):
            raise ValueError(f"action: expected ({batch}, {self.num_factors}) control indices in [0, n_f) for "
                             f"n = {self.num_controls}, got {action.tolist()}")  # fmt: skip
        return action.expand(batch, self.num_factors)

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
        log_cs = [log_c[..., g, :r] for g, r in enumerate(self.outcome_sizes)]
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
        _, G = infer_policies(
            marginals,
            A,
            B,
            log_cs,
            self.plans,
            deps,
            self.transition_dependencies,
            plan_states=states,
            likelihood_novelty=novelty,
        )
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
        q_pi = plan_posterior(
            G, torch.zeros_like(G), torch.log_softmax(self.log_habits, -1), self.log_policy_precision.exp(), plan_mask
        )
        return q_pi, G

    def _check_plan_mask(self, plan_mask: torch.Tensor, batch: int) -> torch.Tensor:
        plan_mask = torch.as_tensor(plan_mask, dtype=torch.bool)
        if plan_mask.shape not in ((self.num_plans,), (1, self.num_plans), (batch, self.num_plans)):
            raise ValueError(f"plan_mask: expected ({self.num_plans},) or ({batch}, {self.num_plans}) bools, got "
                             f"{tuple(plan_mask.shape)}")  # fmt: skip
        plan_mask = plan_mask.expand(batch, self.num_plans)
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
            return {
                "posterior": posterior,
                "plan_states": states,
                "expected_free_energy": G,
                "free_energy": energy.unsqueeze(-1).expand_as(G),
            }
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
