"""Invariants of the batched model: normalisation, softmax invariance, batch = per-agent."""

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from aiflow.discrete import (
    CategoricalModel,
    enumerate_plans,
    factor_sequences,
    plan_posterior,
    sequence_marginals,
)


def random_model(seed: int, state_sizes=(2, 3, 2), outcome_sizes=(2, 3, 4), controls=(2, 3, 1), policy_len=2):
    generator = torch.Generator().manual_seed(seed)
    A = [torch.rand(r, m, generator=generator) + 0.05 for r, m in zip(outcome_sizes, state_sizes, strict=True)]
    A = [a / a.sum(0) for a in A]
    B = [torch.rand(n, m, m, generator=generator) + 0.05 for n, m in zip(controls, state_sizes, strict=True)]
    B = [b / b.sum(1, keepdim=True) for b in B]
    C = [torch.rand(r, generator=generator) * 2 for r in outcome_sizes]
    D = [torch.softmax(torch.randn(m, generator=generator), 0) for m in state_sizes]
    return CategoricalModel(A, B, C, D, policy_len=policy_len, preference_mode="probability")


def random_observation(model: CategoricalModel, batch: int, seed: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    indices = torch.stack([torch.randint(-1, r, (batch,), generator=generator) for r in model.outcome_sizes], 1)
    return model.observation_from_indices(indices)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), batch=st.integers(1, 6))
def test_posteriors_and_plan_posterior_sum_to_one(seed, batch):
    model = random_model(seed)
    out = model(random_observation(model, batch, seed))
    torch.testing.assert_close(out["posterior"].sum(-1), torch.ones(batch, model.num_factors))
    torch.testing.assert_close(out["plan_posterior"].sum(-1), torch.ones(batch))
    torch.testing.assert_close(out["average_states"].sum(-1), torch.ones(batch, model.num_factors, 3))
    torch.testing.assert_close(out["prior_next"].sum(-1), torch.ones(batch, model.num_factors))


def test_padded_states_have_zero_probability():
    model = random_model(0)
    out = model(random_observation(model, 4, 0))
    assert (out["posterior"][:, 0, 2] == 0).all() and (out["posterior"][:, 2, 2] == 0).all()


@settings(max_examples=25, deadline=None)
@given(shift=st.floats(-50, 50), seed=st.integers(0, 1000))
def test_plan_posterior_is_invariant_to_a_constant_shift(shift, seed):
    generator = torch.Generator().manual_seed(seed)
    G, F = torch.randn(3, 7, generator=generator) * 3, torch.randn(3, 7, generator=generator)
    log_e = torch.log_softmax(torch.randn(7, generator=generator), 0)
    torch.testing.assert_close(plan_posterior(G + shift, F, log_e), plan_posterior(G, F, log_e), atol=1e-5, rtol=0)
    torch.testing.assert_close(plan_posterior(G, F - shift, log_e), plan_posterior(G, F, log_e), atol=1e-5, rtol=0)


def test_batched_results_equal_per_agent_results():
    model = random_model(3)
    observation = random_observation(model, 5, 3)
    batched = model(observation)
    for i in range(5):
        single = model(observation[i : i + 1])
        for key in ("posterior", "free_energy", "expected_free_energy", "plan_posterior", "average_states"):
            torch.testing.assert_close(batched[key][i : i + 1], single[key], atol=1e-5, rtol=1e-5)


def test_factorised_plan_evaluation_equals_explicit_per_plan_rollout():
    model = random_model(7)
    observation = random_observation(model, 2, 7)
    out = model(observation)
    log_c = model.log_preference_of(None)
    A, Bm = model.likelihood, model.transition
    posterior = out["posterior"]
    for p in range(model.num_plans):
        total = torch.zeros(2)
        for f in range(model.num_factors):
            state = posterior[:, f]
            for tau in range(model.plans.shape[1]):
                state = state @ Bm[f, model.plans[p, tau, f]].T
                for g in torch.nonzero(model.modality_factor == f).flatten().tolist():
                    o = state @ A[g].T
                    reward = (o * (torch.log(o + torch.exp(torch.tensor(-16.0))) - log_c[g])).sum(-1)
                    entropy = -(A[g] * torch.log(A[g] + torch.exp(torch.tensor(-16.0)))).sum(0)
                    total += reward + state @ entropy
        torch.testing.assert_close(out["expected_free_energy"][:, p], total, atol=1e-4, rtol=1e-5)


def test_enumerate_plans_counts_1024_for_the_benchmark_model():
    plans = enumerate_plans([2] * 5, 2)
    assert plans.shape == (1024, 2, 5)
    sequences, index = factor_sequences(plans)
    assert sequences.shape == (5, 4, 2)
    torch.testing.assert_close(sequences[torch.arange(5)[None, :], index], plans.permute(0, 2, 1))


def test_sequence_marginals_sum_plan_probabilities_per_sequence():
    plans = enumerate_plans([2, 3], 1)
    sequences, index = factor_sequences(plans)
    q = torch.softmax(torch.randn(4, plans.shape[0]), -1)
    marginals = sequence_marginals(q, index, sequences.shape[1])
    torch.testing.assert_close(marginals.sum(-1), torch.ones(4, 2))
    torch.testing.assert_close(marginals[:, 0, 0], q[:, plans[:, 0, 0] == 0].sum(-1))


def test_model_marginals_match_the_pure_function():
    model = random_model(11)
    out = model(random_observation(model, 3, 11))
    marginals = sequence_marginals(out["plan_posterior"], model.plan_index, model.sequences.shape[1])
    states, _ = model.predict_sequences(out["posterior"])
    torch.testing.assert_close(out["average_states"], torch.einsum("bfu,bfutm->bftm", marginals, states))


def test_prefix_shared_predictions_equal_stepping_every_sequence():
    model = random_model(5, policy_len=3)
    posterior = model(random_observation(model, 2, 5))["posterior"]
    states, matrices = model.predict_sequences(posterior)  # (B, F, U, L + 1, M), (F, U, L, M, M)
    state = posterior.unsqueeze(2).expand(-1, -1, matrices.shape[1], -1)
    for tau in range(matrices.shape[2]):
        torch.testing.assert_close(states[:, :, :, tau], state)
        state = torch.einsum("fuij,bfuj->bfui", matrices[:, :, tau], state)
    torch.testing.assert_close(states[:, :, :, -1], state)
