"""The one protocol every batched simulator of ``physics/`` follows.

Data-oriented split (as in Newton / Warp): a simulator owns its *model* (parameters that do not change during
a rollout: masses, frictions, sizes, possibly randomised per world), is *reset* to one observed state, and
*rolls out* a batch of K input sequences over T steps in one call.

Shapes: K worlds (samples), T steps, ``state_dim`` / ``control_dim`` as declared by the simulator.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch
from tensordict import TensorDict


@dataclass
class Rollout:
    """Result of :meth:`BatchedSimulator.rollout`.

    Attributes
    ----------
    states : TensorDict
        batch_size ``(K, T)``; named entries such as ``"robot_pos"`` ``(K, T, 2)``. The state *after* each
        step.
    contact_forces : torch.Tensor
        ``(K, T, C)`` magnitude of the contact force on each of C contact groups (e.g. obstacles) per step.
    """

    states: TensorDict
    contact_forces: torch.Tensor


@runtime_checkable
class BatchedSimulator(Protocol):
    """Reset K worlds to one observed state, roll out K input sequences, report states and contact forces."""

    num_worlds: int
    control_dim: int
    dt: float
    device: str

    def reset(self, state: TensorDict) -> None:
        """Set every world to the observed ``state`` (batch_size ``()``: one state broadcast to all
        worlds)."""
        ...

    def rollout(self, controls: torch.Tensor) -> Rollout:
        """Apply ``controls`` ``(K, T, control_dim)`` from the reset state; return the rollout."""
        ...
