"""Behaviour of the URDF / MJCF loader beyond the contract (tests/physics/test_contract.py runs that on Newton's
cartpole.urdf and quadruped.urdf): the file's actuators and names, bad files failing at once with the path and the
reason, contact groups by body name, per-world masses, the captured graph equal to plain launches."""

from __future__ import annotations

import math
import os

import newton.examples
import pytest
import torch
import warp as wp
from tensordict import TensorDict

from physics.newton.model import Actuator, ModelWorlds
from physics.protocol import Randomisation

CARTPOLE = newton.examples.get_asset("cartpole.urdf")
QUADRUPED = newton.examples.get_asset("quadruped.urdf")
ANT = newton.examples.get_asset("nv_ant.xml")


def cartpole(k: int = 2, **options) -> ModelWorlds:
    return ModelWorlds(CARTPOLE, k, actuators=["slider_to_cart"], collide=False, **options)


def test_urdf_inputs_are_its_joints_with_an_effort_limit():
    sim = ModelWorlds(CARTPOLE, 1, collide=False)
    assert sim.control_spec.names == ("slider_to_cart", "cart_to_pole1", "pole1_to_pole2")
    assert sim.control_spec.lower == (-1000.0,) * 3 and sim.control_spec.upper == (1000.0,) * 3
    assert sim.body_names == ("cart", "pole1", "pole2")


def test_mjcf_inputs_are_its_actuator_block():
    sim = ModelWorlds(ANT, 1, ground=True, ignore=("floor",), capture=False)
    assert sim.control_spec.names[:2] == ("hip_4", "ankle_4") and sim.control_dim == 8
    assert sim.control_spec.lower == (-1.0,) * 8
    assert {a.gear for a in sim.actuators} == {15.0}
    assert sim.coordinates("root") == slice(0, 7) and sim.velocities("root") == slice(0, 6)


def test_a_cart_force_moves_the_cart_between_the_rigid_and_the_free_limits():
    sim = cartpole(1, dt=0.01, substeps=1)
    sim.reset(TensorDict({"q": torch.tensor([0.0, 0.0, 0.0])}, ()))
    state, _ = sim.step(torch.tensor([15.0]))
    # from rest: F dt / (cart 1 kg + poles 0.5 kg) if the poles moved with the cart, F dt / 1 kg if they did not
    # move at all; hinged poles lie between
    assert 15.0 * 0.01 / 1.5 < float(state["qd"][0]) < 15.0 * 0.01 / 1.0
    assert float(state["qd"][1]) != 0.0


def test_position_actuator_holds_its_target():
    servo = Actuator("slider_to_cart", "position", kp=400.0, kv=40.0, lower=-1, upper=1)
    sim = ModelWorlds(CARTPOLE, 1, collide=False, dt=0.02, substeps=4, actuators=[servo])
    sim.reset(TensorDict({"q": torch.tensor([0.0, 0.0, 0.0])}, ()))
    out = sim.rollout(torch.full((1, 100, 1), 0.5))
    assert float(out.states["q"][0, -1, 0]) == pytest.approx(0.5, abs=0.05)


def _written(name: str, content: bytes):
    def make(folder):
        path = folder / name
        path.write_bytes(content)
        return path

    return make


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda folder: folder / "missing.urdf", "missing.urdf: no such file"),
        (lambda folder: folder, "not a file"),
        (_written("model.obj", b""), "expected a URDF"),
        (_written("broken.urdf", b"<robot><link"), "not valid XML"),
        (_written("wrong.urdf", b"<mujoco/>"), "expected a <robot>"),
        (_written("binary.urdf", b"\xff\xfe\x00"), "cannot be read"),
    ],
)
def test_a_bad_model_file_fails_with_its_path_and_the_reason(tmp_path, make, match):
    path = make(tmp_path)
    with pytest.raises(ValueError, match=match) as error:
        ModelWorlds(path, 1)
    assert str(path) in str(error.value)


def test_an_unreadable_model_file_fails_with_its_path(tmp_path):
    path = tmp_path / "secret.urdf"
    path.write_text(open(CARTPOLE).read())
    path.chmod(0)
    if os.access(path, os.R_OK):  # running as root: every file is readable
        pytest.skip("the file stays readable for this user")
    with pytest.raises(ValueError, match="cannot be read") as error:
        ModelWorlds(path, 1)
    assert str(path) in str(error.value)


def test_a_model_without_an_actuated_joint_fails_with_its_path(tmp_path):
    path = tmp_path / "passive.urdf"
    path.write_text(open(CARTPOLE).read().replace('effort="1000.0"', 'effort="0"'))
    with pytest.raises(ValueError, match="no actuated joint.*slider_to_cart") as error:
        ModelWorlds(path, 1)
    assert str(path) in str(error.value)


def test_unknown_joint_and_body_names_fail_with_the_known_ones():
    with pytest.raises(ValueError, match=r"joints \['wheel'\].*known: \['cart_to_pole1'"):
        ModelWorlds(CARTPOLE, 1, actuators=["wheel"])
    with pytest.raises(ValueError, match=r"bodies \['foot'\].*known: \['cart', 'pole1', 'pole2'\]"):
        ModelWorlds(CARTPOLE, 1, actuators=["slider_to_cart"], contact_groups=["foot"])
    with pytest.raises(ValueError, match="randomisation"):
        cartpole(randomisation=Randomisation({"length": 0.1}))


def test_contact_groups_see_the_feet_land():
    sim = ModelWorlds(QUADRUPED, 1, floating=True, ground=True, contact_groups={"feet": ("LF_SHANK", "RF_SHANK",
                      "LH_SHANK", "RH_SHANK"), "base": ("base",)})  # fmt: skip
    legs = [0.2, 0.4, -0.6, -0.2, -0.4, 0.6, -0.2, 0.4, -0.6, 0.2, -0.4, 0.6]
    sim.reset(TensorDict({"q": torch.tensor([0.0, 0.0, 1.5, 0.0, 0.0, 0.0, 1.0, *legs])}, ()))
    high = sim.rollout(torch.zeros(1, 5, 12))
    assert torch.equal(high.contact_forces, torch.zeros_like(high.contact_forces))
    sim.reset(TensorDict({"q": torch.tensor([0.0, 0.0, 0.6, 0.0, 0.0, 0.0, 1.0, *legs])}, ()))
    low = sim.rollout(torch.zeros(1, 30, 12))  # falls 0.1-0.2 m onto its feet
    (feet,) = sim.contact_group_indices(["feet"])
    assert float(low.contact_forces[0, :5, feet].max()) == 0.0  # still falling
    assert float(low.contact_forces[0, :, feet].max()) > 1.0


def test_randomised_masses_are_drawn_per_world_and_body_within_the_spread():
    sim = cartpole(64, randomisation=Randomisation({"mass": 0.3}), seed=3)
    nominal = torch.tensor([1.0, 0.25, 0.25])
    ratio = sim.parameters["mass"] / nominal
    assert float(ratio.min()) >= 0.7 - 1e-6 and float(ratio.max()) <= 1.3 + 1e-6
    assert float(ratio.std()) > 0.1  # independent draws, not one factor
    assert torch.allclose(sim.clone().parameters["mass"][0], nominal)


def test_the_captured_graph_equals_plain_launches():
    start = TensorDict({"q": torch.tensor([0.1, 2.0, -0.3]), "qd": torch.tensor([0.0, 1.0, 0.5])}, ())
    controls = torch.linspace(-20, 20, 2 * 6).reshape(2, 6, 1)
    results = []
    for capture in (True, False):
        sim = cartpole(capture=capture)
        sim.reset(start)
        results.append(sim.rollout(controls))
    for key in ("q", "qd", "body_pos"):
        assert torch.equal(results[0].states[key], results[1].states[key])


def test_the_state_reports_body_poses_by_forward_kinematics():
    sim = cartpole(1)
    sim.reset(TensorDict({"q": torch.tensor([0.3, math.pi, 0.0])}, ()))
    state = sim.state
    # hanging: the elbow (pole2's frame) 1 m below the pivot, the pivot 0.12 m in front of the cart's origin
    torch.testing.assert_close(state["body_pos"][sim.body_index("pole2")], torch.tensor([0.12, 0.3, -1.0]),
                               atol=1e-5, rtol=0)  # fmt: skip


def test_armature_is_added_to_every_joint_and_body_and_a_negative_one_is_refused():
    plain = ModelWorlds(QUADRUPED, 1, floating=True, ground=True)
    padded = ModelWorlds(QUADRUPED, 1, floating=True, ground=True, armature=0.01, body_armature=0.02)
    torch.testing.assert_close(wp.to_torch(padded.model.joint_armature) - wp.to_torch(plain.model.joint_armature),
                               torch.full((18,), 0.01))  # fmt: skip
    extra = wp.to_torch(padded.model.body_inertia) - wp.to_torch(plain.model.body_inertia)
    torch.testing.assert_close(extra, 0.02 * torch.eye(3).expand(13, 3, 3), atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="body_armature: expected a finite number >= 0"):
        ModelWorlds(QUADRUPED, 1, floating=True, body_armature=-1.0)


def test_a_light_legged_robot_with_armature_lands_and_stands_in_finite_states():
    legs = [0.2, 0.4, -0.6, -0.2, -0.4, 0.6, -0.2, 0.4, -0.6, 0.2, -0.4, 0.6]
    hold = [Actuator(j, "position", kp=100.0, kv=2.0, force_limit=80.0) for j in
            ("LF_HAA", "LF_HFE", "LF_KFE", "RF_HAA", "RF_HFE", "RF_KFE", "LH_HAA", "LH_HFE", "LH_KFE", "RH_HAA",
             "RH_HFE", "RH_KFE")]  # fmt: skip
    results = []
    for tile_gemm in (False, True):
        sim = ModelWorlds(QUADRUPED, 2, floating=True, ground=True, actuators=hold, dt=0.04, armature=0.01,
                          body_armature=0.01, tile_gemm=tile_gemm)  # fmt: skip
        sim.reset(TensorDict({"q": torch.tensor([0.0, 0.0, 0.7, 0.0, 0.0, 0.0, 1.0, *legs])}, ()))
        results.append(sim.rollout(torch.tensor(legs).expand(2, 50, 12)).states["q"])  # 2 s: falls, lands, stands
    for q in results:
        assert bool(torch.isfinite(q).all()) and 0.3 < float(q[0, -1, 2]) < 0.5
    # the tile products are the same dynamics: equal in free fall (contact then amplifies the float rounding)
    torch.testing.assert_close(results[0][:, :4], results[1][:, :4], atol=1e-4, rtol=0)
