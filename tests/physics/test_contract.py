"""The conformance suite of the simulator contract (:mod:`physics.protocol`), run against every simulator.

A new backend joins by adding a :class:`Case` to ``CASES``: a factory ``make(num_worlds, randomised)`` and a
few valid observed states. Every test below then runs against it: specs, reset-to-state exactness, rollout
purity, ``step`` equal to a one-step rollout, clone with nominal parameters, shapes, and bad input raising a
named ``ValueError``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import pytest
import torch
from tensordict import TensorDict

from physics.protocol import Rollout, Simulator, Step

WORLDS = 3
HORIZON = 4


@dataclass(frozen=True)
class Case:
    """``make(num_worlds, randomised) -> Simulator``; ``states()`` valid observed states (batch ``()``);
    ``control_scale`` the magnitude of the random test inputs."""

    make: Callable[[int, bool], Simulator]
    states: Callable[[], list[TensorDict]]
    control_scale: float = 1.0


def _td(**entries) -> TensorDict:
    return TensorDict({key: torch.as_tensor(value, dtype=torch.float32) for key, value in entries.items()}, ())


def _point_robot(k: int, randomised: bool) -> Simulator:
    from physics.point_robot import DEFAULT_RANDOMISATION, PointRobot

    return PointRobot(
        k, [[1.0, 0.0, 0.3]], [[0.0, -1.0, 0.0, 1.0, 0.1]], randomisation=DEFAULT_RANDOMISATION if randomised else None
    )


def _planar_push(shape: str, drive: str = "omni"):
    def make(k: int, randomised: bool) -> Simulator:
        from physics.diffdrive import DiffDrivePush
        from physics.planar_push import DEFAULT_RANDOMISATION, PlanarPush

        cls = DiffDrivePush if drive == "diff" else PlanarPush
        walls = [[0.0, 1.0, 0.0, 2.0, 0.05], [0.0, -1.0, 0.0, 2.0, 0.05]]
        return cls(
            k, shape, [[1.0, 0.6, 0.2]], walls, randomisation=DEFAULT_RANDOMISATION if randomised else None, seed=3
        )

    return make


def _push_states() -> list[TensorDict]:
    return [
        _td(robot_pos=[-0.5, 0.0], robot_yaw=[0.0], object_pos=[0.0, 0.0], object_yaw=[0.0]),
        _td(
            robot_pos=[-0.45, 0.05],
            robot_yaw=[0.3],
            robot_vel=[0.2, 0.0, 0.1],
            object_pos=[0.0, 0.7],
            object_yaw=[0.5],
            object_vel=[0.1, 0.1, 0.0],
        ),
    ]


def _two_link_arm(k: int, randomised: bool) -> Simulator:
    from physics.arm2dof import TwoLinkArm

    return TwoLinkArm(k, dt=1e-3)


def _panda(k: int, randomised: bool) -> Simulator:
    from physics.panda import PandaArm

    return PandaArm(k)


def _panda_states() -> list[TensorDict]:
    from physics.panda import READY

    ready = torch.tensor(READY, dtype=torch.float64)
    return [
        TensorDict({"q": ready}, ()),
        TensorDict({"q": ready + 0.1, "qd": torch.full((7,), 0.2, dtype=torch.float64)}, ()),
    ]


def _newton_push(k: int, randomised: bool, threads: int = 1) -> Simulator:
    from physics.newton import Box, FreeObject, NewtonWorlds, Scene
    from physics.protocol import Randomisation

    scene = Scene(table=Box((0.5, 0.0, -0.02), (0.5, 0.6, 0.02)), obj=FreeObject())
    spread = Randomisation({"object_mass": 0.3, "object_friction": 0.3, "table_friction": 0.9}, {"object_size": 0.002})
    return NewtonWorlds.threaded(k, scene, spread if randomised else None, seed=1, threads=min(threads, k))


def _newton_push_threaded(k: int, randomised: bool) -> Simulator:
    return _newton_push(k, randomised, threads=2)


def _newton_push_states() -> list[TensorDict]:
    # the stick tip 4 cm behind the box (inverse kinematics of physics/assets/panda_stick.urdf), then in contact
    behind = [0.0, -0.2232, 0.0, -2.8813, 0.0, 2.6578, 0.7854]
    box = dict(object_quat=[0.0, 0.0, 0.0, 1.0], object_pos=[0.42, 0.0, 0.05])
    return [
        _td(q=behind, **box),
        _td(q=behind, qd=[0.0, 0.3, 0.0, 0.1, 0.0, 0.0, 0.0], object_vel=[0.1, 0.0, 0.0, 0.0, 0.0, 0.1], **box),
    ]


def _newton_gripper(k: int, randomised: bool, threads: int = 1) -> Simulator:
    from physics.newton import Box
    from physics.newton.gripper import GripperScene, GripperWorlds
    from physics.protocol import Randomisation

    scene = GripperScene(table=Box((0.5, 0.0, -0.02), (0.4, 0.5, 0.02)), obstacles=(Box((0.5, -0.2, 0.03),
                         (0.03, 0.03, 0.03)),))  # fmt: skip
    spread = Randomisation({"object_mass": 0.3, "object_friction": 0.3})
    return GripperWorlds.threaded(k, scene, spread if randomised else None, seed=1, threads=min(threads, k))


def _newton_gripper_threaded(k: int, randomised: bool) -> Simulator:
    return _newton_gripper(k, randomised, threads=2)


def _newton_gripper_states() -> list[TensorDict]:
    # the fingertip centre at the cube's centre, fingers open; then holding it (grasp pose in the hand frame)
    at_cube = [0.2349, 0.4741, -0.0316, -2.3320, 0.0440, 2.8054, 1.1559, 0.04, 0.04]
    cube = dict(object_quat=[0.0, 0.0, 0.0, 1.0], object_pos=[0.5, 0.1, 0.03])
    held = [1.0, 0.0, 0.0, 0.21, 0.0, 0.0, 0.0, 1.0]
    closed = [*at_cube[:7], 0.03, 0.03]
    return [_td(q=at_cube, **cube), _td(q=closed, qd=[0.0, 0.3, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0], grasp=held, **cube)]


def _model_cartpole(k: int, randomised: bool) -> Simulator:
    import newton.examples

    from physics.newton.model import ModelWorlds
    from physics.protocol import Randomisation

    spread = Randomisation({"mass": 0.3, "friction": 0.3}) if randomised else None
    return ModelWorlds(newton.examples.get_asset("cartpole.urdf"), k, actuators=["slider_to_cart"], collide=False,
                       randomisation=spread, seed=1)  # fmt: skip


def _model_cartpole_states() -> list[TensorDict]:
    return [_td(q=[0.0, math.pi, 0.0]), _td(q=[0.3, 2.5, -0.4], qd=[0.5, 1.0, -2.0])]


def _model_quadruped(k: int, randomised: bool) -> Simulator:
    import newton.examples

    from physics.newton.model import ModelWorlds
    from physics.protocol import Randomisation

    feet = {"feet": ("LF_SHANK", "RF_SHANK", "LH_SHANK", "RH_SHANK"), "base": ("base",)}
    spread = Randomisation({"mass": 0.3, "friction": 0.3}) if randomised else None
    return ModelWorlds(newton.examples.get_asset("quadruped.urdf"), k, floating=True, ground=True,
                       contact_groups=feet, randomisation=spread, seed=1)  # fmt: skip


def _model_quadruped_states() -> list[TensorDict]:
    legs = [0.2, 0.4, -0.6, -0.2, -0.4, 0.6, -0.2, 0.4, -0.6, 0.2, -0.4, 0.6]
    # in the air, then with the shanks at the ground and moving
    return [
        _td(q=[0.0, 0.0, 0.7, 0.0, 0.0, 0.0, 1.0, *legs]),
        _td(q=[0.1, 0.0, 0.45, 0.0, 0.0, 0.0, 1.0, *legs], qd=[0.1, 0.0, -0.2, 0.0, 0.0, 0.1] + [0.0] * 12),
    ]


CASES: dict[str, Case] = {
    "point_robot": Case(
        _point_robot,
        lambda: [_td(robot_pos=[0.0, 0.0]), _td(robot_pos=[0.55, 0.1], robot_vel=[0.5, -0.2])],
    ),
    "planar_push_box": Case(_planar_push("box"), _push_states),
    "planar_push_sphere": Case(_planar_push("sphere"), _push_states),
    "diffdrive_push": Case(_planar_push("box", "diff"), _push_states),
    "two_link_arm": Case(
        _two_link_arm,
        lambda: [
            TensorDict({"q": torch.tensor([-math.pi / 2, 0.0], dtype=torch.float64)}, ()),
            TensorDict({"q": torch.tensor([0.3, 0.2], dtype=torch.float64), "qd": torch.tensor([0.1, -0.1])}, ()),
        ],
        control_scale=5.0,
    ),
    "panda": Case(_panda, _panda_states, control_scale=2.0),
    "newton_push": Case(_newton_push, _newton_push_states, control_scale=0.3),
    "newton_gripper": Case(_newton_gripper, _newton_gripper_states, control_scale=0.1),
    # the same worlds as two models on two threads (physics.newton.split)
    "newton_push_threaded": Case(_newton_push_threaded, _newton_push_states, control_scale=0.3),
    "newton_gripper_threaded": Case(_newton_gripper_threaded, _newton_gripper_states, control_scale=0.1),
    # any URDF / MJCF file (physics.newton.model): Newton's own example models, as they ship
    "model_cartpole": Case(_model_cartpole, _model_cartpole_states, control_scale=20.0),
    "model_quadruped": Case(_model_quadruped, _model_quadruped_states, control_scale=10.0),
}

_built: dict[tuple[str, int, bool], Simulator] = {}


def build(name: str, num_worlds: int = WORLDS, randomised: bool = True) -> Simulator:
    """One simulator per (case, K, randomised), reused across tests (kernels and Newton models build once)."""
    key = (name, num_worlds, randomised)
    if key not in _built:
        _built[key] = CASES[name].make(num_worlds, randomised)
    return _built[key]


def controls_for(sim: Simulator, name: str, horizon: int = HORIZON, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    lower, upper = sim.control_spec.bounds(torch.float64)
    scale = CASES[name].control_scale
    u = scale * torch.randn(sim.num_worlds, horizon, sim.control_dim, generator=generator, dtype=torch.float64)
    return u.clamp(lower, upper).to(sim.state_spec.dtype)


def assert_states_equal(actual: TensorDict, expected: TensorDict, keys, exact: bool = True) -> None:
    for key in keys:
        a, e = actual[key], expected[key].to(actual[key].dtype)
        if exact:
            assert torch.equal(a, e.expand_as(a)), f"state[{key!r}] differs"
        else:
            torch.testing.assert_close(a, e.expand_as(a), msg=f"state[{key!r}] differs")


names = pytest.mark.parametrize("name", list(CASES))


@names
def test_specs_describe_the_simulator(name):
    sim = build(name)
    assert isinstance(sim, Simulator)
    assert sim.control_dim == sim.control_spec.dim == len(sim.control_spec.names) >= 1
    lower, upper = sim.control_spec.bounds()
    assert torch.all(lower <= upper)
    assert all(isinstance(group, str) for group in sim.contact_groups)
    assert len(set(sim.contact_groups)) == len(sim.contact_groups)
    assert sim.dt > 0
    sim.reset(CASES[name].states()[0])
    state = sim.state
    assert state.batch_size == torch.Size([WORLDS])
    for key, shape in sim.state_spec.entries:
        assert tuple(state[key].shape) == (WORLDS, *shape) and state[key].dtype == sim.state_spec.dtype


@names
def test_rollout_has_the_declared_shapes(name):
    sim = build(name)
    sim.reset(CASES[name].states()[0])
    out = sim.rollout(controls_for(sim, name))
    assert isinstance(out, Rollout)
    assert out.states.batch_size == torch.Size([WORLDS, HORIZON])
    for key, shape in sim.state_spec.entries:
        assert tuple(out.states[key].shape) == (WORLDS, HORIZON, *shape)
    assert tuple(out.contact_forces.shape) == (WORLDS, HORIZON, len(sim.contact_groups))
    assert bool(torch.isfinite(out.contact_forces).all()) and bool((out.contact_forces >= 0).all())


@names
def test_reset_sets_every_world_to_the_observed_state(name):
    sim = build(name)
    keys = sim.state_spec.keys
    for observed in CASES[name].states():
        sim.reset(observed)
        state = sim.state
        for key in keys:
            expected = observed[key] if key in observed.keys() else torch.zeros(sim.state_spec.shape(key))
            expected = sim.state_spec.round_trip(expected)
            assert torch.equal(state[key], expected.expand_as(state[key])), key
    # a batch (K,) state sets each world to its own row
    full = CASES[name].states()[1].expand(WORLDS).clone()
    for key in full.keys():
        offset = 0.01 * torch.arange(WORLDS, dtype=full[key].dtype).reshape(WORLDS, *([1] * (full[key].dim() - 1)))
        full.set(key, full[key] + offset)
    sim.reset(full)
    assert_states_equal(sim.state, full.apply(sim.state_spec.round_trip), full.keys())


@names
def test_rollout_is_pure(name):
    sim = build(name)
    sim.reset(CASES[name].states()[1])
    before = sim.state
    controls = controls_for(sim, name, seed=1)
    first = sim.rollout(controls)
    assert_states_equal(sim.state, before, sim.state_spec.keys)
    second = sim.rollout(controls)
    assert_states_equal(second.states, first.states, first.states.keys())
    assert torch.equal(second.contact_forces, first.contact_forces)


@names
def test_step_equals_a_one_step_rollout(name):
    sim = build(name)
    sim.reset(CASES[name].states()[1])
    controls = controls_for(sim, name, horizon=1, seed=2)
    expected = sim.rollout(controls)
    result = sim.step(controls[:, 0])
    assert isinstance(result, Step)
    state, forces = result
    assert state.batch_size == torch.Size([WORLDS])
    assert_states_equal(state, expected.states[:, 0], sim.state_spec.keys)
    assert torch.equal(forces, expected.contact_forces[:, 0])
    assert_states_equal(sim.state, state, sim.state_spec.keys)


@names
def test_steps_continue_from_the_stepped_state(name):
    sim = build(name)
    sim.reset(CASES[name].states()[0])
    controls = controls_for(sim, name, horizon=3, seed=3)
    expected = sim.rollout(controls)
    for t in range(3):
        state, forces = sim.step(controls[:, t])
    assert_states_equal(state, expected.states[:, -1], sim.state_spec.keys, exact=False)
    torch.testing.assert_close(forces, expected.contact_forces[:, -1])


@names
def test_clone_is_a_nominal_world_of_the_same_scene(name):
    planner, nominal = build(name, randomised=True), build(name, randomised=False)
    real = planner.clone()
    assert real.num_worlds == 1 and type(real) is type(planner) and real.dt == planner.dt
    assert real.control_spec == planner.control_spec and real.contact_groups == planner.contact_groups
    observed = CASES[name].states()[1]
    real.reset(observed)
    nominal.reset(observed)
    control = controls_for(nominal, name, horizon=1, seed=4)[0, 0]
    state, forces = real.step(control)
    assert state.batch_size == torch.Size([]) and tuple(forces.shape) == (len(real.contact_groups),)
    reference_state, reference_forces = nominal.step(control.expand(WORLDS, -1).contiguous())
    assert_states_equal(state, reference_state[0], real.state_spec.keys, exact=False)
    torch.testing.assert_close(forces, reference_forces[0])
    more = planner.clone(num_worlds=2)
    assert more.num_worlds == 2


@names
@pytest.mark.parametrize(
    "bad, match",
    [
        (lambda sim: torch.zeros(sim.num_worlds + 1, 2, sim.control_dim), "controls: expected shape"),
        (lambda sim: torch.zeros(sim.num_worlds, 2, sim.control_dim + 1), "controls: expected shape"),
        (lambda sim: torch.zeros(sim.num_worlds, sim.control_dim), "controls: expected shape"),
        (lambda sim: torch.zeros(sim.num_worlds, 0, sim.control_dim), "controls: expected a horizon"),
        (lambda sim: torch.full((sim.num_worlds, 2, sim.control_dim), math.nan), "controls: contains NaN"),
        (lambda sim: torch.full((sim.num_worlds, 2, sim.control_dim), math.inf), "controls: contains NaN"),
        (lambda sim: [[0.0]], "controls: expected a torch.Tensor"),
    ],
)
def test_bad_controls_raise_a_named_error(name, bad, match):
    sim = build(name)
    sim.reset(CASES[name].states()[0])
    with pytest.raises(ValueError, match=match):
        sim.rollout(bad(sim))


@names
def test_bad_step_input_raises_a_named_error(name):
    sim = build(name)
    sim.reset(CASES[name].states()[0])
    before = sim.state
    with pytest.raises(ValueError, match="control: expected shape"):
        sim.step(torch.zeros(sim.control_dim))
    with pytest.raises(ValueError, match="control: contains NaN"):
        sim.step(torch.full((sim.num_worlds, sim.control_dim), math.nan))
    assert_states_equal(sim.state, before, sim.state_spec.keys)


@names
def test_bad_states_raise_a_named_error(name):
    sim = build(name)
    good = CASES[name].states()[1]
    key, shape = sim.state_spec.entries[0]
    with pytest.raises(ValueError, match="state: missing keys"):
        sim.reset(good.exclude(key))
    wrong = good.clone()
    wrong.set(key, torch.zeros(*shape, 2, dtype=good[key].dtype) if shape else torch.zeros(2))
    with pytest.raises(ValueError, match=f"state\\['{key}'\\]: expected shape"):
        sim.reset(wrong)
    nan = good.clone()
    nan.set(key, torch.full(shape, math.nan, dtype=good[key].dtype))
    with pytest.raises(ValueError, match="NaN"):
        sim.reset(nan)
    with pytest.raises(ValueError, match="state"):
        sim.reset([0.0, 1.0])
    many = good.expand(WORLDS + 1).clone()
    with pytest.raises(ValueError, match="expected shape"):
        sim.reset(many)
