"""The sized collision pipeline of the Newton worlds: the shape pairs each task keeps, the contact forces and
states its costs read unchanged by the pairs it drops, worlds split over threads bit-identical to one model, and
no deprecation warning from Newton or Warp."""

from __future__ import annotations

import warnings
from dataclasses import replace

import pytest
import torch
from tensordict import TensorDict

from physics.newton import Box, FreeObject, NewtonWorlds, Scene, Sphere
from physics.newton.worlds import CONTACT_PAIRS, KIND_NAMES
from physics.protocol import Randomisation

TABLE = Box((0.5, 0.0, -0.02), (0.5, 0.6, 0.02))
BEHIND = [0.0, -0.2232, 0.0, -2.8813, 0.0, 2.6578, 0.7854]  # stick tip at (0.35, 0, 0.05), pointing down
SPREAD = Randomisation({"object_mass": 0.3, "object_friction": 0.3, "table_friction": 0.9}, {"object_size": 0.002})


def _kinds(sim: NewtonWorlds) -> list[set[str]]:
    """The kind pair of every kept shape pair of world 0, as ``{"object", "table"}`` sets."""
    names = {kind: name for name, kind in KIND_NAMES.items()}
    kinds = sim._shape_kind.numpy()
    pairs = sim.shape_pairs.numpy()
    return [{names[int(kinds[a])], names[int(kinds[b])]} for a, b in pairs if b < sim.shapes_per_world]


def _fixed_controls(k: int, horizon: int, scale: float = 0.4, m: int = 7) -> torch.Tensor:
    return scale * torch.randn(k, horizon, m, generator=torch.Generator().manual_seed(5))


def _push_state(k: int) -> TensorDict:
    return TensorDict(
        {
            "q": torch.tensor(BEHIND).expand(k, 7),
            "object_pos": torch.tensor([0.42, 0.0, 0.05]).expand(k, 3),
            "object_quat": torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(k, 4),
        },
        (k,),
    )


def test_each_arm_task_keeps_only_the_pairs_it_can_use():
    from tasks.arm_push import PLANNER_SCENE

    push = NewtonWorlds(2, PLANNER_SCENE)
    kept = _kinds(push)
    assert kept and all(pair in ({"object", "table"}, {"object", "robot"}) for pair in kept)
    assert {"object", "table"} in kept and {"robot", "table"} not in kept
    # the full set, for comparison: the links against the table too
    assert {"robot", "table"} in _kinds(NewtonWorlds(1, replace(PLANNER_SCENE, contact_pairs=CONTACT_PAIRS)))
    spheres = Scene(obstacles=(Sphere((0.5, 0.0, 0.4), 0.05),), contact_pairs=("robot-obstacles",))
    assert all(pair == {"robot", "obstacles"} for pair in _kinds(NewtonWorlds(1, spheres)))


def test_pair_lists_repeat_per_world_with_the_world_offset():
    sim = NewtonWorlds(3, Scene(table=TABLE, obj=FreeObject(), contact_pairs=("object-table",)))
    pairs = sim.shape_pairs.numpy()
    assert pairs.shape == (3, 2)
    assert (pairs[1:] - pairs[:-1] == sim.shapes_per_world).all()


def test_unknown_contact_pairs_and_bad_pipeline_settings_are_refused():
    with pytest.raises(ValueError, match="contact_pairs"):
        Scene(contact_pairs=("object-floor",))
    with pytest.raises(ValueError, match="contact_pairs"):
        Scene(contact_pairs="object-table")
    with pytest.raises(ValueError, match="contact_gap"):
        Scene(contact_gap=-0.01)
    with pytest.raises(ValueError, match="iterations"):
        Scene(iterations=0)


def test_dropping_the_link_table_pairs_leaves_the_push_unchanged():
    """arm-push's cost reads states only: without the link-table pairs they are bit-identical."""
    from tasks.arm_push import PLANNER_SCENE

    full = NewtonWorlds(4, replace(PLANNER_SCENE, contact_pairs=CONTACT_PAIRS), SPREAD, seed=2)
    kept = NewtonWorlds(4, PLANNER_SCENE, SPREAD, seed=2)
    controls = _fixed_controls(4, 10)
    results = []
    for sim in (full, kept):
        sim.reset(_push_state(4))
        results.append(sim.rollout(controls))
    for key in results[0].states.keys():
        assert torch.equal(results[0].states[key], results[1].states[key]), key
    assert float(results[0].states["object_pos"][..., 0].max()) > 0.425  # the stick reached the box


def test_the_contact_forces_the_costs_read_are_unchanged_on_a_fixed_trajectory():
    """whole-body pick reads the links' force ("robot": table and cube), motion planning the obstacles' force:
    the same with every pair as with the pairs the task keeps."""
    from tasks.whole_body_pick import ROBOT

    sphere = (Sphere((0.45, 0.0, 0.35), 0.08),)
    scenes = {
        "robot": Scene(
            robot=ROBOT, table=TABLE, obj=FreeObject(), contact_pairs=("object-table", "object-robot", "robot-table")
        ),  # fmt: skip
        "obstacles": Scene(robot=ROBOT, obstacles=sphere, substeps=1, contact_pairs=("robot-obstacles",)),
    }
    for group, scene in scenes.items():
        full = NewtonWorlds(3, replace(scene, contact_pairs=CONTACT_PAIRS))
        kept = NewtonWorlds(3, scene)
        controls = _fixed_controls(3, 12, 1.0, full.control_dim)
        forces = []
        for sim in (full, kept):
            state = sim.state.clone()
            sim.reset(state)
            forces.append(sim.rollout(controls).contact_forces[..., sim.contact_group_indices([group])[0]])
        assert torch.equal(forces[0], forces[1]), group
        assert float(forces[0].max()) > 0, f"{group}: the fixed trajectory makes contact"


@pytest.mark.parametrize("gripper", [False, True])
def test_worlds_split_over_threads_are_bit_identical_to_one_model(gripper):
    if gripper:
        from physics.newton.gripper import GripperScene, GripperWorlds

        cls, scene = GripperWorlds, GripperScene(table=TABLE)
        spread = Randomisation({"object_mass": 0.3, "object_friction": 0.3})
    else:
        cls, scene, spread = NewtonWorlds, Scene(table=TABLE, obj=FreeObject()), SPREAD
    one = cls(5, scene, spread, seed=4)
    split = cls.threaded(5, scene, spread, seed=4, threads=2)
    assert split.threads == 2 and [part.num_worlds for part in split.parts] == [3, 2]
    for name, value in one.parameters.items():
        assert torch.equal(value, split.parameters[name]), name
    state = one.state
    if not gripper:
        state = _push_state(5)
    one.reset(state)
    split.reset(state)
    m = one.control_dim
    controls = 0.3 * torch.randn(5, 6, m, generator=torch.Generator().manual_seed(1))
    if gripper:
        behaviour = torch.tensor([1.0, -1.0, 0.0, 1.0, -1.0])
        one.set_behaviour("gripper", behaviour)
        split.set_behaviour("gripper", behaviour)
    a, b = one.rollout(controls), split.rollout(controls)
    for key in a.states.keys():
        assert torch.equal(a.states[key], b.states[key]), key
    assert torch.equal(a.contact_forces, b.contact_forces)
    stepped = one.step(controls[:, 0]), split.step(controls[:, 0])
    for key in stepped[0].state.keys():
        assert torch.equal(stepped[0].state[key], stepped[1].state[key]), key
    assert torch.equal(one.state["q"], split.state["q"])


def test_split_worlds_place_obstacles_per_chunk():
    scene = Scene(obstacles=(Sphere((0.5, 0.0, 0.4), 0.05),), contact_pairs=("robot-obstacles",))
    one, split = NewtonWorlds(4, scene), NewtonWorlds.threaded(4, scene, threads=2)
    positions = torch.tensor([[[0.45, 0.0, 0.35]], [[0.0, 0.6, 0.4]], [[0.45, 0.0, 0.35]], [[0.0, -0.6, 0.4]]])
    controls = _fixed_controls(4, 5, 0.5)
    for sim in (one, split):
        sim.place_obstacles(positions, torch.full((4, 1), 0.08))
    assert torch.equal(one.rollout(controls).contact_forces, split.rollout(controls).contact_forces)


def test_threads_must_fit_the_worlds():
    with pytest.raises(ValueError, match="threads"):
        NewtonWorlds.threaded(2, Scene(), threads=3)


def test_building_and_stepping_the_worlds_warns_of_nothing():
    """No deprecation (or other) warning from Newton or Warp: the collision pipeline is configured explicitly."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sim = NewtonWorlds(2, Scene(table=TABLE, obj=FreeObject(), obstacles=(Box((0.7, 0.3, 0.05), (0.05,) * 3),)))
        sim.reset(_push_state(2))
        sim.rollout(_fixed_controls(2, 2))
    messages = [f"{w.category.__name__}: {w.message}" for w in caught]
    assert not messages, messages
