"""The two ways into MPPI: plain torch callables or a batched physics simulator (``physics.protocol``).

A rollout model maps the observed state and the sampled inputs ``V (B, K, T, m)`` to per-step costs
``c (B, K, T)`` and a terminal cost ``(B, K)``; MPPI discounts and sums them. B independent problems share one
batched call (candidates of a tuner, modes of M3P2I); with B = 1 it is plain MPPI.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable

import torch
from tensordict import TensorDict
from torch import nn

from aiflow.mppi.temperature import all_finite
from physics.protocol import Rollout, Simulator


class CallableModel(nn.Module):
    """Roll out ``x_{t+1} = dynamics(x_t, v_t)`` and cost ``c_t = running_cost(x_{t+1}, v_t)`` (pytorch_mppi order).

    ``dynamics`` maps ``(N, n), (N, m) -> (N, n)`` and ``running_cost`` ``(N, n), (N, m) -> (N,)`` with
    ``N = B * K``; ``terminal_cost`` (optional) maps the final states ``(N, n) -> (N,)``.
    The time loop is sequential by nature; every call is batched over all B * K samples.
    """

    def __init__(
        self,
        dynamics: Callable,
        running_cost: Callable,
        terminal_cost: Callable | None = None,
        keep_states: bool = False,
    ):
        super().__init__()
        if not callable(dynamics) or not callable(running_cost):
            raise ValueError("dynamics and running_cost must be callables (x, u) -> x' and (x, u) -> cost")
        self.dynamics, self.running_cost, self.terminal_cost = dynamics, running_cost, terminal_cost
        self.keep_states = keep_states
        self.last_states: torch.Tensor | None = None

    def forward(self, state: torch.Tensor, controls: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``state`` ``(B, n)``, ``controls`` ``(B, K, T, m)`` -> step costs ``(B, K, T)``, terminal ``(B, K)``.

        With ``keep_states`` the visited states ``(B, K, T, n)`` are kept in ``last_states`` for plotting.
        """
        batch, samples, horizon, control_dim = controls.shape
        x = state[:, None, :].expand(batch, samples, state.shape[-1]).reshape(batch * samples, -1)
        flat = controls.reshape(batch * samples, horizon, control_dim)
        costs, states = [], [] if self.keep_states else None
        for t in range(horizon):
            x = self.dynamics(x, flat[:, t])
            if not isinstance(x, torch.Tensor) or x.shape[0] != batch * samples:
                raise ValueError(f"dynamics: expected next states ({batch * samples}, n), got {getattr(x, 'shape', x)}")
            cost = self.running_cost(x, flat[:, t])
            if not isinstance(cost, torch.Tensor) or cost.numel() != batch * samples:
                got = getattr(cost, "shape", cost)
                raise ValueError(f"running_cost: expected ({batch * samples},) costs, got {got}")
            costs.append(cost.reshape(batch * samples))
            if states is not None:
                states.append(x)
        step_costs = torch.stack(costs, dim=1).view(batch, samples, horizon)
        if states is not None:
            self.last_states = torch.stack(states, dim=1).view(batch, samples, horizon, -1)
        if self.terminal_cost is None:
            terminal = None
        else:
            terminal = self.terminal_cost(x)
            if not isinstance(terminal, torch.Tensor) or terminal.numel() != batch * samples:
                got = getattr(terminal, "shape", terminal)
                raise ValueError(f"terminal_cost: expected ({batch * samples},) costs of the final states, got {got}")
            terminal = terminal.reshape(batch, samples)
        return step_costs, terminal


class SimulatorModel(nn.Module):
    """Reset all ``B * K`` simulated worlds to the observed state, roll out ``V``, cost the simulated rollout.

    ``cost(rollout, controls)`` receives the :class:`~physics.protocol.Rollout` reshaped to ``(B, K, T)``
    (states TensorDict, contact forces ``(B, K, T, C)``) and ``controls (B, K, T, m)`` and returns step costs
    ``(B, K, T)``; if it has a ``terminal(rollout)`` method, that gives the terminal cost ``(B, K)``.
    """

    def __init__(self, simulator: Simulator, cost: nn.Module):
        super().__init__()
        if not isinstance(simulator, Simulator):
            raise ValueError("simulator: expected a physics.protocol.Simulator")
        self.simulator, self.cost = simulator, cost
        self.last_rollout: Rollout | None = None

    def forward(self, state: TensorDict, controls: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``state`` TensorDict with batch_size ``()`` or ``(B,)``; ``controls`` ``(B, K, T, m)``."""
        batch, samples, horizon, control_dim = controls.shape
        if self.simulator.num_worlds != batch * samples:
            raise ValueError(f"simulator.num_worlds={self.simulator.num_worlds} must equal B*K={batch * samples}")
        if state.batch_size == torch.Size([batch]) and batch > 1:
            state = state.unsqueeze(1).expand(batch, samples).reshape(batch * samples)
        elif state.batch_size == torch.Size([1]):
            state = state[0]
        self.simulator.reset(state)
        result = self.simulator.rollout(controls.reshape(batch * samples, horizon, control_dim))
        # views of the (B K, T) leaves as (B, K, T): cheaper than TensorDict.reshape on the control-rate path
        states = TensorDict(
            {key: value.view(batch, samples, *value.shape[1:]) for key, value in result.states.items()},
            batch_size=(batch, samples, horizon),
        )
        rollout = Rollout(states=states, contact_forces=result.contact_forces.view(batch, samples, horizon, -1))
        self.last_rollout = rollout
        step_costs = self.cost(rollout, controls)
        if not isinstance(step_costs, torch.Tensor) or tuple(step_costs.shape) != (batch, samples, horizon):
            got = getattr(step_costs, "shape", step_costs)
            raise ValueError(f"cost: expected step costs (B, K, T) = {(batch, samples, horizon)}, got {got}")
        if hasattr(self.cost, "terminal"):
            terminal = self.cost.terminal(rollout)
            if not isinstance(terminal, torch.Tensor) or tuple(terminal.shape) != (batch, samples):
                raise ValueError(
                    f"cost.terminal: expected (B, K) = {(batch, samples)}, got {getattr(terminal, 'shape', terminal)}"
                )
        else:
            terminal = None
        broken = non_finite_worlds(result)
        if broken is not None:  # a world that blew up must not steer the plan, whatever the cost reads of it
            step_costs = step_costs.masked_fill(broken.view(batch, samples, 1), math.inf)
            if terminal is not None:  # +inf, not inf + NaN: its cost-to-go read the same broken state
                terminal = terminal.masked_fill(broken.view(batch, samples), math.inf)
        return step_costs, terminal


def non_finite_worlds(rollout: Rollout) -> torch.Tensor | None:
    """``None`` if every state entry and contact force of ``rollout`` is finite, else the worlds ``(K,)`` (bool)
    with a NaN or infinite value anywhere in their rollout ``(K, T, ...)``: their samples get an infinite cost
    (weight zero), and their next rollout starts from the observed state again. The test is one sum per entry, or
    one over the buffer whose columns the entries tile (a simulator's state rows)."""
    leaves = [value for _, value in rollout.states.items(include_nested=True, leaves_only=True)]
    leaves.append(rollout.contact_forces)
    if all(all_finite(block) for block in _covering_blocks(leaves)):
        return None
    broken = torch.zeros(rollout.contact_forces.shape[0], dtype=torch.bool, device=rollout.contact_forces.device)
    for leaf in leaves:
        broken |= ~torch.isfinite(leaf.detach()).flatten(1).all(dim=1)
    return broken if bool(broken.any()) else None


def _covering_blocks(leaves: list[torch.Tensor]) -> list[torch.Tensor]:
    """Tensors whose entries are exactly the entries of ``leaves``: leaves that are column blocks of one
    contiguous buffer ``(..., D)`` and tile its last axis exactly (a simulator's state entries, views of its
    ``(K, T, D)`` rows) are replaced by that buffer, so one sum checks them all; every other leaf stands for itself."""
    groups: dict[int, tuple[torch.Tensor, list[torch.Tensor]]] = {}
    for leaf in leaves:
        base = leaf._base
        groups.setdefault(id(leaf) if base is None else id(base), (leaf if base is None else base, []))[1].append(leaf)
    blocks = []
    for base, members in groups.values():
        if len(members) > 1 and base.is_contiguous() and base.ndim >= 1 and _tiles_columns(base, members):
            blocks.append(base)
        else:
            blocks.extend(members)
    return blocks


def _tiles_columns(base: torch.Tensor, members: list[torch.Tensor]) -> bool:
    """Whether ``members`` are exactly the column blocks ``base.view(rows, D)[:, a_i:b_i]`` (in any leading shape)
    of disjoint ranges that cover ``[0, D)``."""
    width = base.shape[-1]
    rows = base.numel() // width if width else 0
    spans = []
    for member in members:
        if member.dtype != base.dtype or member.ndim < 1:
            return False
        start, span = member.storage_offset() - base.storage_offset(), member.shape[-1]
        if not (0 <= start and start + span <= width and span >= 1) or (span > 1 and member.stride(-1) != 1):
            return False
        expected = width  # the leading axes must walk the rows of base in order, one row of D per step
        for size, stride in zip(reversed(member.shape[:-1]), reversed(member.stride()[:-1]), strict=True):
            if size != 1 and stride != expected:
                return False
            expected *= size
        if expected != width * rows:
            return False
        spans.append((start, start + span))
    spans.sort()
    return spans[0][0] == 0 and spans[-1][1] == width and all(a[1] == b[0] for a, b in itertools.pairwise(spans))
