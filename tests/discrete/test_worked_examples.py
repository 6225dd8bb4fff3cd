"""Examples 1-4 of the research (the thesis, chapter 5: state inference, reward and information terms, plan
posterior), reproduced to 2 decimals."""

import pytest
import torch

from aiflow.discrete import (
    CategoricalModel,
    ambiguity,
    expected_free_energy,
    infer_states,
    infer_states_fixed_point,
    log_likelihood,
    log_stable,
    plan_posterior,
    predicted_observations,
    risk,
)

A = torch.tensor([[0.9, 0.1], [0.1, 0.9]])
D = torch.tensor([0.5, 0.5])
OBSERVED, MISSING = torch.tensor([1.0, 0.0]), torch.zeros(2)


def _window_likelihood():
    return torch.stack([log_likelihood(A, OBSERVED), log_likelihood(A, MISSING)])


@pytest.mark.parametrize(
    "idle, expected_s2",
    [(torch.tensor([[0.8, 0.2], [0.2, 0.8]]), [0.74, 0.26]), (torch.eye(2), [0.9, 0.1])],
)
def test_example_1_state_inference_over_two_steps(idle, expected_s2):
    states = infer_states(log_stable(D), _window_likelihood(), idle.unsqueeze(0))
    torch.testing.assert_close(states[0], torch.tensor([0.9, 0.1]), atol=5e-3, rtol=0)
    torch.testing.assert_close(states[1], torch.tensor(expected_s2), atol=5e-3, rtol=0)


def test_example_1_single_fixed_point_sweep_matches_exact_inference():
    idle = torch.tensor([[0.8, 0.2], [0.2, 0.8]]).unsqueeze(0)
    sweep = infer_states_fixed_point(log_stable(D), _window_likelihood(), idle, num_iterations=1)
    torch.testing.assert_close(sweep, infer_states(log_stable(D), _window_likelihood(), idle), atol=1e-6, rtol=0)


def test_example_1_missing_observation_gives_constant_log_likelihood():
    ll = log_likelihood(A, MISSING)
    assert torch.allclose(ll, torch.full((2,), -16.0), atol=1e-5)


@pytest.mark.parametrize(
    "state, expected_o, expected_reward", [([0.95, 0.05], [0.86, 0.14], 1.84), ([0.05, 0.95], [0.14, 0.86], 13.35)]
)
def test_example_2_reward_term(state, expected_o, expected_reward):
    observations = predicted_observations(A, torch.tensor(state))
    torch.testing.assert_close(observations, torch.tensor(expected_o), atol=5e-3, rtol=0)
    # exact values 1.83504 and 13.35504; the research prints 1.84 and 13.35 (one rounded up, one down)
    value = risk(observations, log_stable(torch.tensor([1.0, 0.0]))).item()
    assert value == pytest.approx(expected_reward, abs=6e-3)


@pytest.mark.parametrize("state, expected", [([0.9, 0.1], 0.58), ([0.1, 0.9], 0.35)])
def test_example_3_information_term(state, expected):
    likelihood = torch.tensor([[0.7, 0.1], [0.3, 0.9]])
    assert ambiguity(likelihood, torch.tensor(state)).item() == pytest.approx(expected, abs=5e-3)


def test_example_4_expected_free_energy_and_plan_posterior():
    states = torch.tensor([[0.95, 0.05], [0.05, 0.95]])
    G = expected_free_energy(A, states, log_stable(torch.tensor([1.0, 0.0])))
    torch.testing.assert_close(G, torch.tensor([2.16, 13.68]), atol=5e-3, rtol=0)
    q_pi = plan_posterior(G, torch.tensor([1.83, 1.83]), torch.log(torch.tensor([0.5, 0.5])))
    torch.testing.assert_close(q_pi, torch.tensor([1.0, 0.0]), atol=1e-4, rtol=0)
    assert q_pi.argmax().item() == 0


def test_example_4_through_the_model_chooses_the_rewarding_plan():
    # two plans of one step: "stay" keeps the state, "switch" moves it; C prefers outcome 0
    B = torch.stack([torch.eye(2), torch.tensor([[0.0, 1.0], [1.0, 0.0]])])
    model = CategoricalModel(
        [A],
        [B],
        [torch.tensor([1.0, 0.0])],
        initial_states=[torch.tensor([0.05, 0.95])],
        preference_mode="probability",
        transition_layout="control_first",
    )
    out = model(torch.zeros(1, 1, 2))  # nothing observed: act on the prior
    assert out["action"].item() == 1  # switching reaches the preferred state
    assert out["plan_posterior"][0, 1] > 0.99
