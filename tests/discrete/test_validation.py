"""Bad input fails early with a message naming the matrix, factor and column."""

import pytest
import torch

from aiflow.discrete import CategoricalModel

A = [torch.tensor([[0.9, 0.1], [0.1, 0.9]])]
B = [torch.stack([torch.eye(2), torch.tensor([[0.95, 0.9], [0.05, 0.1]])])]


def test_non_stochastic_transition_column_is_named():
    bad = [torch.stack([torch.eye(2), torch.tensor([[0.95, 0.8], [0.05, 0.1]])])]
    with pytest.raises(ValueError, match=r"transition B\[factor=0, control=1\].*column 1"):
        CategoricalModel(A, bad)


def test_non_stochastic_likelihood_column_is_named():
    with pytest.raises(ValueError, match=r"likelihood A\[modality=0\].*column 0"):
        CategoricalModel([torch.tensor([[0.5, 0.1], [0.1, 0.9]])], B)


def test_negative_probability_is_rejected():
    with pytest.raises(ValueError, match="negative probability"):
        CategoricalModel([torch.tensor([[1.1, 0.1], [-0.1, 0.9]])], B)


def test_wrong_likelihood_shape_names_the_factor():
    with pytest.raises(ValueError, match=r"likelihoods\[0\].*factor 0"):
        CategoricalModel([torch.ones(2, 3) / 2], B)


def test_wrong_initial_state_shape_is_rejected():
    with pytest.raises(ValueError, match=r"initial_states\[0\]: expected shape \(2,\)"):
        CategoricalModel(A, B, initial_states=[torch.ones(3) / 3])


def test_nan_observation_is_rejected_with_modality_and_agent():
    model = CategoricalModel(A, B)
    observation = torch.tensor([[[1.0, float("nan")]]])
    with pytest.raises(ValueError, match="NaN in modality 0 of agent 0"):
        model(observation)


def test_wrong_observation_shape_is_rejected():
    model = CategoricalModel(A, B)
    with pytest.raises(ValueError, match=r"observation: expected shape"):
        model(torch.zeros(1, 2, 2))


def test_negative_preference_is_rejected():
    with pytest.raises(ValueError, match=r"preference C\[modality=0\]"):
        CategoricalModel(A, B, preferences=[torch.tensor([1.0, -1.0])])


def test_plan_with_unknown_control_is_rejected():
    with pytest.raises(ValueError, match="controls of factor 0"):
        CategoricalModel(A, B, plans=torch.tensor([[[2]]]))


def test_empty_plan_mask_is_rejected():
    model = CategoricalModel(A, B)
    with pytest.raises(ValueError, match="plan_mask"):
        model(torch.zeros(1, 1, 2), plan_mask=torch.zeros(1, model.num_plans, dtype=torch.bool))
