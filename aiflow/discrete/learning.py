"""Dirichlet learning of :class:`~aiflow.discrete.model.CategoricalModel`: its concentration buffers, the update of
every step and the novelty weights (the pure updates are :mod:`aiflow.discrete.dirichlet`)."""

from __future__ import annotations

import math
import numbers

import torch

from .dirichlet import (
    novelty_weights,
    update_initial_concentration,
    update_likelihood_concentration,
    update_transition_concentration,
)
from .maths import probability_logits
from .validation import (
    as_tensor,
    check_finite_nonnegative,
    check_shape,
)


class DirichletLearning:
    """Concentrations ``a_g``, ``b_f``, ``d_f`` of a :class:`~aiflow.discrete.model.CategoricalModel` and their
    update (a mixin: it reads and writes the model's buffers and tables)."""

    def _register_concentrations(self, key: str, values, tables: list, axis: int, dtype) -> list | None:
        """Store Dirichlet parameters shaped like ``tables`` as buffers; return their expected values.

        A ``None`` entry leaves that modality's / factor's table fixed (pymdp's ``pA = [None, pA_1]``)."""
        if values is None:
            return None
        name = {"A": "likelihood_concentration", "B": "transition_concentration", "D": "initial_concentration"}[key]
        if isinstance(values, torch.Tensor) or len(values) != len(tables):
            raise ValueError(
                f"{name}: expected a list of {len(tables)} tensors shaped like the tables they govern "
                "(None = not learned)"
            )
        if all(value is None for value in values):
            return None
        expected, names = [], []
        for i, (value, table) in enumerate(zip(values, tables, strict=True)):
            if value is None:
                names.append(None)
                expected.append(table)
                continue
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

    def concentration(self, key: str) -> list[torch.Tensor | None]:
        """The Dirichlet parameters of ``"A"``, ``"B"`` or ``"D"`` (a list, one per modality / factor; ``None`` where
        that table is not learned)."""
        if key not in self.concentration_names:
            raise ValueError(f"concentration: no Dirichlet parameters for {key!r}; give them to the constructor")
        return [None if name is None else getattr(self, name) for name in self.concentration_names[key]]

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
        number = not isinstance(learning_rate, bool) and isinstance(learning_rate, numbers.Real)
        if not (number and math.isfinite(learning_rate) and learning_rate >= 0):  # negative counts: NaN tables
            raise ValueError(f"learning_rate: expected a finite number >= 0, got {learning_rate!r}")
        observation = self.check_observation(observation)
        posterior = self.check_belief(posterior, "posterior", observation.shape[0])
        marginals = self._factor_marginals(posterior)
        if "A" in self.concentration_names:
            for g, name in enumerate(self.concentration_names["A"]):
                if name is None:
                    continue
                deps = self.likelihood_dependencies[g]
                o = observation[:, g, : self.outcome_sizes[g]]
                value = update_likelihood_concentration(
                    getattr(self, name), o, [marginals[d] for d in deps], learning_rate
                )
                setattr(self, name, value)
                self._write_table("A", g, value / value.sum(0, keepdim=True))
        if "B" in self.concentration_names and previous_posterior is not None and action is not None:
            previous = self._factor_marginals(
                self.check_belief(previous_posterior, "previous_posterior", observation.shape[0])
            )
            action = self.check_action(action, observation.shape[0])
            for f, name in enumerate(self.concentration_names["B"]):
                if name is None:
                    continue
                deps = self.transition_dependencies[f]
                value = update_transition_concentration(
                    getattr(self, name), action[:, f], marginals[f], [previous[d] for d in deps], learning_rate
                )
                setattr(self, name, value)
                self._write_table("B", f, value / value.sum(1, keepdim=True))
        if "D" in self.concentration_names and initial:
            for f, name in enumerate(self.concentration_names["D"]):
                if name is None:
                    continue
                value = update_initial_concentration(getattr(self, name), marginals[f], learning_rate)
                setattr(self, name, value)
                self._write_table("D", f, value / value.sum())

    def _write_table(self, key: str, index: int, table: torch.Tensor) -> None:
        logits = probability_logits(table)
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
        """``W_g = (1/a_g - 1/a_g,0) / 2`` per modality (``None`` without novelty; zeros for a modality not learned)."""
        if not self.novelty:
            return None
        return [
            torch.zeros_like(self.factor_likelihood(g).detach()) if a is None else novelty_weights(a, axis=0)
            for g, a in enumerate(self.concentration("A"))
        ]
