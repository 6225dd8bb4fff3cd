"""The control-rate path of ``command`` (:meth:`aiflow.mppi.mppi.MPPI._trusted_iteration`): once the captured graphs
ran, a call replays them without checking the controller's settings again while nothing was set on it, and gives
the commands of a twin that checks everything every call, to the bit; every change that the full checks would see
(a setting, a buffer, the cost, its hooks, the sampler, the rollout threads, the observed state's entries) takes the
full path again."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from tensordict import TensorDict
from test_captured_iteration import _omni_push  # the fixtures of the captured graphs' tests (tests/mppi)
from test_captured_m3p2i import _m3p2i

from aiflow.mppi import MPPI
from aiflow.mppi.m3p2i import M3P2I


def _untrusted(controller):
    """The twin's every call takes the full path (``control_rate_path`` off)."""
    controller.control_rate_path = False
    return controller


@pytest.fixture
def full_calls(monkeypatch):
    """Counts the calls of the full path (``MPPI._full_command`` or M3P2I's ``recorded_evaluation``)."""
    calls = []
    full, recorded = MPPI._full_command, MPPI.recorded_evaluation

    def counted_full(self, state):
        calls.append(type(self).__name__)
        return full(self, state)

    def counted_recorded(self, state):
        if isinstance(self, M3P2I):
            calls.append("M3P2I")
        return recorded(self, state)

    monkeypatch.setattr(MPPI, "_full_command", counted_full)
    monkeypatch.setattr(MPPI, "recorded_evaluation", counted_recorded)
    return calls


def _step_both(pair, steps: int):
    """Both controllers in their closed loops for ``steps`` commands: bitwise-equal commands, plans and info."""
    (fast, real_a), (twin, real_b) = pair
    for _ in range(steps):
        command_a, command_b = fast.command(real_a.state), twin.command(real_b.state)
        assert torch.equal(command_a, command_b), (command_a, command_b)
        for name in ("plan", "best_sample", "log_beta") + (("blend", "log_global_beta") if isinstance(fast, M3P2I)
                                                          else ()):  # fmt: skip
            assert torch.equal(getattr(fast, name), getattr(twin, name)), name
        for key in ("costs", "weights", "eta", "feasible"):
            assert torch.equal(fast.info[key], twin.info[key]), key
        real_a.step(command_a)
        real_b.step(command_b)


def _omni_pair():
    twin, real = _omni_push(True)
    return _omni_push(True), (_untrusted(twin), real)


def _new_cost(controller) -> None:
    """Another cost module of the same kind, with another goal."""
    cost = copy.deepcopy(controller.model.cost)
    cost.terms["object_to_goal"].set_goal(torch.tensor([0.3, 0.1]))
    controller.model.cost = cost


def test_the_control_rate_path_skips_the_full_checks_and_gives_the_same_commands_across_a_bank_refill(full_calls):
    pair = _omni_pair()
    _step_both(pair, 20)  # banks of 16 calls: a refill on the control-rate path
    fast = pair[0][0]
    assert fast._trusted_iteration(pair[0][1].state) is not None
    assert full_calls.count("MPPI") == 1 + 20  # the fast controller's first call, the twin's every call


def test_the_control_rate_path_switched_off_checks_every_call(full_calls):
    pair = _omni_pair()
    _step_both(pair, 3)
    fast = pair[0][0]
    fast.control_rate_path = False
    calls = full_calls.count("MPPI")
    _step_both(pair, 2)
    assert full_calls.count("MPPI") == calls + 4  # both controllers' every call
    fast.control_rate_path = True
    _step_both(pair, 3)
    assert full_calls.count("MPPI") == calls + 4 + 1 + 3  # the fast one trusts again after one full call


def test_m3p2i_on_the_control_rate_path_gives_the_same_commands(full_calls):
    fast, real_a = _m3p2i(True)
    twin, real_b = _m3p2i(True)
    _untrusted(twin)
    _step_both(((fast, real_a), (twin, real_b)), 20)
    assert full_calls.count("M3P2I") == 1 + 20
    for key in ("global_eta", "global_feasible", "mode_share"):
        assert torch.equal(fast.info[key], twin.info[key]), key


def _change_both(pair, change) -> None:
    for controller, _ in pair:
        change(controller)


@pytest.mark.parametrize(
    "change",
    [
        lambda c: setattr(c, "zero_noise_sample", False),  # a flag that the evaluation graph binds
        lambda c: setattr(c, "plan", c.plan.clone()),  # a bound buffer replaced
        lambda c: c._buffers.__setitem__("best_sample", c.best_sample.clone()),  # replaced past __setattr__
        lambda c: c.set_exploration(noise_scale=0.5),
        lambda c: setattr(c, "u_max", torch.tensor([0.2, 0.3, 0.5])),
        lambda c: c.u_min.add_(0.01),  # a bound edited in place
        lambda c: setattr(c, "capture", False),  # the recorded launches one by one
        lambda c: setattr(c, "fused", False),  # the torch stages
        lambda c: c.model.simulator.set_threads(2),
        _new_cost,
        lambda c: c.model.cost.terms["object_to_goal"].set_goal(torch.tensor([0.4, -0.2])),
        lambda c: c.sampler.register_buffer("scale_tril", c.sampler.scale_tril * 0.5),
    ],
    ids=[
        "flag",
        "buffer",
        "buffer-dict",
        "noise-scale",
        "bound",
        "bound-in-place",
        "capture-off",
        "unfused",
        "threads",
        "new-cost",
        "new-goal",
        "noise-factor",
    ],  # fmt: skip
)
def test_a_change_between_calls_gives_the_commands_of_the_full_checks(change):
    pair = _omni_pair()
    _step_both(pair, 3)
    _change_both(pair, change)
    _step_both(pair, 4)


def test_a_hook_on_the_cost_takes_the_recorded_launches_that_call_it():
    pair = _omni_pair()
    _step_both(pair, 3)
    seen = []
    for controller, _ in pair:
        controller.model.cost.register_forward_hook(lambda module, args, out: seen.append(1))
    _step_both(pair, 2)
    assert len(seen) == 4  # the hook ran in both controllers' every call


def test_a_state_with_another_entry_or_a_nan_entry_takes_the_full_checks():
    (fast, real), _ = _omni_pair()
    for _ in range(3):
        real.step(fast.command(real.state))
    assert fast._trusted_iteration(real.state) is not None
    extra = real.state.clone()
    extra["marker"] = torch.zeros(1)
    assert fast._trusted_iteration(extra) is None
    assert bool(torch.isfinite(fast.command(extra)).all())  # the general path
    for _ in range(2):  # trusted again
        real.step(fast.command(real.state))
    broken = real.state.clone()
    broken["object_pos"] = torch.tensor([math.nan, 0.0])
    with pytest.raises(ValueError, match="object_pos"):
        fast.command(broken)
    assert bool(torch.isfinite(fast.plan).all())


def test_a_batched_state_or_a_tensor_state_is_not_trusted():
    (fast, real), _ = _omni_pair()
    for _ in range(3):
        real.step(fast.command(real.state))
    state = real.state
    assert fast._trusted_iteration(state.unsqueeze(0)) is None
    assert fast._trusted_iteration(torch.zeros(4)) is None
    assert fast._trusted_iteration(TensorDict({}, batch_size=())) is None


def test_the_trust_is_left_out_of_a_controllers_copied_state():
    (fast, real), _ = _omni_pair()
    for _ in range(3):
        real.step(fast.command(real.state))
    assert fast.__dict__["_trusted"] is not None and fast.__getstate__()["_trusted"] is None
