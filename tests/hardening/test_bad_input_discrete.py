"""Bad models, settings and observations thrown at aiflow.discrete (found by an adversarial probe): each fails at the
boundary with a ``ValueError`` / ``TypeError`` naming the argument, where it used to give a NaN plan posterior,
a silently truncated input or a crash deep in torch or NumPy."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from aiflow.discrete import ActiveInferenceAgent, CategoricalModel, enumerate_plans, from_pymdp, select_action

A = [np.array([[0.9, 0.1], [0.1, 0.9]])]
B = [np.stack([np.eye(2), np.array([[0.0, 1.0], [1.0, 0.0]])], axis=-1)]  # pymdp's B[s', s, a]
C = [np.array([1.0, 0.0])]
OBSERVATION = torch.tensor([[[1.0, 0.0]]])


def _model(**kwargs) -> CategoricalModel:
    return from_pymdp(**{"A": A, "B": B, "C": C, **kwargs})


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"gamma": 1e300}, ValueError, r"policy_precision: .* <= 1e10"),  # exp(log 1e300) = inf: NaN q(pi)
        ({"alpha": 1e300}, ValueError, r"action_precision: .* <= 1e10"),  # multinomial on NaN weights
        ({"dtype": torch.int64}, TypeError, "dtype: expected a floating torch.dtype"),  # "column sums to 0"
        ({"dtype": torch.complex64}, TypeError, "dtype: expected a floating torch.dtype"),  # crashed in torch
        ({"dtype": None}, TypeError, "dtype: expected a floating torch.dtype"),
        ({"joint_limit": 0}, ValueError, "joint_limit: expected an int >= 1"),
        ({"joint_limit": math.nan}, ValueError, "joint_limit: expected an int >= 1"),
        ({"policy_len": True}, ValueError, "policy_len: expected an int >= 1"),
        ({"policy_len": 1.5}, ValueError, "policy_len: expected an int >= 1"),
        ({"policies": np.full((1, 1, 1), 0.5)}, ValueError, "plans: expected integer control indices"),  # was 0
        ({"A": [np.zeros((0, 2))]}, ValueError, r"likelihoods\[0\]: expected at least one outcome"),  # crashed
        ({"A": [np.eye(2) + 0j]}, ValueError, r"A\[0\]: expected real numbers, got complex"),  # imaginary dropped
        ({"A_dependencies": "x"}, ValueError, "likelihood_dependencies: expected 1 lists of factor indices"),
    ],
)
def test_bad_models_fail_at_construction_naming_the_argument(kwargs, error, match):
    with pytest.raises(error, match=match):
        _model(**kwargs)


def test_numpy_scalar_precisions_are_numbers():
    model = _model(gamma=np.float32(2.0), alpha=np.float32(4.0))
    assert model.log_policy_precision.exp().item() == pytest.approx(2.0)


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"transitions": None}, ValueError, "transitions: expected a list"),
        ({"likelihoods": None}, ValueError, "likelihoods: expected a list"),
        ({"learn": None}, ValueError, "learn: expected a subset"),
    ],
)
def test_categorical_model_names_a_missing_argument(kwargs, error, match):
    settings = {"likelihoods": [torch.eye(2)], "transitions": [torch.eye(2)], **kwargs}
    with pytest.raises(error, match=match):
        CategoricalModel(**settings)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda m: m(torch.zeros(0, 1, 2)), r"observation: expected shape \(B, 1, 2\) with B >= 1"),  # NumPy error
        (lambda m: m(torch.tensor([[[1.0 + 0j, 0.0]]])), "observation: expected real numbers"),
        (lambda m: m(OBSERVATION, plan_mask=torch.ones(3, dtype=torch.bool)), r"plan_mask: expected \(2,\)"),
        (lambda m: m.differentiable_forward(torch.zeros(0, 1, 2)), "with B >= 1"),
    ],
)
def test_bad_step_inputs_are_named(call, match):
    with pytest.raises(ValueError, match=match):
        call(_model())


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"model": None}, TypeError, "model: expected a CategoricalModel"),  # AttributeError before
        ({"batch_size": 1.5}, ValueError, "batch_size: expected an int >= 1"),  # TypeError from expand
        ({"batch_size": True}, ValueError, "batch_size: expected an int >= 1"),
    ],
)
def test_agent_checks_its_model_and_batch_size(kwargs, error, match):
    with pytest.raises(error, match=match):
        ActiveInferenceAgent(**{"model": _model(), **kwargs})


@pytest.mark.parametrize("rate", [math.nan, math.inf, -1.0, "x"])
def test_dirichlet_learning_rate_must_be_finite_and_non_negative(rate):
    model = CategoricalModel([torch.eye(2)], [torch.eye(2)], likelihood_concentration=[torch.ones(2, 2)])
    posterior = model(OBSERVATION)["posterior"]
    with pytest.raises(ValueError, match="learning_rate: expected a finite number >= 0"):
        model.update_dirichlet(OBSERVATION, posterior, learning_rate=rate)


@pytest.mark.parametrize(
    ("probabilities", "precision", "match"),
    [
        (torch.tensor([[math.nan, 0.5]]), 1.0, "plan_probabilities: expected finite"),  # multinomial's RuntimeError
        (torch.tensor([[0.5, 0.5]]), math.nan, "action_precision: expected a finite number > 0"),
    ],
)
def test_sampled_action_modes_name_bad_probabilities_and_precisions(probabilities, precision, match):
    plans = enumerate_plans([2], 1)
    for mode in ("sample", "sample_marginal"):
        with pytest.raises(ValueError, match=match):
            select_action(probabilities, plans, mode, None, precision)


@pytest.mark.parametrize(("num_controls", "policy_len"), [([2.5], 1), ([], 1), (None, 1), ([2], 1.5), ([2], None)])
def test_enumerate_plans_names_non_integer_sizes(num_controls, policy_len):
    with pytest.raises(ValueError, match="num_controls|policy_len"):
        enumerate_plans(num_controls, policy_len)


def test_log_preferences_beyond_a_million_nats_are_refused():
    # +-3e38 is finite in float32, but log_softmax(C) was -inf and the plan posterior NaN
    with pytest.raises(ValueError, match=r"preferences: expected log-preferences within \+-1e\+06 nats"):
        _model(C=[np.array([3e38, -3e38])])


def test_at_the_precision_and_preference_limits_the_step_stays_finite():
    model = _model(C=[np.array([1e6, -1e6])], gamma=1e10, alpha=1e10, policy_len=3)
    for observation in ([1.0, 0.0], [0.0, 1.0], [0.0, 0.0]):
        out = model(torch.tensor([[observation]]), action_mode="sample_marginal")
        with torch.enable_grad():
            reference = model.differentiable_forward(torch.tensor([[observation]]))
        for value in (out["plan_posterior"], out["expected_free_energy"], reference["plan_posterior"]):
            assert bool(torch.isfinite(value).all())


@pytest.mark.parametrize("value", [np.array(16.0), torch.tensor(16.0), np.float32(16.0)])
def test_zero_dimensional_array_precisions_are_numbers(value):
    assert _model(gamma=value).log_policy_precision.exp().item() == pytest.approx(16.0)


def test_a_likelihood_with_pymdp_v1s_batch_axis_is_named():
    batched = [np.broadcast_to(A[0], (4, 2, 2))]
    with pytest.raises(ValueError, match=r"A\[0\]: shape \(4, 2, 2\) has 2 state axes for 1 factors; .* batch"):
        _model(A=batched)


@pytest.mark.parametrize(
    ("action", "match"),
    [
        (torch.tensor([[5]]), r"action: expected \(1, 1\) control indices in \[0, n_f\) for n = \[2\]"),  # IndexError
        (torch.tensor([[-1]]), r"action: expected \(1, 1\) control indices"),  # silently the last control
        (torch.tensor([[0.5]]), "action: expected integer control indices"),
        (torch.tensor([[True]]), "action: expected integer control indices"),
    ],
)
def test_predict_next_and_dirichlet_learning_check_the_action(action, match):
    model = CategoricalModel(
        [torch.eye(2)], [torch.stack([torch.eye(2), torch.eye(2).flip(0)])], transition_layout="control_first",
        transition_concentration=[torch.ones(2, 2, 2)],
    )  # fmt: skip
    posterior = model(OBSERVATION)["posterior"]
    with pytest.raises(ValueError, match=match):
        model.predict_next(posterior, action)
    with pytest.raises(ValueError, match=match):
        model.update_dirichlet(OBSERVATION, posterior, previous_posterior=posterior, action=action)
    assert model.predict_next(posterior, [[1]]).tolist() == model.predict_next(posterior, torch.tensor([1])).tolist()
