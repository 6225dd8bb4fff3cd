"""The grasp model of :mod:`physics.newton.gripper`: the fingers stop on the cube, it is carried while held and
released when the hand opens; closed fingers moved onto a cube do not grasp it."""

import pytest
import torch
from tensordict import TensorDict

from physics.newton import Box
from physics.newton.gripper import GripperScene, GripperWorlds

AT_CUBE = [0.2349, 0.4741, -0.0316, -2.3320, 0.0440, 2.8054, 1.1559]  # fingertip centre at (0.5, 0.1, 0.03)
CUBE = (0.5, 0.1, 0.03)


@pytest.fixture(scope="module")
def sim():
    return GripperWorlds(2, GripperScene(table=Box((0.5, 0.0, -0.02), (0.4, 0.5, 0.02))))


def _reset(sim, fingers):
    q = torch.tensor([AT_CUBE + [fingers, fingers]] * 2)
    sim.reset(TensorDict({"q": q, "object_pos": torch.tensor([CUBE] * 2),
                          "object_quat": torch.tensor([[0.0, 0.0, 0.0, 1.0]] * 2)}, batch_size=(2,)))  # fmt: skip


def _run(sim, steps, joint=None, opening=0.0):
    control = torch.zeros(2, 8)
    control[:, 7] = opening
    if joint is not None:
        control[:, joint[0]] = joint[1]
    for _ in range(steps):
        state, _ = sim.step(control)
    return state


def test_closing_on_the_cube_stops_at_its_width_and_holds_it(sim):
    _reset(sim, 0.04)
    state = _run(sim, 10, opening=-0.1)
    assert torch.allclose(state["q"][:, -2:].sum(-1), torch.full((2,), 0.06), atol=1e-5)
    assert bool((state["grasp"][:, 0] == 1).all())


def test_a_held_cube_moves_with_the_hand_and_drops_when_it_opens(sim):
    _reset(sim, 0.04)
    _run(sim, 10, opening=-0.1)
    lifted = _run(sim, 10, joint=(3, 0.3))  # joint 4 unbends: the hand rises
    assert torch.allclose(lifted["object_pos"], lifted["ee_pos"], atol=1e-4)
    assert float(lifted["object_pos"][0, 2]) > CUBE[2] + 0.02
    opened = _run(sim, 3, opening=0.1)
    assert bool((opened["grasp"][:, 0] == 0).all())
    fallen = _run(sim, 15)
    assert float(fallen["object_pos"][0, 2]) < float(lifted["object_pos"][0, 2]) - 0.01


def test_closed_fingers_moved_onto_the_cube_do_not_grasp_it(sim):
    _reset(sim, 0.0)
    state = _run(sim, 5, opening=-0.1)
    assert bool((state["grasp"][:, 0] == 0).all())
    assert float(state["q"][0, -2:].sum()) == pytest.approx(0.0, abs=1e-6)


#: cube B (static, 0.06 m) and the stacked centre of a cube on it
CUBE_B = (0.5, -0.15, 0.03)
STACKED = (0.5, -0.15, 0.09)


@pytest.fixture(scope="module")
def stack():
    from physics.newton.gripper import GRIPPER_ROBOT
    from physics.newton.kinematics import ArmKinematics

    table = Box((0.5, 0.0, -0.02), (0.4, 0.5, 0.02), friction=0.5)
    # 4 XPBD sub-steps per 0.04 s (the stacking task's real worlds): with 2, the cube tilted by 0.03 rad popped out
    # of its edge contact and still moved at 0.6 m/s 0.6 s after the release
    scene = GripperScene(table=table, obstacles=(Box(CUBE_B, (0.03, 0.03, 0.03), friction=0.6),), substeps=4)
    return GripperWorlds(3, scene), ArmKinematics(GRIPPER_ROBOT)


@pytest.mark.parametrize("height", [0.03, 0.02, 0.01])
def test_a_cube_released_above_cube_b_rests_on_it_within_half_a_second(stack, height):
    # the place skill's release: the hand still, its fingers opening at the full rate from the cube's width. Held
    # `height` above the stacked pose (0.02 +- 0.01 m: the pre-place pose within its observer's tolerance), upright or
    # tilted by 0.03 / 0.1 rad (within the pre-place observer's orientation tolerance), the cube falls from rest
    # (the release zeroes its twist) and lies still on B, not thrown off it
    sim, kinematics = stack
    tip = torch.tensor([[STACKED[0], STACKED[1], STACKED[2] + height]])
    arm = kinematics.solve(tip)[0].float()
    q = torch.cat([arm, torch.tensor([0.031, 0.031])]).expand(3, 9)
    tilts = torch.tensor([0.0, 0.03, 0.1])
    tilted = torch.stack([(tilts / 2).sin(), torch.zeros(3), torch.zeros(3), (tilts / 2).cos()], -1)
    sim.reset(TensorDict({"q": q, "object_pos": tip.expand(3, 3), "object_quat": tilted}, batch_size=(3,)))
    held = _step(sim, 1, opening=-0.1)
    assert bool((held["grasp"][:, 0] == 1).all())
    released = _step(sim, 3, opening=0.1)
    assert bool((released["grasp"][:, 0] == 0).all())
    path = [_step(sim, 1) for _ in range(12)]  # 0.48 s after the release
    rest = path[-1]
    assert float((rest["object_pos"] - torch.tensor(STACKED)).norm(dim=-1).max()) < 0.005
    assert float((path[-1]["object_pos"] - path[-6]["object_pos"]).norm(dim=-1).max()) < 1e-3  # the last 0.2 s
    assert float(rest["object_vel"].norm(dim=-1).max()) < 0.01


def _step(sim, steps, opening=0.0):
    control = torch.zeros(sim.num_worlds, 8)
    control[:, 7] = opening
    for _ in range(steps):
        state, _ = sim.step(control)
    return state
