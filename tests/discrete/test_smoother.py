"""The window smoother infer_states equals brute-force enumeration of the joint, missing observations anywhere."""

import itertools

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from aiflow.discrete import infer_states, log_likelihood, log_stable


def enumerate_marginals(log_prior, log_likelihoods, transitions):
    """``q(s_tau) ∝ sum over all paths of D(s_1) prod B(s_{tau+1} | s_tau) prod exp(ll_tau(s_tau))`` (float64)."""
    steps, m = log_likelihoods.shape
    marginals = torch.zeros(steps, m, dtype=torch.float64)
    for path in itertools.product(range(m), repeat=steps):
        log_p = log_prior[path[0]] + sum(log_likelihoods[t, s] for t, s in enumerate(path))
        log_p = log_p + sum(torch.log(transitions[t, path[t + 1], path[t]]) for t in range(steps - 1))
        for t, s in enumerate(path):
            marginals[t, s] += log_p.exp()
    return marginals / marginals.sum(-1, keepdim=True)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 100_000),
    m=st.integers(2, 3),
    r=st.integers(2, 3),
    steps=st.integers(2, 5),
    missing=st.lists(st.booleans(), min_size=5, max_size=5),
)
def test_smoother_equals_enumeration_of_the_joint(seed, m, r, steps, missing):
    generator = torch.Generator().manual_seed(seed)
    A = torch.rand(r, m, generator=generator, dtype=torch.float64) + 0.02
    A = A / A.sum(0)
    B = torch.rand(steps - 1, m, m, generator=generator, dtype=torch.float64) + 0.02
    B = B / B.sum(1, keepdim=True)
    D = torch.softmax(torch.randn(m, generator=generator, dtype=torch.float64), 0)
    outcomes = torch.randint(0, r, (steps,), generator=generator)
    observations = torch.nn.functional.one_hot(outcomes, r).double() * (~torch.tensor(missing[:steps]))[:, None]
    ll = log_likelihood(A, observations)
    exact = enumerate_marginals(log_stable(D), ll, B)
    torch.testing.assert_close(infer_states(log_stable(D), ll, B), exact, atol=1e-9, rtol=0)


def test_missing_step_followed_by_observations_keeps_their_evidence():
    """The case of the issue: o_1 missing, then two observed steps; float32 as the library runs it."""
    A = torch.tensor([[0.8, 0.3], [0.2, 0.7]])
    B = torch.tensor([[0.7, 0.2], [0.3, 0.8]]).expand(2, 2, 2)
    D = torch.tensor([0.6, 0.4])
    observations = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    ll = log_likelihood(A, observations)
    exact = enumerate_marginals(log_stable(D).double(), ll.double(), B.double()).float()
    torch.testing.assert_close(infer_states(log_stable(D), ll, B), exact, atol=1e-6, rtol=0)
