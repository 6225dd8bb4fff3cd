"""The generic cost framework: terms, goals, the weighted sum and the per-problem stack.

A cost module maps a rollout (states TensorDict ``(B, K, T)``, contact forces ``(B, K, T, C)``) and the inputs
``(B, K, T, m)`` to step costs ``(B, K, T)``, and may have ``terminal(rollout) -> (B, K)``. B problems share one
batched rollout: tuner candidates (one weight row each, :class:`WeightedCost`) or modes of a multi-modal
controller (one cost module each, :class:`CostStack`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import torch
from torch import nn

from aiflow.mppi.validation import real_tensor
from physics.protocol import Rollout


class CostTerm(nn.Module):
    """An unweighted cost term ``phi(rollout, controls) -> (B, K, T)``."""

    def forward(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:  # pragma: no cover - interface
        raise NotImplementedError


class GoalTerm(CostTerm):
    """A term with a goal ``g`` of per-problem shape ``goal_shape`` (``(d,)`` for a point, ``()`` for an angle).

    The goal is set the same way on every such term: at construction or by :meth:`set_goal` (or by assigning
    :attr:`goal`), as ``goal_shape`` (shared by all problems) or ``(B, *goal_shape)`` (one row per problem). Each
    change increments ``goal_version``, so a module that caches something derived from the goal (the fused
    push kernel) sees every update; in-place edits of :attr:`goal` are seen by modules that read it as a view.
    """

    goal_shape: tuple[int, ...] = ()

    def __init__(self, goal, goal_shape: tuple[int, ...]):
        super().__init__()
        self.goal_shape = tuple(goal_shape)
        self.goal_version = 0
        self.register_buffer("_goal", self._validated(goal, torch.device("cpu")))

    def _validated(self, goal, device: torch.device) -> torch.Tensor:
        value = real_tensor(goal, "goal", torch.float32, device)
        shape, n = tuple(value.shape), len(self.goal_shape)
        if shape != self.goal_shape and not (len(shape) == n + 1 and shape[1:] == self.goal_shape and shape[0] >= 1):
            raise ValueError(f"goal: expected shape {self.goal_shape} or (B, *{self.goal_shape}), got {shape}")
        if not bool(torch.isfinite(value).all()):
            raise ValueError("goal: contains NaN or inf")
        return value.clone().contiguous()  # a copy: later edits of the caller's tensor do not move the goal

    @property
    def goal(self) -> torch.Tensor:
        """The goal ``goal_shape`` (shared) or ``(B, *goal_shape)`` (per problem), float32."""
        return self._goal

    @goal.setter
    def goal(self, value) -> None:
        self.set_goal(value)

    def set_goal(self, goal) -> None:
        """Replace the goal (shape ``goal_shape`` or ``(B, *goal_shape)``; finite)."""
        self._goal = self._validated(goal, self._goal.device)
        self.goal_version += 1

    @property
    def per_problem(self) -> bool:
        """Whether the goal has one row per problem."""
        return self._goal.dim() > len(self.goal_shape)

    def broadcast_goal(self) -> torch.Tensor:
        """The goal shaped to broadcast against ``(B, K, T, *goal_shape)``: ``(B, 1, 1, *goal_shape)`` per
        problem, ``goal_shape`` shared."""
        if self.per_problem:
            return self._goal.reshape(self._goal.shape[0], 1, 1, *self.goal_shape)
        return self._goal


def _rollout_requires_grad(rollout: Rollout, controls: torch.Tensor | None) -> bool:
    if not torch.is_grad_enabled():
        return False
    if (controls is not None and controls.requires_grad) or rollout.contact_forces.requires_grad:
        return True
    return any(value.requires_grad for value in rollout.states.values(include_nested=True, leaves_only=True))


class WeightedCost(nn.Module):
    """``c_t = sum_i exp(log_w_i) phi_i``; weights are parameters stored as logs (a zero weight is floored at
    1e-6 so that its log stays finite and a tuner can switch the term back on).

    Parameters
    ----------
    terms : dict name -> CostTerm.
    weights : dict name -> initial weight (>= 0).
    terminal_weight : the terminal cost is ``terminal_weight * c`` evaluated at the last step (0: none).
    fused : optional module ``(rollout, controls) -> (B, K, T, I)`` that computes all terms at once (the
        columns in the order of ``terms``, e.g. :class:`aiflow.mppi.costs.FusedPushTerms`), used in place of the
        term modules whenever no gradient must flow into the rollout or the controls; the step cost is then one
        product ``c = phi @ exp(log_w)`` (per problem for ``(B, I)`` weights), or, where ``fused`` has a
        ``weighted(rollout, controls, weights)`` method and no gradient is asked for the log-weights either, the
        weighted sum inside its launch. Gradients with respect to the log-weights flow on both paths.
    """

    def __init__(
        self,
        terms: dict[str, CostTerm],
        weights: dict[str, float],
        terminal_weight: float = 0.0,
        fused: nn.Module | None = None,
    ):
        super().__init__()
        if set(terms) != set(weights):
            raise ValueError(f"weights: expected one weight per term {sorted(terms)}, got {sorted(weights)}")
        if fused is not None and list(getattr(fused, "names", terms)) != list(terms):
            raise ValueError(f"fused: its columns {fused.names} must be the terms {list(terms)} in order")
        if any(not math.isfinite(w) or w < 0 for w in weights.values()):
            raise ValueError("weights: expected finite non-negative weights")
        if not (math.isfinite(terminal_weight) and terminal_weight >= 0):
            raise ValueError(f"terminal_weight: expected a finite value >= 0, got {terminal_weight}")
        self.names = list(terms)
        self.terms = nn.ModuleDict(terms)
        self.log_weights = nn.Parameter(torch.log(torch.tensor([max(weights[n], 1e-6) for n in self.names])))
        self.terminal_weight = terminal_weight
        self.fused = fused

    @property
    def weights(self) -> dict[str, torch.Tensor]:
        """Current weights by name (scalars or ``(B,)``)."""
        w = self.log_weights.exp()
        return {name: w[..., i] for i, name in enumerate(self.names)}

    def detached_weights(self) -> torch.Tensor:
        """``exp(log_w)`` without a gradient, ``(I,)`` or ``(B, I)``, for the launches that read the weights: taken
        again only after the log-weights were replaced or changed in place (their identity, version and address),
        else the same tensor as the last call's."""
        log_weights = self.log_weights
        version = (log_weights._version, log_weights.data_ptr())  # in-place edits, a new .data
        cached = self.__dict__.get("_detached")
        if cached is None or cached[0] is not log_weights or cached[1] != version:
            # a plain attribute, set past nn.Module's __setattr__ (about 10 us of type checks per call)
            cached = self.__dict__["_detached"] = (log_weights, version, log_weights.detach().exp())
        return cached[2]

    def set_weights(self, log_weights: torch.Tensor) -> None:
        """Replace the log-weights by ``(I,)`` or ``(B, I)`` values (e.g. B candidates of a tuner)."""
        log_weights = torch.as_tensor(log_weights, dtype=self.log_weights.dtype)
        if log_weights.shape[-1] != len(self.names) or log_weights.ndim > 2:
            raise ValueError(f"log_weights: expected (I,) or (B, I) with I={len(self.names)}")
        if not torch.all(torch.isfinite(log_weights)):
            raise ValueError("log_weights: contains NaN or inf")
        self.log_weights = nn.Parameter(log_weights.clone())

    def _use_fused(self, rollout: Rollout, controls: torch.Tensor) -> bool:
        # the fused kernel reads float32 rollouts (Warp simulators); others (e.g. float64 torch dynamics) and
        # rollouts that need gradients take the torch terms
        return (
            self.fused is not None
            and rollout.contact_forces.dtype == torch.float32
            and not _rollout_requires_grad(rollout, controls)
        )

    def term_values(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:
        """Unweighted terms stacked ``(B, K, T, I)`` (from ``fused`` where no gradient flows into the rollout)."""
        if self._use_fused(rollout, controls):
            return self.fused(rollout, controls)
        return torch.stack([self.terms[name](rollout, controls) for name in self.names], dim=-1)

    def forward(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:
        """Step costs ``c = sum_i w_i phi_i`` ``(B, K, T)``: with ``fused`` one product ``phi @ w``
        (``(B, K T, I) @ (B or 1, I, 1)``), otherwise accumulated term by term (no stacked intermediate)."""
        weights = self.log_weights.exp()
        if self._use_fused(rollout, controls):
            if hasattr(self.fused, "weighted") and not (torch.is_grad_enabled() and weights.requires_grad):
                return self.fused.weighted(rollout, controls, weights)  # the weighted sum inside the launch
            terms = self.fused(rollout, controls)
            batch, samples, horizon, count = terms.shape
            product = terms.view(batch, samples * horizon, count) @ weights.view(-1, count, 1)
            return product.view(batch, samples, horizon)
        total = None
        for i, name in enumerate(self.names):
            weight = weights[:, i, None, None] if weights.ndim == 2 else weights[i]
            term = self.terms[name](rollout, controls) * weight
            total = term if total is None else total.add_(term)
        return total

    def bind(self, rollout: Rollout) -> BoundCost | None:
        """This cost bound to ``rollout`` ``(B, K, T)``, whose buffers persist between calls (the recorded
        evaluation's): where ``fused`` can bind its weighted launch (``fused.bind(rollout)``, e.g.
        :meth:`aiflow.mppi.costs.FusedPushTerms.bind`), the step costs are that launch with the current weights
        ``exp(log_w)`` (the same values as :meth:`forward` on its launch path) and the terminal cost is None while
        ``terminal_weight`` is 0 (its zeros add nothing); None where ``fused`` cannot bind. A call that needs the
        log-weights' gradient, or a ``fused`` replaced since, takes :meth:`forward`."""
        fused = self.fused
        if fused is None or not hasattr(fused, "bind") or rollout.contact_forces.dtype != torch.float32:
            return None
        if _rollout_requires_grad(rollout, None):
            return None
        launch = fused.bind(rollout)

        def step_costs(controls: torch.Tensor) -> torch.Tensor:
            if self.fused is not fused or (torch.is_grad_enabled() and self.log_weights.requires_grad):
                return self(rollout, controls)
            return launch(self.detached_weights())

        def terminal() -> torch.Tensor | None:
            return None if self.terminal_weight == 0 else self.terminal(rollout)

        return BoundCost(step_costs, terminal)

    def terminal(self, rollout: Rollout) -> torch.Tensor:
        """``terminal_weight * c_{T-1}`` ``(B, K)`` (the last step's cost again, weighted)."""
        batch, samples = rollout.contact_forces.shape[:2]
        if self.terminal_weight == 0:
            return torch.zeros(batch, samples, device=rollout.contact_forces.device)
        last = Rollout(states=rollout.states[..., -1:], contact_forces=rollout.contact_forces[..., -1:, :])
        zeros = torch.zeros(batch, samples, 1, 0, device=rollout.contact_forces.device)
        return self.terminal_weight * self.forward(last, zeros)[..., 0]


class BoundCost(NamedTuple):
    """A cost module bound to one rollout ``(B, K, T)`` whose buffers persist between calls (``cost.bind(rollout)``,
    used by :class:`aiflow.mppi.recorded_evaluation.RecordedEvaluation`): ``step_costs(controls (B, K, T, m)) ->
    (B, K, T)`` and ``terminal() -> (B, K)`` or None (no terminal cost), both of the rollout's current contents and
    equal to the module's ``forward`` and ``terminal``."""

    step_costs: Callable[[torch.Tensor], torch.Tensor]
    terminal: Callable[[], torch.Tensor | None]


def rollout_rows(rollout: Rollout, rows: slice) -> Rollout:
    """The problems ``rows`` of a rollout ``(B, K, T)`` (views)."""
    return Rollout(rollout.states[rows], rollout.contact_forces[rows])


class CostStack(nn.Module):
    """Per-problem cost modules: row b of a rollout ``(B, K, T)`` is scored by ``costs[b]``, so the B problems
    of one batched rollout (the modes of :class:`aiflow.mppi.M3P2I`) may carry different term sets and goals.

    ``c[b] = costs[b](rollout[b], controls[b])`` ``(B, K, T)``; ``terminal[b] = costs[b].terminal(rollout[b])``
    (zero for a module without ``terminal``). Consecutive rows scored by the same module object are evaluated
    in one call. :meth:`set_costs` replaces the stack (a planner added or dropped an alternative).
    """

    def __init__(self, costs: Sequence[nn.Module]):
        super().__init__()
        self.costs = nn.ModuleList()
        self.set_costs(costs)

    def set_costs(self, costs: Sequence[nn.Module]) -> None:
        """Replace the per-row cost modules (at least one, each an ``nn.Module``)."""
        costs = list(costs)
        if not costs or any(not isinstance(cost, nn.Module) for cost in costs):
            raise ValueError("costs: expected a non-empty sequence of nn.Module cost modules")
        self.costs = nn.ModuleList(costs)
        runs, start = [], 0
        for b in range(1, len(costs) + 1):
            if b == len(costs) or costs[b] is not costs[start]:
                runs.append((slice(start, b), costs[start]))
                start = b
        self._runs = runs

    def __len__(self) -> int:
        return len(self.costs)

    def _check(self, batch: int) -> None:
        if batch != len(self.costs):
            raise ValueError(f"rollout: expected B={len(self.costs)} problems (one per cost module), got {batch}")

    def forward(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:
        """Step costs ``(B, K, T)``, row b from ``costs[b]``."""
        self._check(controls.shape[0])
        if len(self._runs) == 1:
            return self._runs[0][1](rollout, controls)
        return torch.cat([cost(rollout_rows(rollout, rows), controls[rows]) for rows, cost in self._runs])

    def bind(self, rollout: Rollout) -> BoundCost | None:
        """Where one module scores every row and can bind (``bind(rollout)``), that module's
        :class:`BoundCost`; else None (the stack is then called as usual)."""
        module = self._runs[0][1]
        if len(self._runs) != 1 or not hasattr(module, "bind"):
            return None
        bound = module.bind(rollout)
        if bound is None:
            return None
        runs = self._runs

        def step_costs(controls: torch.Tensor) -> torch.Tensor:
            if self._runs is not runs:  # set_costs replaced the modules since
                return self(rollout, controls)
            return bound.step_costs(controls)

        def terminal() -> torch.Tensor | None:
            return bound.terminal() if self._runs is runs else self.terminal(rollout)

        return BoundCost(step_costs, terminal)

    def terminal(self, rollout: Rollout) -> torch.Tensor:
        """Terminal costs ``(B, K)``, row b from ``costs[b].terminal`` (zero where a module has none)."""
        batch, samples = rollout.contact_forces.shape[:2]
        self._check(batch)
        if len(self._runs) == 1 and hasattr(self._runs[0][1], "terminal"):  # one module: no row views, no copy
            return self._runs[0][1].terminal(rollout)
        parts = []
        for rows, cost in self._runs:
            part = rollout_rows(rollout, rows)
            if hasattr(cost, "terminal"):
                parts.append(cost.terminal(part))
            else:
                parts.append(torch.zeros(rows.stop - rows.start, samples, device=rollout.contact_forces.device))
        return torch.cat(parts)
