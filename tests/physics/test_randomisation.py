import math

import pytest
import torch

from physics.point_robot import DEFAULT_RANDOMISATION, PointRobot
from physics.simulator import Randomisation

K = 20000


def test_relative_uniform_randomisation_has_the_spec_range_and_moments():
    sim = PointRobot(K, robot_mass=2.0, obstacle_friction=0.5, randomisation=DEFAULT_RANDOMISATION)
    for name, nominal in (("robot_mass", 2.0), ("obstacle_friction", 0.5)):
        values = sim.params[name]
        assert values.min() >= 0.7 * nominal and values.max() <= 1.3 * nominal
        assert abs(values.mean().item() / nominal - 1.0) < 0.01
        assert abs(values.std().item() / nominal - 0.3 / math.sqrt(3.0)) < 0.005


def test_additive_gaussian_size_noise_has_the_requested_std():
    sim = PointRobot(
        K, robot_radius=0.2, randomisation=Randomisation(additive_gaussian={"robot_radius": 0.003})
    )
    radius = sim.params["robot_radius"]
    assert abs(radius.mean().item() - 0.2) < 1e-4
    assert abs(radius.std().item() - 0.003) < 1e-4


def test_resample_draws_new_parameters():
    sim = PointRobot(64, randomisation=DEFAULT_RANDOMISATION)
    before = sim.world_params.clone()
    sim.resample()
    assert not torch.equal(before, sim.world_params)


def test_same_seed_gives_the_same_worlds():
    a = PointRobot(64, randomisation=DEFAULT_RANDOMISATION, seed=7)
    b = PointRobot(64, randomisation=DEFAULT_RANDOMISATION, seed=7)
    assert torch.equal(a.world_params, b.world_params)


def test_without_randomisation_every_world_is_nominal():
    sim = PointRobot(8, robot_mass=3.0)
    assert torch.all(sim.params["robot_mass"] == 3.0)


def test_randomisation_of_unknown_parameter_is_rejected():
    with pytest.raises(ValueError, match="unknown parameter"):
        PointRobot(2, randomisation=Randomisation(relative_uniform={"wheel_mass": 0.3}))


def test_relative_spread_of_one_or_more_is_rejected():
    with pytest.raises(ValueError, match="robot_mass"):
        PointRobot(2, randomisation=Randomisation(relative_uniform={"robot_mass": 1.0}))
