"""Dirichlet learning of A, B and D: the counts' estimate, the pure updates, and the novelty term in G."""

import torch

from aiflow.discrete import (
    CategoricalModel,
    novelty_weights,
    update_likelihood_concentration,
    update_transition_concentration,
)

TRUE_A = torch.tensor([[0.8, 0.3, 0.1], [0.2, 0.7, 0.9]])
TRUE_B = torch.tensor([[0.7, 0.2, 0.1], [0.2, 0.6, 0.3], [0.1, 0.2, 0.6]])


def _learner():
    # factor 0 (3 states) is seen exactly through modality 0; modality 1 (2 outcomes) is the one being learned
    prior_a = [torch.eye(3) * 100 + 1e-3, torch.ones(2, 3)]
    prior_b = [torch.ones(1, 3, 3)]
    return CategoricalModel(
        [torch.eye(3), torch.ones(2, 3) / 2],
        [torch.ones(1, 3, 3) / 3],
        modality_factors=[0, 0],
        likelihood_concentration=prior_a,
        transition_concentration=prior_b,
        initial_concentration=[torch.ones(3)],
    )


def test_learned_likelihood_and_transition_converge_to_the_counts_estimate():
    generator = torch.Generator().manual_seed(0)
    model = _learner()
    agents, steps = 200, 30
    state = torch.randint(0, 3, (agents,), generator=generator)
    counts_a, counts_b = torch.zeros(2, 3), torch.zeros(3, 3)
    previous, last_state = None, None
    for t in range(steps):
        outcome = torch.multinomial(TRUE_A[:, state].T, 1, generator=generator).squeeze(-1)
        observation = model.observation_from_indices(torch.stack([state, outcome], 1))
        posterior = model.infer_states(observation, model.initial_state)
        action = torch.zeros(agents, 1, dtype=torch.long)
        model.update_dirichlet(
            observation, posterior, previous, action if previous is not None else None, initial=t == 0
        )
        counts_a.index_put_((outcome, state), torch.ones(agents), accumulate=True)
        if previous is not None:
            counts_b.index_put_((state, last_state), torch.ones(agents), accumulate=True)
        previous, last_state = posterior, state
        state = torch.multinomial(TRUE_B[:, state].T, 1, generator=generator).squeeze(-1)
    estimate_a = (counts_a + 1) / (counts_a + 1).sum(0)
    estimate_b = (counts_b + 1) / (counts_b + 1).sum(0)
    torch.testing.assert_close(model.factor_likelihood(1), estimate_a, atol=1e-4, rtol=0)
    torch.testing.assert_close(model.factor_transition(0)[0], estimate_b, atol=1e-4, rtol=0)
    assert (model.factor_likelihood(1) - TRUE_A).abs().max() < 0.05
    assert (model.factor_transition(0)[0] - TRUE_B).abs().max() < 0.05
    torch.testing.assert_close(model.concentration("D")[0].sum(), torch.tensor(3.0 + agents))


def test_pure_updates_add_posterior_weighted_outer_products():
    a = torch.ones(2, 3)
    observation = torch.tensor([[1.0, 0.0], [0.0, 0.0]])  # the second agent's observation is missing
    q = torch.tensor([[0.2, 0.3, 0.5], [1.0, 0.0, 0.0]])
    updated = update_likelihood_concentration(a, observation, [q], learning_rate=2.0)
    torch.testing.assert_close(updated, a + 2.0 * torch.outer(torch.tensor([1.0, 0.0]), q[0]))
    b = torch.ones(2, 3, 3)
    after = update_transition_concentration(b, torch.tensor([1, 1]), q, [q])
    torch.testing.assert_close(after[0], b[0])
    torch.testing.assert_close(after[1], b[1] + torch.outer(q[0], q[0]) + torch.outer(q[1], q[1]))


def test_novelty_draws_the_agent_to_the_state_whose_likelihood_it_knows_least():
    # two locations reachable by two controls, the same known A; location 1's column has few counts
    concentration = [torch.tensor([[50.0, 1.0], [50.0, 1.0]])]
    B = [torch.stack([torch.tensor([[1.0, 1.0], [0.0, 0.0]]), torch.tensor([[0.0, 0.0], [1.0, 1.0]])])]
    curious = CategoricalModel(
        [torch.ones(2, 2) / 2], B, likelihood_concentration=concentration, transition_layout="control_first"
    )
    indifferent = CategoricalModel(
        [torch.ones(2, 2) / 2],
        B,
        likelihood_concentration=concentration,
        novelty=False,
        transition_layout="control_first",
    )
    belief = torch.tensor([[[1.0, 0.0]]])
    _, G = curious.infer_policies(belief)
    _, G_flat = indifferent.infer_policies(belief)
    assert G[0, 1] < G[0, 0]
    torch.testing.assert_close(G_flat[0, 0], G_flat[0, 1])
    W = novelty_weights(concentration[0])
    torch.testing.assert_close(G_flat[0] - G[0], 0.5 * W.sum(0))  # o = [.5, .5] at either location
