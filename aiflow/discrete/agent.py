"""The perception-action loop of B agents under one categorical model (pymdp's three calls)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from tensordict import TensorDict
from torch import nn

from .planning import select_action

if TYPE_CHECKING:
    from .model import CategoricalModel


class ActiveInferenceAgent(nn.Module):
    """B agents acting under one :class:`~aiflow.discrete.model.CategoricalModel`: the perception-action loop with its
    belief carried over.

    One step is three calls, as in pymdp (``infer_states``, ``infer_policies``, ``sample_action``):

    1. :meth:`infer_states` ``q(s_t) = softmax(ln prior_t + ln(A^T o_t))`` from the carried prior;
    2. :meth:`infer_policies` ``q(pi) = softmax(ln E - gamma G(pi))`` from that posterior;
    3. :meth:`sample_action` picks each agent's action and sets ``prior_{t+1} = B_{a_t} q(s_t)``.

    :meth:`step` does all three at once through :meth:`~aiflow.discrete.model.CategoricalModel.forward` (one batched
    call): when no gradient is needed that is the model's tabulated step (:mod:`aiflow.discrete.tabulated`; the
    inputs checked, then a few products with tables computed ahead; for a few agents of a small joint model two Warp
    CPU kernels compiled once for every shape), otherwise the differentiable one.
    """

    def __init__(self, model: CategoricalModel, batch_size: int = 1) -> None:
        super().__init__()
        from .model import CategoricalModel  # the model module imports this one

        if not isinstance(model, CategoricalModel):
            raise TypeError(f"model: expected a CategoricalModel, got {type(model).__name__}")
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size: expected an int >= 1, got {batch_size!r}")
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
        action = select_action(
            self.plan_probabilities,
            model.plans,
            mode,
            generator,
            model.log_action_precision.exp(),
            model.first_controls,
        )
        self.prior = model._predict_next(self.posterior, action).detach()  # select_action's: valid
        return action

    def step(self, observation: torch.Tensor, **kwargs) -> TensorDict:
        """Infer, plan and act for every agent; keyword arguments go to
        :meth:`~aiflow.discrete.model.CategoricalModel.forward`."""
        # the registered buffer and the plain attributes read and set directly (nn.Module's __getattr__ and
        # __setattr__ cost microseconds each, a tenth of a tabulated step)
        buffers = self._buffers
        if type(observation) is torch.Tensor and observation.ndim == 3 and observation.shape[0] != self.batch_size:
            raise ValueError(f"observation: expected a batch of {self.batch_size}, got {observation.shape[0]}")
        result = self.model(observation, buffers["prior"], **kwargs)
        entries = getattr(result, "_tensordict", result)  # a TensorDict's own dict: its item access costs microseconds
        prior = entries["prior_next"]
        vars(self).update(posterior=entries["posterior"], plan_probabilities=entries["plan_posterior"])
        buffers["prior"] = prior.detach() if prior.requires_grad else prior
        return result
