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
    sim = PointRobot(K, robot_radius=0.2, randomisation=Randomisation(additive_gaussian={"robot_radius": 0.003}))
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


def test_planar_push_default_randomisation_follows_the_spec():
    from physics.planar_push import DEFAULT_RANDOMISATION as PUSH
    from physics.planar_push import PlanarPush

    sim = PlanarPush(K, "box", object_mass=2.0, object_size=(0.2, 0.1), randomisation=PUSH)
    for name in ("object_mass", "ground_friction", "robot_object_friction", "obstacle_friction"):
        ratio = sim.params[name] / sim.nominal[sim.param_names.index(name)]
        assert ratio.min() >= 0.7 and ratio.max() <= 1.3 and abs(ratio.mean().item() - 1.0) < 0.01
    for name, nominal in (("object_size_x", 0.2), ("object_size_y", 0.1)):
        noise = sim.params[name] - nominal
        assert abs(noise.std().item() - 0.002) < 1e-4 and abs(noise.mean().item()) < 1e-4
    assert torch.all(sim.params["robot_mass"] == sim.nominal[0])  # the robot itself is known


def test_real_world_clone_of_the_differential_drive_keeps_its_drive_and_is_nominal():
    from physics.diffdrive import DiffDrivePush
    from physics.planar_push import DEFAULT_RANDOMISATION as PUSH

    planner = DiffDrivePush(32, "box", boxes=[[1.0, 0.0, 0.0, 0.1, 0.5]], randomisation=PUSH)
    real = planner.clone()
    assert real.control_dim == 2 and real.constants.drive == planner.constants.drive
    assert torch.equal(real.world_params, real.nominal[None])
    assert torch.equal(real.boxes, planner.boxes)
