"""A, B, C, D are learnable: gradient descent on free energy keeps them valid and recovers a transition matrix."""

import torch

from aiflow.discrete import CategoricalModel, free_energy, infer_states, log_likelihood, log_stable


def test_transition_matrix_is_learned_from_observed_transitions_by_minimising_free_energy():
    generator = torch.Generator().manual_seed(0)
    true_B = torch.tensor([[0.8, 0.3, 0.1], [0.15, 0.6, 0.2], [0.05, 0.1, 0.7]])
    num_sequences, length = 400, 12
    states = torch.zeros(num_sequences, length, dtype=torch.long)
    states[:, 0] = torch.randint(0, 3, (num_sequences,), generator=generator)
    for t in range(1, length):
        states[:, t] = torch.multinomial(true_B[:, states[:, t - 1]].T, 1, generator=generator).squeeze(-1)
    observations = torch.nn.functional.one_hot(states, 3).float()

    uniform = torch.full((1, 3, 3), 1.0 / 3)
    model = CategoricalModel([torch.eye(3)], [uniform], learn=("B",))
    optimiser = torch.optim.Adam(model.parameters(), lr=0.1)
    likelihood = model.factor_likelihood(0)
    log_prior = log_stable(model.initial_state[0])
    ll = log_likelihood(likelihood, observations)  # (N, T, 3)
    for _ in range(300):
        B = model.factor_transition(0)[0].expand(num_sequences, length - 1, 3, 3)
        posterior = infer_states(log_prior, ll, B)
        loss = free_energy(posterior, log_prior, ll, B).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()

    learned = model.factor_transition(0)[0].detach()
    counts = torch.zeros(3, 3)
    ones = torch.ones(states[:, 1:].numel())
    counts.index_put_((states[:, 1:].flatten(), states[:, :-1].flatten()), ones, accumulate=True)
    empirical = counts / counts.sum(0)
    torch.testing.assert_close(learned.sum(0), torch.ones(3))
    torch.testing.assert_close(learned, empirical, atol=0.02, rtol=0)
    assert (learned - true_B).abs().max() < 0.06


def test_likelihood_gradient_step_keeps_columns_stochastic():
    model = CategoricalModel(
        [torch.tensor([[0.9, 0.1], [0.1, 0.9]])],
        [torch.eye(2).unsqueeze(0)],
        preferences=[torch.tensor([1.0, 0.0])],
        preference_mode="probability",
        learn=("A", "C", "D"),
    )
    out = model(torch.tensor([[[1.0, 0.0]]]))
    (out["free_energy"].sum() + out["expected_free_energy"].sum()).backward()
    assert model.likelihood_logits.grad is not None and model.initial_state_logits.grad is not None
    with torch.no_grad():
        model.likelihood_logits -= 5.0 * model.likelihood_logits.grad
    torch.testing.assert_close(model.factor_likelihood(0).sum(0), torch.ones(2))
    assert (model.factor_likelihood(0) >= 0).all()
