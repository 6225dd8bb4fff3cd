"""The T-maze runs from its pymdp definition through from_pymdp: cue first, then the rewarded arm."""

import pytest
import torch
from tmaze import CENTRE, CUE, CUE_LEFT, LEFT, NULL, REWARD, tmaze

from aiflow.discrete import ActiveInferenceAgent, from_pymdp

VALIDITY = 0.9


def _agent():
    A, B, C, D, A_deps, B_deps = tmaze(cue_validity=VALIDITY)
    model = from_pymdp(A, B, C, D, A_dependencies=A_deps, B_dependencies=B_deps, policy_len=2)
    return model, ActiveInferenceAgent(model)


def test_tmaze_is_read_with_its_dependencies():
    model, _ = _agent()
    assert not model.independent and model.num_plans == 16
    assert model.likelihood_dependencies == [[0], [0, 1], [0, 1]]
    assert tuple(model.factor_transition(0).shape) == (4, 4, 4)  # (a, s', s) after the layout change
    torch.testing.assert_close(model.factor_transition(0)[CUE, :, CENTRE], torch.eye(4)[CUE])


def test_tmaze_agent_visits_the_cue_then_the_rewarded_arm():
    model, agent = _agent()
    step1 = model.observation_from_indices([[CENTRE, NULL, NULL]])
    posterior = agent.infer_states(step1)
    torch.testing.assert_close(posterior[0, 1, :2], torch.tensor([0.5, 0.5]))  # the centre says nothing of context
    agent.infer_policies()
    assert int(agent.sample_action()[0, 0]) == CUE

    step2 = model.observation_from_indices([[CUE, NULL, CUE_LEFT]])
    posterior = agent.infer_states(step2)
    # by hand: q(context) ∝ [.5, .5] * [v, 1 - v]
    torch.testing.assert_close(posterior[0, 1, :2], torch.tensor([VALIDITY, 1 - VALIDITY]))
    torch.testing.assert_close(posterior[0, 0], torch.eye(4)[CUE])
    agent.infer_policies()
    assert int(agent.sample_action()[0, 0]) == LEFT

    step3 = model.observation_from_indices([[LEFT, REWARD, NULL]])
    posterior = agent.infer_states(step3)
    assert posterior[0, 1, 0] > 0.99  # the reward confirms the context


def test_without_the_cues_epistemic_value_the_agent_would_not_visit_it():
    """No preference keeps the epistemic term: the cue modality's C is zero, yet it draws the agent to the cue."""
    model, _ = _agent()
    belief = model.infer_states(model.observation_from_indices([[CENTRE, NULL, NULL]]), model.initial_state)
    _, G_all = model.infer_policies(belief)
    _, G_no_cue = model.infer_policies(belief, modalities=torch.tensor([True, True, False]))
    first = model.plans[:, 0, 0]
    assert first[G_all[0].argmin()] == CUE
    assert first[G_no_cue[0].argmin()] != CUE


def test_tmaze_plan_values_from_the_expected_free_energy_by_hand():
    """G of (cue, cue) from the centre, per step and modality, with ln C = log_softmax(C): location certain, risk
    ln 4; cue [0, .5, .5], risk -ln 2 + ln 3 and ambiguity H(v); reward null for sure, risk -ln softmax(C)[null]."""
    model, _ = _agent()
    belief = model.infer_states(model.observation_from_indices([[CENTRE, NULL, NULL]]), model.initial_state)
    _, G = model.infer_policies(belief)
    v = torch.tensor(VALIDITY)
    entropy_v = -(v * v.log() + (1 - v) * (1 - v).log())
    null_risk = -torch.log_softmax(torch.tensor([0.0, 3.0, -6.0]), 0)[0]
    log = torch.log
    per_step = log(torch.tensor(4.0)) + (log(torch.tensor(3.0)) - log(torch.tensor(2.0)) + entropy_v) + null_risk
    index = int(((model.plans[:, 0, 0] == CUE) & (model.plans[:, 1, 0] == CUE)).nonzero())
    assert float(G[0, index]) == pytest.approx(float(2 * per_step), abs=1e-4)


def test_lean_step_equals_forward_with_dependency_lists():
    model, _ = _agent()
    observation = model.observation_from_indices([[CENTRE, NULL, NULL], [CUE, NULL, CUE_LEFT]])
    prior = model.initial_state.expand(2, -1, -1)
    with torch.no_grad():
        reference = model.differentiable_forward(observation, prior)
        action, prior_next, _, q_pi = model.lean_step(compile=False)(observation, prior)
    assert torch.equal(action, reference["action"])
    torch.testing.assert_close(q_pi, reference["plan_posterior"])
    torch.testing.assert_close(prior_next, reference["prior_next"])
