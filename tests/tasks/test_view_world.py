"""The live view's 3-D scenes: a loaded model's visible shapes with their bodies, sizes and colours, and the
traced body points of a rollout."""

from __future__ import annotations

import math

import newton.examples
import numpy as np
import torch
from tensordict import TensorDict

from physics import ModelWorlds
from tasks._view.world import body_point, model_shapes, poses, rotate


def test_the_cartpole_urdf_gives_its_four_visible_boxes_on_their_bodies():
    sim = ModelWorlds(newton.examples.get_asset("cartpole.urdf"), 2, actuators=["slider_to_cart"], collide=False)
    shapes = model_shapes(sim.model)  # world 0 only: the second world's copies are left out
    assert [(s.kind, s.body) for s in shapes] == [("box", -1), ("box", 0), ("box", 1), ("box", 2)]
    rail, cart, pole1, _ = shapes
    np.testing.assert_allclose([rail.size, cart.size], [(0.015, 4.0, 0.015), (0.1, 0.125, 0.1)], rtol=1e-6)
    np.testing.assert_allclose(pole1.position, (0.0, 0.0, 0.47), rtol=1e-6)
    assert pole1.colour == (26, 26, 77)  # the URDF's rgba 0.1 0.1 0.3


def test_a_body_point_is_the_body_origin_plus_its_rotated_offset():
    quarter = torch.tensor([math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4)])  # 90 degrees about x
    torch.testing.assert_close(rotate(quarter, torch.tensor([0.0, 0.0, 1.0])), torch.tensor([0.0, -1.0, 0.0]))
    body_pos = torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]]).expand(5, 2, 3)
    body_quat = torch.stack([torch.tensor([0.0, 0.0, 0.0, 1.0]), quarter]).expand(5, 2, 4)
    tip = body_point(body_pos, body_quat, 1, (0.0, 0.0, 1.0))
    assert tip.shape == (5, 3)
    torch.testing.assert_close(tip[0], torch.tensor([1.0, 1.0, 3.0]))


def test_the_poses_of_the_nominal_world_follow_its_state():
    sim = ModelWorlds(newton.examples.get_asset("cartpole.urdf"), 1, actuators=["slider_to_cart"], collide=False)
    sim.reset(TensorDict({"q": torch.tensor([0.5, 0.0, 0.0])}, ()))
    rows = poses(sim.state["body_pos"], sim.state["body_quat"])
    assert rows.shape == (3, 7)
    np.testing.assert_allclose(rows[0, :3], [0.0, 0.5, 0.0], atol=1e-6)  # the cart slides along y
