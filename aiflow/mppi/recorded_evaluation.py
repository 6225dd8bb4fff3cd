"""Stages 1 and 2 of the MPPI iteration (sample, roll out, cost) on persistent buffers, for the no-gradient control
path over a Warp simulator: the same stages as :func:`aiflow.mppi.stages.sample_controls`,
:class:`aiflow.mppi.models.SimulatorModel` and :meth:`aiflow.mppi.mppi.MPPI.evaluate`, without the per-call
TensorDicts, validation and allocations of the general path.

For B problems, K samples, horizon T, m inputs and a Warp simulator of ``B K`` worlds, one call of
:meth:`RecordedEvaluation.evaluate`:

1. starts from the worlds' reset state (the caller resets them to the observed state,
   :meth:`physics.simulator.WarpSimulator.reset`, which also tests it for finiteness);
2. samples ``V_k = clip(U + s_b E_k, u_min, u_max)`` ``(B, K, T, m)`` with the special samples first
   (:func:`aiflow.mppi.stages.sample_controls`, the same noise stream) into a persistent controls buffer (so the
   rollout's and the fused update's launches find it where they read it last time);
3. rolls ``V`` out into persistent state rows ``(B K, T, D)`` and contact forces ``(B K, T, C)``
   (:meth:`physics.simulator.WarpSimulator.rollout_into`: the simulator's recorded launch, its outputs bound
   once);
4. calls the cost module on one :class:`~physics.protocol.Rollout` of views of those buffers (built once: the
   same object every call) for the step costs ``c`` ``(B, K, T)`` and, if it has one, the terminal cost; a module
   with ``bind(rollout)`` (:meth:`aiflow.mppi.costs.WeightedCost.bind`, the push-pull costs) is bound to that
   rollout once and scores it through launches whose rollout arguments are set only then
   (:class:`aiflow.mppi.costs.base.BoundCost`: the same values, a terminal cost of None where it would be zero);
5. ``S_k = sum_t gamma^t c_t + gamma^T c_T`` ``(B, K)`` (:func:`aiflow.mppi.stages.discounted_costs`), with
   ``S_k = +inf`` for a world whose rollout has a NaN or infinite state entry or contact force anywhere (tested
   by one sum over the buffer that holds both; the worlds are found only when the sum is not finite), and the
   float64 sum where finite step costs overflow their float32 sum, as :meth:`aiflow.mppi.mppi.MPPI.evaluate` does.

The results are those of the general path (the same operations on the same values). Stages 2 and 5 stay torch
operations: written as Warp CPU kernels (one thread per sample, tried while building this) they took 0.06 ms
and 0.19 ms at K = 500, T = 8, against about 0.05 ms each for the torch operations: a Warp CPU thread walks
its elements one by one, while torch's element-wise operations and sums are vectorised. So did the whole draw
(Halton points, normal quantiles, spline, colouring, special samples, clip) as one kernel, one thread per sample
(equal to the torch sampler to 4e-7): 0.35-0.6 ms per call against 0.15 ms for the torch sampler with its banks
(the quantile alone, 6000 per call, took 144 us with Warp's ``erfinv`` and 58 us with a polynomial one, against
16 us for torch's).

The controls and state buffers are overwritten by the next call: ``controls`` and ``rollout`` are valid until
then (the costs are fresh tensors every call, as on the general path). The general path remains the reference
and the differentiable path.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict
from torch import nn

from aiflow.mppi import stages
from aiflow.mppi.temperature import all_finite
from physics.protocol import Rollout

__all__ = ["RecordedEvaluation"]


class RecordedEvaluation:
    """Persistent buffers of stages 1 and 2 for one simulator and shape (module docstring).

    Parameters
    ----------
    simulator : a :class:`physics.simulator.WarpSimulator` with ``B K`` worlds.
    batch, samples, horizon, control_dim : B, K, T, m.
    gamma : the discount.
    """

    def __init__(self, simulator, batch: int, samples: int, horizon: int, control_dim: int, gamma: float):
        if simulator.num_worlds != batch * samples:
            raise ValueError(f"simulator: expected B*K={batch * samples} worlds, got {simulator.num_worlds}")
        self.simulator, self.gamma = simulator, float(gamma)
        self.shape = (batch, samples, horizon, control_dim)
        device = self.device = simulator.torch_device
        worlds, state_dim, groups = batch * samples, simulator.state_dim, simulator.num_contact_groups
        self.controls = torch.empty(batch, samples, horizon, control_dim, dtype=torch.float32, device=device)
        # the state rows and the contact forces are two contiguous parts of one buffer: one finiteness sum
        self._outputs = torch.empty(worlds * horizon * (state_dim + groups), dtype=torch.float32, device=device)
        self.states = self._outputs[: worlds * horizon * state_dim].view(worlds, horizon, state_dim)
        self.contacts = self._outputs[worlds * horizon * state_dim :].view(worlds, horizon, groups)
        rows = self.states.view(batch, samples, horizon, state_dim)
        self._bound, self._bound_for = None, None  # the cost module bound to the rollout (cost.bind)
        self.rollout = Rollout(
            TensorDict(simulator.state_entries(rows), batch_size=(batch, samples, horizon)),
            self.contacts.view(batch, samples, horizon, groups),
        )

    def matches(self, simulator, batch: int, samples: int, horizon: int, control_dim: int, gamma: float) -> bool:
        """Whether these buffers serve this simulator, shape and discount."""
        return (
            simulator is self.simulator
            and self.shape == (batch, samples, horizon, control_dim)
            and self.gamma == float(gamma)
            and simulator.torch_device == self.device
        )

    def non_finite_worlds(self) -> torch.Tensor | None:
        """None if the last rollout's state rows and contact forces are all finite (one sum over their buffer),
        else the worlds ``(B K,)`` (bool) with a NaN or infinite entry anywhere in their rollout."""
        if all_finite(self._outputs):
            return None
        return ~(torch.isfinite(self.states).flatten(1).all(1) & torch.isfinite(self.contacts).flatten(1).all(1))

    def evaluate(
        self,
        sampler: nn.Module,
        generator: torch.Generator,
        plan: torch.Tensor,
        best: torch.Tensor | None,
        noise_scale: torch.Tensor | None,
        u_min: torch.Tensor | None,
        u_max: torch.Tensor | None,
        zero_noise_sample: bool,
        null_sample: bool,
        cost: nn.Module,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One evaluation (module docstring): ``(controls V (B, K, T, m), costs S (B, K))`` from float32 ``plan``
        and ``best`` ``(B, T, m)`` (None: no best sample) and ``noise_scale`` ``(B,)`` (None: 1), the arguments of
        :func:`aiflow.mppi.stages.sample_controls`; ``cost`` as for :class:`aiflow.mppi.models.SimulatorModel`.
        Rolls out from the simulator's reset state; call it without gradient."""
        batch, samples, horizon, control_dim = self.shape
        controls = stages.sample_controls(
            sampler, plan, samples, generator, noise_scale=noise_scale, best=best,
            zero_noise_sample=zero_noise_sample, null_sample=null_sample, u_min=u_min, u_max=u_max,
            out=self.controls,
        )  # fmt: skip
        if controls.dtype != torch.float32 or not controls.is_contiguous():
            controls = controls.float().contiguous()
        self.simulator.rollout_into(controls.view(batch * samples, horizon, control_dim), self.states, self.contacts)
        rollout = self.rollout
        if cost is not self._bound_for:  # bound once per cost module (None: it cannot bind)
            self._bound = cost.bind(rollout) if hasattr(cost, "bind") else None
            self._bound_for = cost
        bound = self._bound
        if bound is not None and (getattr(cost, "_forward_hooks", None) or getattr(cost, "_forward_pre_hooks", None)):
            bound = None  # a hooked module is called as a module, so that its hooks run
        step_costs = cost(rollout, controls) if bound is None else bound.step_costs(controls)
        if not isinstance(step_costs, torch.Tensor) or step_costs.shape != (batch, samples, horizon):
            got = getattr(step_costs, "shape", step_costs)
            raise ValueError(f"cost: expected step costs (B, K, T) = {(batch, samples, horizon)}, got {got}")
        terminal = None
        if bound is not None:
            terminal = bound.terminal()
        elif hasattr(cost, "terminal"):
            terminal = cost.terminal(rollout)
        if terminal is not None:
            if not isinstance(terminal, torch.Tensor) or terminal.shape != (batch, samples):
                raise ValueError(
                    f"cost.terminal: expected (B, K) = {(batch, samples)}, got {getattr(terminal, 'shape', terminal)}"
                )
        broken = self.non_finite_worlds()
        if broken is not None:  # a world that blew up must not steer the plan, whatever the cost reads of it
            step_costs = step_costs.masked_fill(broken.view(batch, samples, 1), math.inf)
            if terminal is not None:  # +inf, not inf + NaN: its cost-to-go read the same broken state
                terminal = terminal.masked_fill(broken.view(batch, samples), math.inf)
        costs = stages.discounted_costs(step_costs, terminal, self.gamma)
        if not all_finite(costs) and all_finite(step_costs) and (terminal is None or all_finite(terminal)):
            # finite step costs whose float32 sum overflowed: summed in float64 (MPPI.evaluate)
            costs = stages.discounted_costs(step_costs.double(), None if terminal is None else terminal.double(),
                                            self.gamma)  # fmt: skip
        return controls, costs
