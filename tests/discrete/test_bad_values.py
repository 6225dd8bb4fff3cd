"""Bad values at the discrete model's boundary: named errors before any work (no NaN posterior, no huge plan set)."""

import math

import pytest
import torch

from aiflow.discrete import CategoricalModel, enumerate_plans

A = [torch.tensor([[0.9, 0.1], [0.1, 0.9]])]
B = [torch.stack([torch.eye(2), torch.tensor([[0.05, 0.9], [0.95, 0.1]])])]
C = [torch.tensor([1.0, 0.0])]


@pytest.mark.parametrize("name", ["policy_precision", "action_precision"])
@pytest.mark.parametrize("value", [math.nan, math.inf, 0.0, -1.0])
def test_precisions_must_be_finite_and_positive(name, value):
    with pytest.raises(ValueError, match=name):
        CategoricalModel(A, B, C, preference_mode="probability", **{name: value})


@pytest.mark.parametrize("bad", [math.inf, math.nan])
def test_a_non_finite_observation_is_rejected(bad):
    model = CategoricalModel(A, B, C, preference_mode="probability")
    with pytest.raises(ValueError, match="observation: NaN or inf in modality 0"):
        model(torch.tensor([[[bad, 0.0]]]))


def test_a_plan_set_that_would_not_fit_names_its_size_and_the_remedies():
    with pytest.raises(ValueError, match=r"16777216 plans .*shorter policy_len.*sampled plan set"):
        enumerate_plans([2] * 12, 2)
    with pytest.raises(ValueError, match="plans"):
        CategoricalModel(A * 20, B * 20, C * 20, policy_len=2, preference_mode="probability")


def test_an_empty_plan_set_is_rejected_by_name():
    with pytest.raises(ValueError, match=r"plans: expected shape \(P, L, 1\) with P, L >= 1"):
        CategoricalModel(A, B, C, preference_mode="probability", plans=torch.zeros(0, 1, 1, dtype=torch.long))


@pytest.mark.parametrize("indices", [[[0.5]], [[math.nan]], [[True]]], ids=["fraction", "nan", "bool"])
def test_observation_indices_must_be_integers(indices):
    model = CategoricalModel(A, B, C, preference_mode="probability")
    with pytest.raises(ValueError, match="indices: expected integer outcome indices"):
        model.observation_from_indices(torch.tensor(indices))
    assert torch.equal(model.observation_from_indices(torch.tensor([[1.0]])), torch.tensor([[[0.0, 1.0]]]))


def test_an_agent_step_takes_only_its_own_batch():
    from aiflow.discrete import ActiveInferenceAgent

    agent = ActiveInferenceAgent(CategoricalModel(A, B, C, preference_mode="probability"), batch_size=1)
    with pytest.raises(ValueError, match="observation: expected a batch of 1, got 2"):
        agent.step(torch.tensor([[[1.0, 0.0]], [[0.0, 1.0]]]))
    assert agent.step(torch.tensor([[[1.0, 0.0]]]))["action"].shape == (1, 1)
