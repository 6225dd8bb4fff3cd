"""Newton's Warp modules compile forward-only for the batched worlds; aiflow's taped simulators keep their adjoints."""

import sys

import torch
import warp as wp
from tensordict import TensorDict

from physics.newton.compile import compile_forward_only
from physics.point_robot import PointRobot


def _options(python_module: str) -> dict:
    kernels = [v for v in vars(sys.modules[python_module]).values() if isinstance(v, wp.Kernel)]
    assert kernels, f"{python_module} defines no Warp kernel"
    return wp.get_module_options(kernels[0].module)


def test_the_solvers_modules_lose_their_backward_kernels_once():
    compile_forward_only()
    for name in (
        "newton._src.solvers.xpbd.kernels",
        "newton._src.solvers.featherstone.kernels",
        "newton._src.sim.articulation",
    ):
        assert _options(name)["enable_backward"] is False, name
    assert compile_forward_only() == 0  # nothing left to switch: a module already compiled is not marked modified


def test_a_taped_simulator_still_has_gradients_after_the_switch():
    compile_forward_only()
    assert _options("physics.point_robot")["enable_backward"] is True
    sim = PointRobot(1, circles=[[0.5, 0.0, 0.3]])
    sim.reset(TensorDict({"robot_pos": torch.zeros(2), "robot_vel": torch.zeros(2)}, batch_size=()))
    controls = torch.full((1, 5, 2), 0.3, requires_grad=True)
    sim.rollout_differentiable(controls).states["robot_pos"][:, -1].sum().backward()
    assert controls.grad is not None and torch.isfinite(controls.grad).all() and controls.grad.abs().sum() > 0
