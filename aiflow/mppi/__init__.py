"""MPPI with torch-callable or batched-simulator models: samplers, temperature adaptation, costs, controller.

Quick start (three lines, as with pytorch_mppi)::

    from aiflow.mppi import MPPI
    ctrl = MPPI(dynamics, running_cost, control_dim=1, noise_sigma=1.0, num_samples=500, horizon=20)
    u = ctrl.command(x)
"""

from aiflow.mppi.costs import (
    CircleClearance,
    ContactForce,
    ControlEffort,
    CostStack,
    CostTerm,
    Distance,
    GoalTerm,
    OrientationToGoal,
    PositionToGoal,
    PushAlignment,
    Residual,
    ResidualCost,
    RobotToObject,
    WeightedCost,
    push_cost,
    wrap_angle,
)
from aiflow.mppi.m3p2i import M3P2I, Mode
from aiflow.mppi.models import CallableModel, SimulatorModel
from aiflow.mppi.mppi import MPPI
from aiflow.mppi.samplers import GaussianSampler, HaltonSplineSampler, halton, natural_cubic_spline_basis
from aiflow.mppi.stages import (
    adapt_temperature,
    best_sample,
    control_cost,
    discounted_costs,
    finite_costs,
    sample_controls,
    shift_plan,
    weighted_plan,
)
from aiflow.mppi.temperature import (
    adapt_temperature_bisection,
    adapt_temperature_multiplicative,
    effective_sample_size,
    importance_weights,
    log_normaliser,
)

__all__ = [
    "MPPI",
    "M3P2I",
    "Mode",
    "CallableModel",
    "SimulatorModel",
    "GaussianSampler",
    "HaltonSplineSampler",
    "halton",
    "natural_cubic_spline_basis",
    "importance_weights",
    "effective_sample_size",
    "log_normaliser",
    "adapt_temperature_bisection",
    "adapt_temperature_multiplicative",
    "sample_controls",
    "discounted_costs",
    "control_cost",
    "adapt_temperature",
    "weighted_plan",
    "finite_costs",
    "best_sample",
    "shift_plan",
    "CostTerm",
    "GoalTerm",
    "WeightedCost",
    "CostStack",
    "Distance",
    "PositionToGoal",
    "OrientationToGoal",
    "RobotToObject",
    "PushAlignment",
    "CircleClearance",
    "ContactForce",
    "ControlEffort",
    "push_cost",
    "wrap_angle",
    "Residual",
    "ResidualCost",
]
