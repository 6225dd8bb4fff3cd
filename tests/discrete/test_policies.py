"""Planning from a belief: the pure infer_policies, the model's fast path and the agent's three-call loop agree."""

import pytest
import torch
from test_model_properties import random_model, random_observation

from aiflow.discrete import ActiveInferenceAgent, infer_policies, predict_plan_states


def _unpadded(model):
    A = [model.factor_likelihood(g) for g in range(model.num_modalities)]
    B = [model.factor_transition(f) for f in range(model.num_factors)]
    log_c = [model.log_preference[g, : model.outcome_sizes[g]] for g in range(model.num_modalities)]
    deps = [[int(f)] for f in model.modality_factor]
    return A, B, log_c, deps


def test_pure_infer_policies_equals_the_models_factorised_fast_path():
    model = random_model(5)
    belief = model(random_observation(model, 3, 5))["posterior"]
    A, B, log_c, deps = _unpadded(model)
    marginals = [belief[:, f, : model.state_sizes[f]] for f in range(model.num_factors)]
    q_pure, G_pure = infer_policies(
        marginals,
        A,
        B,
        log_c,
        model.plans,
        likelihood_dependencies=deps,
        log_habits=torch.log_softmax(model.log_habits, -1),
    )
    q_model, G_model = model.infer_policies(belief)
    torch.testing.assert_close(G_pure, G_model, atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(q_pure, q_model, atol=1e-5, rtol=1e-4)


def test_model_infer_policies_gives_the_expected_free_energy_of_forward():
    model = random_model(2)
    out = model(random_observation(model, 4, 2))
    _, G = model.infer_policies(out["posterior"])
    torch.testing.assert_close(G, out["expected_free_energy"])


def test_predicted_plan_states_follow_each_plans_transitions():
    model = random_model(9)
    belief = torch.softmax(torch.randn(2, 3), -1)
    B = [model.factor_transition(1)]
    plans = model.plans[:, :, 1:2]
    states = predict_plan_states([belief], B, plans)[0]  # (2, P, L, 3)
    expected = belief @ B[0][plans[:, 0, 0]].transpose(-1, -2)  # (P, 2, 3) after one step
    torch.testing.assert_close(states[:, :, 0], expected.transpose(0, 1))


def test_agent_three_calls_equal_one_step():
    model = random_model(4)
    observation = random_observation(model, 3, 4)
    stepped, called = ActiveInferenceAgent(model, 3), ActiveInferenceAgent(model, 3)
    out = stepped.step(observation)
    posterior = called.infer_states(observation)
    q_pi, G = called.infer_policies()
    action = called.sample_action()
    torch.testing.assert_close(posterior, out["posterior"])
    torch.testing.assert_close(q_pi, out["plan_posterior"], atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(G, out["expected_free_energy"])
    assert torch.equal(action, out["action"])
    torch.testing.assert_close(called.prior, stepped.prior)


def test_agent_requires_states_before_policies():
    agent = ActiveInferenceAgent(random_model(1), 2)
    with pytest.raises(ValueError, match="infer_states"):
        agent.infer_policies()


def test_infer_policies_rejects_a_belief_of_the_wrong_shape():
    model = random_model(0)
    with pytest.raises(ValueError, match=r"belief: expected shape \(B, 3, 3\)"):
        model.infer_policies(torch.ones(1, 2, 3) / 3)


def test_lean_step_equals_forward_on_the_fast_path():
    model = random_model(6)
    observation = random_observation(model, 3, 6)
    prior = model.initial_state.expand(3, -1, -1)
    with torch.no_grad():
        reference = model.differentiable_forward(observation, prior)
        action, prior_next, posterior, q_pi = model.lean_step(compile=False)(observation, prior)
    assert torch.equal(action, reference["action"])
    torch.testing.assert_close(prior_next, reference["prior_next"])
    torch.testing.assert_close(q_pi, reference["plan_posterior"])
    torch.testing.assert_close(posterior, reference["posterior"])


@pytest.mark.slow
def test_compiled_lean_step_equals_forward():
    model = random_model(8, policy_len=1)
    observation = random_observation(model, 2, 8)
    prior = model.initial_state.expand(2, -1, -1).contiguous()
    with torch.inference_mode():
        reference = model.differentiable_forward(observation, prior)
        action, prior_next, _, q_pi = model.lean_step()(observation, prior)
    assert torch.equal(action, reference["action"])
    torch.testing.assert_close(q_pi, reference["plan_posterior"], atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(prior_next, reference["prior_next"], atol=1e-6, rtol=1e-5)


@pytest.mark.slow
def test_compiled_lean_steps_of_several_models_pass_torch_recompile_limit(monkeypatch):
    # torch.compile of the method would keep one graph per input shape for its one code object, over all models, and
    # with the global limit at 1 fail at the second batch size; the exported step is compiled per model and batch
    # size without TorchDynamo, so no such limit applies
    monkeypatch.setattr(torch._dynamo.config, "recompile_limit", 1)
    with torch.inference_mode():
        for batch in (1, 2, 3):
            model = random_model(batch, policy_len=1)
            observation = random_observation(model, batch, batch)
            prior = model.initial_state.expand(batch, -1, -1).contiguous()
            action, _, _, q_pi = model.lean_step()(observation, prior)
            reference = model.differentiable_forward(observation, prior)
            assert torch.equal(action, reference["action"])
            torch.testing.assert_close(q_pi, reference["plan_posterior"], atol=1e-6, rtol=1e-5)
