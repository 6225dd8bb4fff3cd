"""pymdp's own test cases run through aiflow's public API, side by side with pymdp 1.0.5.

Each test builds the inputs of a case of pymdp's test suite (``test/test_fpi.py``, ``test_inference*.py``,
``test_control*.py``, ``test_learning*.py``, ``test_agent*.py``), runs pymdp's pure functions on them and aiflow's
public API on the same numbers, and asserts they agree. pymdp runs in float32 (JAX's default), aiflow in float64;
the tolerances below are float32's. Where the two libraries differ by a documented convention (the log-preference
shift of G, the exact posterior of several factors, the novelty weights) the test makes the documented equivalent
call and checks the stated relation (docs/migration/from-pymdp.md).
"""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from aiflow.discrete import (
    ActiveInferenceAgent,
    CategoricalModel,
    ambiguity,
    from_pymdp,
    infer_states,
    infer_states_fixed_point,
    log_likelihood,
    log_stable,
    novelty_weights,
    predict_plan_states,
    predicted_observations,
    risk,
    select_action,
    update_initial_concentration,
    update_likelihood_concentration,
    update_transition_concentration,
)

pymdp = pytest.importorskip("pymdp")  # one import for the module: JAX starts once
jnp = pytest.importorskip("jax.numpy")
from pymdp import algos, control, learning, utils  # noqa: E402
from pymdp import maths as pymdp_maths  # noqa: E402

ATOL = 2e-5  # float32 (pymdp) against float64 (aiflow)
DTYPE = torch.float64


# ----------------------------------------------------------------------------------------------- random models
def random_categorical(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Columns (axis 0) drawn from a flat Dirichlet."""
    x = rng.gamma(1.0, size=shape)
    return x / x.sum(axis=0, keepdims=True)


def random_model(rng, num_obs, num_states, num_controls, A_deps=None, B_deps=None):
    """pymdp-layout A ``(r, *m_deps)``, B ``(m, *m_deps, n)``, C (log-preferences), D."""
    A_deps = A_deps or [list(range(len(num_states))) for _ in num_obs]
    B_deps = B_deps or [[f] for f in range(len(num_states))]
    A = [random_categorical(rng, (r, *[num_states[d] for d in deps])) for r, deps in zip(num_obs, A_deps, strict=True)]
    B = [
        random_categorical(rng, (num_states[f], *[num_states[d] for d in deps], num_controls[f]))
        for f, deps in enumerate(B_deps)
    ]
    C = [rng.normal(size=r) for r in num_obs]
    D = [random_categorical(rng, (m,)) for m in num_states]
    return A, B, C, D, A_deps, B_deps


def jax_list(arrays):
    return [jnp.asarray(np.asarray(a, dtype=np.float32)) for a in arrays]


def one_hot(index: int, size: int) -> np.ndarray:
    return np.eye(size)[index]


def aiflow_belief(qs) -> list[torch.Tensor]:
    return [torch.tensor(np.asarray(q), dtype=DTYPE) for q in qs]


def marginals_of(model: CategoricalModel, belief: torch.Tensor) -> list[np.ndarray]:
    """The unpadded factor marginals of agent 0 of a ``(B, F, M)`` belief."""
    return [belief[0, f, :m].numpy() for f, m in enumerate(model.state_sizes)]


# ------------------------------------------------------------------------------ state inference (test_fpi.py)
def test_fpi_one_factor_is_exact_bayes():
    """pymdp's single-factor FPI is one exact Bayes step; aiflow's infer_states gives the same posterior."""
    rng = np.random.default_rng(0)
    num_obs = [3, 4, 2]  # test_factorized_fpi_one_factor_multi_modality (one modality is the case G = 1 of it)
    A, B, C, D, A_deps, B_deps = random_model(rng, num_obs, [4], [2])
    obs = [one_hot(rng.integers(r), r) for r in num_obs]
    expected = algos.run_factorized_fpi(jax_list(A), jax_list(obs), jax_list(D), A_deps, num_iter=16)
    model = from_pymdp(A, B, C, D, dtype=DTYPE)
    observation = torch.tensor(np.stack([np.pad(o, (0, max(num_obs) - len(o))) for o in obs]))[None]
    agent = ActiveInferenceAgent(model)
    posterior = agent.infer_states(observation)
    np.testing.assert_allclose(marginals_of(model, posterior)[0], np.asarray(expected[0]), atol=ATOL)
    # the fixed-point update over a window of one step, for any number of iterations (pymdp's num_iter)
    log_l = sum(log_likelihood(torch.tensor(a), torch.tensor(o)) for a, o in zip(A, obs, strict=True))
    for iterations in (1, 4):
        window = infer_states_fixed_point(log_stable(torch.tensor(D[0])), log_l[None], torch.zeros(0, 4, 4), iterations)
        pymdp_q = algos.run_vanilla_fpi(jax_list(A), jax_list(obs), jax_list(D), num_iter=iterations)
        np.testing.assert_allclose(window[0].numpy(), np.asarray(pymdp_q[0]), atol=ATOL)


@pytest.mark.parametrize(
    ("num_obs", "A_deps"),
    [
        ([6], [[0, 1]]),  # test_factorized_fpi_multi_factor_one_modality
        ([3, 4], [[0, 1], [0, 1]]),  # multi_factor_multi_modality
        ([4, 3, 2], [[0], [1], [0, 1]]),  # multi_factor_multi_modality_with_condind
    ],
    ids=["one_modality", "multi_modality", "condind"],
)
def test_fpi_several_factors_mean_field(num_obs, A_deps):
    """Several factors: pymdp's mean-field fixed point is aiflow's (``joint_limit=1``) once both have converged.

    aiflow's default is the exact joint posterior (documented); ``joint_limit=1`` asks for the mean-field fixed
    point pymdp iterates. pymdp sweeps in parallel from uniform beliefs for ``num_iter`` iterations, aiflow in turn
    from the prior for 16 sweeps: the fixed points agree, the 16-iteration states need not.
    """
    rng = np.random.default_rng(1)
    num_states = [3, 2]
    A, B, C, D, A_deps, B_deps = random_model(rng, num_obs, num_states, [2, 1], A_deps=A_deps)
    obs = [one_hot(rng.integers(r), r) for r in num_obs]
    expected = algos.run_factorized_fpi(jax_list(A), jax_list(obs), jax_list(D), A_deps, num_iter=200)
    model = from_pymdp(A, B, C, D, A_dependencies=A_deps, dtype=DTYPE, joint_limit=1)
    observation = model.observation_from_indices(torch.tensor([[int(o.argmax()) for o in obs]]))
    posterior = marginals_of(model, model.infer_states(observation, model.initial_state[None]))
    for f in range(2):
        np.testing.assert_allclose(posterior[f], np.asarray(expected[f]), atol=1e-4)


def test_fpi_several_factors_exact_default_is_the_joint_posterior():
    """aiflow's default for several factors (the exact marginals of the joint posterior) against brute-force Bayes;
    pymdp's mean-field is the approximation of it that ``joint_limit=1`` reproduces (test above)."""
    rng = np.random.default_rng(2)
    A, B, C, D, A_deps, _ = random_model(rng, [3, 4], [3, 2], [2, 1])
    obs_index = [2, 1]
    joint = D[0][:, None] * D[1][None, :]
    for a, o in zip(A, obs_index, strict=True):
        joint = joint * a[o]
    joint /= joint.sum()
    model = from_pymdp(A, B, C, D, A_dependencies=A_deps, dtype=DTYPE)
    posterior = marginals_of(
        model, model.infer_states(model.observation_from_indices(torch.tensor([obs_index])), model.initial_state[None])
    )
    # 1e-6: aiflow's ln(x + e^-16) moves a likelihood of 0.1 by 1e-6 of its log
    np.testing.assert_allclose(posterior[0], joint.sum(1), atol=1e-6)
    np.testing.assert_allclose(posterior[1], joint.sum(0), atol=1e-6)


def test_fpi_missing_observation_carries_no_evidence():
    """A missing modality: pymdp's all-zero categorical observation adds no log-likelihood; aiflow's index -1 (an
    all-zero vector) neither."""
    rng = np.random.default_rng(3)
    num_obs = [3, 4]
    A, B, C, D, A_deps, _ = random_model(rng, num_obs, [4], [2], A_deps=[[0], [0]])
    obs = [one_hot(1, 3), np.zeros(4)]
    expected = algos.run_factorized_fpi(jax_list(A), jax_list(obs), jax_list(D), A_deps, num_iter=1)
    model = from_pymdp(A, B, C, D, dtype=DTYPE)
    observation = model.observation_from_indices(torch.tensor([[1, -1]]))
    posterior = marginals_of(model, model.infer_states(observation, model.initial_state[None]))
    np.testing.assert_allclose(posterior[0], np.asarray(expected[0]), atol=ATOL)


# -------------------------------------------------------------------- control: expected states, obs and G
@pytest.mark.parametrize("policy_len", [1, 3])
def test_expected_states_and_obs_along_a_policy(policy_len):
    """test_get_expected_states / test_get_expected_obs_factorized: predicted marginals and outcomes of a plan,
    with a transition that depends on two factors (test_get_expected_states_interactions_multi_factor)."""
    rng = np.random.default_rng(4)
    num_states, num_controls = [3, 2], [2, 3]
    A_deps, B_deps = [[0], [0, 1]], [[0, 1], [1]]
    A, B, C, D, A_deps, B_deps = random_model(rng, [4, 3], num_states, num_controls, A_deps, B_deps)
    qs = [random_categorical(rng, (m,)) for m in num_states]
    policy = rng.integers(0, num_controls, size=(policy_len, 2))
    model = from_pymdp(A, B, C, D, A_dependencies=A_deps, B_dependencies=B_deps, dtype=DTYPE)
    transitions = [model.factor_transition(f) for f in range(2)]
    states = predict_plan_states(aiflow_belief([q[None] for q in qs]), transitions, torch.tensor(policy)[None], B_deps)
    q = jax_list(qs)
    for t in range(policy_len):
        q = control.compute_expected_state(q, jax_list(B), policy[t], B_deps)
        qo = control.compute_expected_obs(q, jax_list(A), A_deps)
        for f in range(2):
            np.testing.assert_allclose(states[f][0, 0, t].numpy(), np.asarray(q[f]), atol=ATOL)
        o_first = predicted_observations(model.factor_likelihood(0), states[0][0, 0, t])
        np.testing.assert_allclose(o_first.numpy(), np.asarray(qo[0]), atol=ATOL)


def test_info_gain_and_utility_are_minus_risk_and_ambiguity():
    """test_state_info_gain / test_expected_utility: pymdp's info gain ``H[o] - E_s H[A]`` is minus aiflow's
    (risk under a flat C + ambiguity); its utility ``o^T C`` is aiflow's risk under a flat C minus the risk under
    ``ln C``."""
    rng = np.random.default_rng(5)
    A, B, C, D, A_deps, _ = random_model(rng, [5], [4], [2], A_deps=[[0]])
    qs = [random_categorical(rng, (4,))]
    qo = control.compute_expected_obs(jax_list(qs), jax_list(A), A_deps)
    info_gain = float(control.compute_info_gain(jax_list(qs), qo, jax_list(A), A_deps))
    utility = float(control.compute_expected_utility(qo, jax_list(C)))
    likelihood, state = torch.tensor(A[0]), torch.tensor(qs[0])
    o = predicted_observations(likelihood, state)
    flat = torch.zeros(5, dtype=DTYPE)
    assert -(risk(o, flat) + ambiguity(likelihood, state)).item() == pytest.approx(info_gain, abs=ATOL)
    assert (risk(o, flat) - risk(o, torch.tensor(C[0]))).item() == pytest.approx(utility, abs=ATOL)


POLICY_CASES = {
    # name: num_obs, num_states, num_controls, A_deps, B_deps, policy_len
    "one_factor_len3": ([3], [3], [3], [[0]], [[0]], 3),
    "multi_factor_multi_modality": ([3, 4], [3, 2], [2, 2], None, None, 2),
    "factorized_A": ([3, 4, 2], [3, 2], [3, 2], [[0], [1], [0, 1]], None, 2),
    "interactions_in_B": ([3, 2], [3, 2], [2, 2], [[0], [1]], [[0, 1], [1]], 2),
}


@pytest.mark.parametrize("case", sorted(POLICY_CASES))
def test_update_posterior_policies(case):
    """test_update_posterior_policies_* (utility + state info gain, E habits, gamma, a given policy set, every other
    one of pymdp's construct_policies): pymdp's q(pi) equals aiflow's;
    pymdp's -G (its neg_efe) plus aiflow's G is the log-normaliser of C per modality and step (the documented shift
    of ln C), the same for every plan."""
    num_obs, num_states, num_controls, A_deps, B_deps, policy_len = POLICY_CASES[case]
    rng = np.random.default_rng(6)
    A, B, C, D, A_deps, B_deps = random_model(rng, num_obs, num_states, num_controls, A_deps, B_deps)
    policies = control.construct_policies([b.shape[-1] for b in B], policy_len=policy_len)  # pymdp's own policies
    policies = np.asarray(policies)[::2]  # a given subset (pymdp's policies argument)
    E = random_categorical(rng, (len(policies),))
    model = from_pymdp(
        A, B, C, D, E, A_dependencies=A_deps, B_dependencies=B_deps, policies=policies, gamma=2.5, dtype=DTYPE
    )
    qs = [random_categorical(rng, (m,)) for m in num_states]
    q_pi, neg_efe = control.update_posterior_policies(
        jnp.asarray(policies),
        jax_list(qs),
        jax_list(A),
        jax_list(B),
        jax_list(C),
        jnp.asarray(E, dtype=jnp.float32),
        None,
        None,
        A_deps,
        B_deps,
        gamma=2.5,
    )
    aiflow_q_pi, G = model.infer_policies(aiflow_belief(qs))
    np.testing.assert_allclose(aiflow_q_pi[0].numpy(), np.asarray(q_pi), atol=ATOL)
    shift = policy_len * sum(float(np.log(np.exp(c).sum())) for c in C)
    np.testing.assert_allclose(G[0].numpy() + np.asarray(neg_efe), shift, atol=1e-4)


def test_update_posterior_policies_without_utility_is_no_preference():
    """test_update_posterior_policies_states_infogain (``use_utility=False``): aiflow without preferences (``C=None``)
    keeps the state information gain only, so its G is exactly pymdp's -neg_efe and the plan posteriors agree."""
    rng = np.random.default_rng(17)
    A, B, C, D, A_deps, B_deps = random_model(rng, [3, 4], [3, 2], [2, 2], [[0], [0, 1]])
    model = from_pymdp(A, B, None, D, A_dependencies=A_deps, policy_len=2, gamma=3.0, dtype=DTYPE)
    qs = [random_categorical(rng, (m,)) for m in (3, 2)]
    q_pi, neg_efe = control.update_posterior_policies(
        jnp.asarray(model.plans.numpy()),
        jax_list(qs),
        jax_list(A),
        jax_list(B),
        jax_list(C),
        jnp.full(model.num_plans, 1.0 / model.num_plans),
        None,
        None,
        A_deps,
        B_deps,
        gamma=3.0,
        use_utility=False,
    )
    aiflow_q_pi, G = model.infer_policies(aiflow_belief(qs))
    np.testing.assert_allclose(aiflow_q_pi[0].numpy(), np.asarray(q_pi), atol=ATOL)
    np.testing.assert_allclose(G[0].numpy(), -np.asarray(neg_efe), atol=ATOL)


@pytest.mark.parametrize("independent", [True, False], ids=["independent", "dependency_lists"])
def test_update_posterior_policies_agent_loop(independent):
    """test_agent_infer_states / test_actinfloop_factorized / test_agent_with_interactions_in_B: a few steps of
    infer_states, infer_policies and a deterministic action (pymdp's marginal argmax), the prior carried as
    ``B_a q(s)``, equal step by step; through the agent's three calls and through its one-call ``step`` (the
    tabulated step where the model has one). With dependency lists aiflow's mean-field (``joint_limit=1``)."""
    rng = np.random.default_rng(7)
    num_obs, num_states, num_controls = [3, 4], [3, 2], [2, 2]
    A_deps, B_deps = ([[0], [1]], None) if independent else ([[0], [0, 1]], [[0, 1], [1]])
    A, B, C, D, A_deps, B_deps = random_model(rng, num_obs, num_states, num_controls, A_deps, B_deps)
    model = from_pymdp(
        A, B, C, D, A_dependencies=A_deps, B_dependencies=B_deps, policy_len=2, gamma=4.0, dtype=DTYPE, joint_limit=1
    )
    agent, stepper = ActiveInferenceAgent(model), ActiveInferenceAgent(model)
    policies = jnp.asarray(model.plans.numpy())
    E = jnp.full(model.num_plans, 1.0 / model.num_plans)
    prior = jax_list(D)
    for step in range(4):
        obs_index = [int(rng.integers(r)) for r in num_obs]
        qs = algos.run_factorized_fpi(
            jax_list(A),
            jax_list([one_hot(o, r) for o, r in zip(obs_index, num_obs, strict=True)]),
            prior,
            A_deps,
            num_iter=64,
        )
        q_pi, _ = control.update_posterior_policies(
            policies, qs, jax_list(A), jax_list(B), jax_list(C), E, None, None, A_deps, B_deps, gamma=4.0
        )
        action = control.sample_action(policies, num_controls, q_pi, action_selection="deterministic")
        prior = control.compute_expected_state(qs, jax_list(B), action, B_deps)

        observation = model.observation_from_indices(torch.tensor([obs_index]))
        posterior = agent.infer_states(observation)
        aiflow_q_pi, _ = agent.infer_policies()
        aiflow_action = agent.sample_action("marginal")
        with torch.no_grad():
            result = stepper.step(observation, action_mode="marginal")
        for f in range(2):
            np.testing.assert_allclose(marginals_of(model, posterior)[f], np.asarray(qs[f]), atol=1e-4)
            np.testing.assert_allclose(marginals_of(model, result["posterior"])[f], np.asarray(qs[f]), atol=1e-4)
        np.testing.assert_allclose(aiflow_q_pi[0].numpy(), np.asarray(q_pi), atol=1e-4)
        np.testing.assert_allclose(result["plan_posterior"][0].numpy(), np.asarray(q_pi), atol=1e-4)
        assert aiflow_action[0].tolist() == np.asarray(action).tolist(), f"step {step}"
        assert result["action"][0].tolist() == np.asarray(action).tolist(), f"step {step}"


# ------------------------------------------------------------------------------------------ action selection
def test_deterministic_action_is_the_marginal_argmax_with_first_index_ties():
    """test_sample_action / test_deterministic_action_sampling_equal_value: "deterministic" is aiflow's
    ``"marginal"``; equal marginals go to the lowest control in both."""
    rng = np.random.default_rng(8)
    plans = torch.tensor([[[a, b]] for a in range(3) for b in range(2)])  # (6, 1, 2)
    for q in [random_categorical(rng, (6,)), np.full(6, 1 / 6)]:
        expected = control.sample_action(jnp.asarray(plans.numpy()), [3, 2], jnp.asarray(q, dtype=jnp.float32))
        action = select_action(torch.tensor(q)[None], plans, "marginal")
        assert action[0].tolist() == np.asarray(expected).tolist()
        best_plan = control.sample_policy(jnp.asarray(plans.numpy()), jnp.asarray(q, dtype=jnp.float32))
        assert select_action(torch.tensor(q)[None], plans, "max_plan")[0].tolist() == np.asarray(best_plan).tolist()


def test_stochastic_action_frequencies():
    """test_stochastic_action_unidimensional_control / test_agent_with_input_alpha: "stochastic" draws each factor's
    control from ``softmax(alpha ln q_f(u))`` (pymdp's get_marginals); aiflow's ``"sample_marginal"`` draws from the
    same distribution (20 000 draws, 4 standard errors)."""
    rng = np.random.default_rng(9)
    plans = torch.tensor([[[a]] for a in range(4)])
    q = random_categorical(rng, (4,))
    alpha = 2.0
    marginal = np.asarray(control.get_marginals(jnp.asarray(q, dtype=jnp.float32), jnp.asarray(plans.numpy()), [4])[0])
    target = np.exp(alpha * np.log(marginal)) / np.exp(alpha * np.log(marginal)).sum()
    draws = 20_000
    generator = torch.Generator().manual_seed(0)
    action = select_action(torch.tensor(q).expand(draws, -1), plans, "sample_marginal", generator, alpha)
    frequency = np.bincount(action[:, 0].numpy(), minlength=4) / draws
    np.testing.assert_allclose(frequency, target, atol=4 * np.sqrt(0.25 / draws))
    # test_agent_with_sampling_mode (sampling_mode="full", "stochastic"): a policy drawn from softmax(alpha ln q(pi))
    # is aiflow's "sample" (the plans here have distinct first controls, so the control's frequency is the plan's)
    action = select_action(torch.tensor(q).expand(draws, -1), plans, "sample", generator, alpha)
    frequency = np.bincount(action[:, 0].numpy(), minlength=4) / draws
    target = np.exp(alpha * np.log(q)) / np.exp(alpha * np.log(q)).sum()
    np.testing.assert_allclose(frequency, target, atol=4 * np.sqrt(0.25 / draws))


# ------------------------------------------------------------------------------------ Dirichlet learning
@pytest.mark.parametrize(
    ("num_states", "A_deps"), [([3], [[0], [0]]), ([3, 2], [[0, 1], [1]])], ids=["one_factor", "multi_factor"]
)
@pytest.mark.parametrize("lr", [1.0, 0.3])
@pytest.mark.parametrize("learned", [(0, 1), (1,)], ids=["all_modalities", "some_modalities"])
def test_update_pA(num_states, A_deps, lr, learned):
    """test_update_pA_* / test_update_observation_likelihood_*: ``pA + lr * o ⊗ q(s_deps)`` summed over a sequence
    (pymdp's time axis is aiflow's batch of agents), the expected A refreshed from it; ``pA = [None, pA_1]``
    learns modality 1 only (test_update_pA_*_some_modalities)."""
    rng = np.random.default_rng(10)
    num_obs, steps = [4, 3], 5
    A, B, C, D, A_deps, _ = random_model(rng, num_obs, num_states, [2] * len(num_states), A_deps)
    pA = [rng.gamma(2.0, size=a.shape) + 0.1 if g in learned else None for g, a in enumerate(A)]
    A = [a if p is None else p / p.sum(0, keepdims=True) for a, p in zip(A, pA, strict=True)]  # aiflow: A = E[pA]
    obs_index = np.stack([rng.integers(r, size=steps) for r in num_obs], axis=1)  # (T, G)
    qs = [random_categorical(rng, (m, steps)).T for m in num_states]  # (T, m)
    obs = [np.eye(r)[obs_index[:, g]] for g, r in enumerate(num_obs)]
    qA, E_qA = learning.update_obs_likelihood_dirichlet(
        [None if p is None else jnp.asarray(p, dtype=jnp.float32) for p in pA],
        jax_list(A),
        jax_list(obs),
        jax_list(qs),
        A_dependencies=A_deps,
        categorical_obs=True,
        num_obs=num_obs,
        lr=lr,
    )
    for g in learned:  # the pure update
        value = update_likelihood_concentration(
            torch.tensor(pA[g]), torch.tensor(obs[g]), [torch.tensor(qs[d]) for d in A_deps[g]], lr
        )
        np.testing.assert_allclose(value.numpy(), np.asarray(qA[g]), rtol=1e-5, atol=1e-5)
    # the model's update, the posterior of the T steps handed in as a batch of T agents
    model = from_pymdp(A, B, C, D, A_dependencies=A_deps, dtype=DTYPE, pA=pA)
    observation = model.observation_from_indices(torch.tensor(obs_index))
    model.update_dirichlet(observation, [torch.tensor(q) for q in qs], learning_rate=lr)
    for g in range(2):
        if g in learned:
            np.testing.assert_allclose(model.concentration("A")[g].numpy(), np.asarray(qA[g]), rtol=1e-5, atol=1e-5)
        else:
            assert model.concentration("A")[g] is None
        np.testing.assert_allclose(model.factor_likelihood(g).detach().numpy(), np.asarray(E_qA[g]), atol=ATOL)
    # the learned model plans alike through its one-call step and infer_policies (novelty of the learned only)
    with torch.no_grad():
        result = model(observation[:1])
    q_pi, _ = model.infer_policies(result["posterior"])
    assert q_pi.shape[-1] > 1
    np.testing.assert_allclose(result["plan_posterior"].numpy(), q_pi.numpy(), atol=1e-10)


def test_update_pA_keeps_structural_zeros():
    """pymdp (and SPM) add counts only where the prior concentration is positive: a zero of ``pA`` is an impossible
    outcome and stays one (test_update_pA_* with zeros; pymdp.learning._mask_counts_to_support)."""
    pA = np.array([[1.0, 0.0], [1.0, 2.0], [0.0, 1.0]])
    obs = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # (T, r): outcomes 0 and 2
    qs = np.array([[0.3, 0.7], [0.6, 0.4]])  # (T, m)
    qA, _ = learning.update_obs_likelihood_dirichlet(
        jax_list([pA]),
        jax_list([pA / pA.sum(0)]),
        jax_list([obs]),
        jax_list([qs]),
        A_dependencies=[[0]],
        categorical_obs=True,
        num_obs=[3],
        lr=1.0,
    )
    value = update_likelihood_concentration(torch.tensor(pA), torch.tensor(obs), [torch.tensor(qs)])
    np.testing.assert_allclose(value.numpy(), np.asarray(qA[0]), atol=1e-6)
    assert value[0, 1] == 0 and value[2, 0] == 0
    # the same for transitions (pymdp's update_state_transition_dirichlet) and the initial state (legacy pD)
    pB = torch.tensor([[[1.0, 0.0], [1.0, 1.0]]])  # (n, m', m): s'=0 impossible from s=1
    counts = update_transition_concentration(
        pB, torch.tensor([0]), torch.tensor([[0.5, 0.5]]), [torch.tensor([[0.2, 0.8]])]
    )
    assert counts[0, 0, 1] == 0 and counts[0, 1, 1] > 1
    assert update_initial_concentration(torch.tensor([0.0, 1.0]), torch.tensor([[0.4, 0.6]]))[0] == 0


@pytest.mark.parametrize(
    ("num_controls", "B_deps"),
    [([3], [[0]]), ([2, 3], [[0], [1]]), ([2, 1], [[0], [1]]), ([2, 2], [[0, 1], [1]])],
    ids=["one_factor", "multi_factor", "some_controllable", "interactions"],
)
@pytest.mark.parametrize("lr", [1.0, 0.5])
def test_update_pB(num_controls, B_deps, lr):
    """test_update_pB_* / test_update_state_likelihood_*: ``pB[..., u] + lr * q(s_t) ⊗ q(s_deps, t-1)`` for the
    control taken, over a sequence; aiflow's concentration is control first (pymdp's control axis moved)."""
    rng = np.random.default_rng(11)
    num_states = [3, 2][: len(num_controls)]
    steps = 6
    A, B, C, D, _, B_deps = random_model(rng, [2], num_states, num_controls, B_deps=B_deps)
    pB = [rng.gamma(2.0, size=b.shape) + 0.1 for b in B]
    qs = [random_categorical(rng, (m, steps)).T for m in num_states]  # (T, m)
    actions = np.stack([rng.integers(n, size=steps - 1) for n in num_controls], axis=1)  # (T-1, F)
    joint = [
        [jnp.asarray(qs[f][1:], dtype=jnp.float32)] + [jnp.asarray(qs[d][:-1], dtype=jnp.float32) for d in B_deps[f]]
        for f in range(len(B))
    ]
    qB, E_qB = learning.update_state_transition_dirichlet(
        jax_list(pB), jax_list(B), joint, jnp.asarray(actions), num_controls=num_controls, lr=lr
    )
    for f in range(len(B)):
        value = update_transition_concentration(
            torch.tensor(np.moveaxis(pB[f], -1, 0)),
            torch.tensor(actions[:, f]),
            torch.tensor(qs[f][1:]),
            [torch.tensor(qs[d][:-1]) for d in B_deps[f]],
            lr,
        )
        np.testing.assert_allclose(np.moveaxis(value.numpy(), 0, -1), np.asarray(qB[f]), rtol=1e-5, atol=1e-5)
    # the model's update through from_pymdp's pB (pymdp's layout; (3, 3, 3) in the one-factor case, where a
    # control-first reading would pass every shape check), the T - 1 transitions as a batch of agents
    model = from_pymdp(
        [random_categorical(rng, (2, *num_states))],
        [p / p.sum(0, keepdims=True) for p in pB],
        A_dependencies=[list(range(len(num_states)))],
        B_dependencies=B_deps,
        dtype=DTYPE,
        pB=pB,
    )
    model.update_dirichlet(
        torch.zeros(steps - 1, 1, 2, dtype=DTYPE),  # missing observations: no A counts (none are learned here)
        [torch.tensor(q[1:]) for q in qs],
        [torch.tensor(q[:-1]) for q in qs],
        torch.tensor(actions),
        learning_rate=lr,
    )
    for f in range(len(B)):
        np.testing.assert_allclose(
            np.moveaxis(model.concentration("B")[f].numpy(), 0, -1), np.asarray(qB[f]), rtol=1e-5, atol=1e-5
        )
        np.testing.assert_allclose(
            np.moveaxis(model.factor_transition(f).detach().numpy(), 0, -1), np.asarray(E_qB[f]), atol=ATOL
        )


def test_update_pD():
    """test_update_pD (pymdp.legacy.learning.update_state_prior_dirichlet): ``pD + lr * q(s_1)``."""
    from pymdp.legacy import learning as legacy_learning

    rng = np.random.default_rng(12)
    pD = [rng.gamma(2.0, size=m) + 0.1 for m in (3, 4)]
    qs = [random_categorical(rng, (m,)) for m in (3, 4)]
    pD_obj, qs_obj = np.empty(2, dtype=object), np.empty(2, dtype=object)
    pD_obj[:], qs_obj[:] = pD, qs
    expected = legacy_learning.update_state_prior_dirichlet(pD_obj, qs_obj, lr=0.7)
    for f in range(2):
        value = update_initial_concentration(torch.tensor(pD[f]), torch.tensor(qs[f])[None], 0.7)
        np.testing.assert_allclose(value.numpy(), expected[f], atol=1e-12)
    # the model's update (initial=True), from from_pymdp's pD: D is then E[pD]
    rng_model = random_model(rng, [2], [3, 4], [1, 1])
    model = from_pymdp(rng_model[0], rng_model[1], pD=pD, dtype=DTYPE)
    model.update_dirichlet(
        torch.zeros(1, 1, 2, dtype=DTYPE), [torch.tensor(q)[None] for q in qs], learning_rate=0.7, initial=True
    )
    for f in range(2):
        np.testing.assert_allclose(model.concentration("D")[f].numpy(), expected[f], atol=1e-12)
        np.testing.assert_allclose(
            model.initial_state[f, : len(qs[f])].numpy(), expected[f] / expected[f].sum(), atol=1e-12
        )


# -------------------------------------------------------------------------- parameter information gain
def test_novelty_weights_are_the_asymptotic_form_of_pymdps_exact_weights():
    """pymdp 1.0.5's pA information gain weights ``W`` (``-spm_wnorm``, exact: digamma, Da Costa et al. 2020 D.15)
    against aiflow's ``(1/a - 1/a_0) / 2`` (D.17, its leading term): half pymdp's legacy heuristic exactly, within
    ``1 / (6 a^2)`` of the exact weights."""
    rng = np.random.default_rng(13)
    pA = rng.gamma(2.0, size=(4, 3)) * 20 + 1.0
    weights = novelty_weights(torch.tensor(pA)).numpy()
    legacy = -np.asarray(pymdp_maths.spm_wnorm(jnp.asarray(pA), exact_param_info_gain=False))
    exact = -np.asarray(pymdp_maths.spm_wnorm(jnp.asarray(pA, dtype=jnp.float32)))
    np.testing.assert_allclose(weights, legacy / 2, rtol=1e-5)
    assert np.all(np.abs(weights - exact) <= 1 / (6 * pA**2) + 1e-5)


@pytest.mark.parametrize("independent", [True, False], ids=["independent", "dependency_lists"])
def test_update_posterior_policies_with_pA_info_gain(independent):
    """test_update_posterior_policies_pA_infogain / test_param_info_gain_jax: the novelty term aiflow adds to G with
    ``likelihood_concentration`` is pymdp's pA information gain (``use_param_info_gain=True``) up to the difference
    of their weights (the test above): within ``sum_tau sum_g max 1 / (6 a^2)`` of it, for every plan."""
    rng = np.random.default_rng(14)
    num_obs, num_states, num_controls = [3, 4], [3, 2], [2, 2]
    A_deps = [[0], [1]] if independent else [[0], [0, 1]]
    A, B, C, D, A_deps, B_deps = random_model(rng, num_obs, num_states, num_controls, A_deps)
    pA = [rng.gamma(2.0, size=a.shape) * 10 + 10.0 for a in A]
    A = [p / p.sum(0, keepdims=True) for p in pA]
    qs = [random_categorical(rng, (m,)) for m in num_states]
    policy_len = 2
    kwargs = dict(A_dependencies=A_deps, policy_len=policy_len, dtype=DTYPE)
    plain = from_pymdp(A, B, C, D, **kwargs)
    novel = from_pymdp(A, B, C, D, likelihood_concentration=[torch.tensor(p) for p in pA], **kwargs)
    policies = jnp.asarray(plain.plans.numpy())
    E = jnp.full(plain.num_plans, 1.0 / plain.num_plans)
    args = (policies, jax_list(qs), jax_list(A), jax_list(B), jax_list(C), E, jax_list(pA), None, A_deps, B_deps)
    _, neg_efe = control.update_posterior_policies(*args)
    _, neg_efe_novel = control.update_posterior_policies(*args, use_param_info_gain=True)
    pymdp_gain = np.asarray(neg_efe_novel) - np.asarray(neg_efe)
    aiflow_gain = (plain.infer_policies(aiflow_belief(qs))[1] - novel.infer_policies(aiflow_belief(qs))[1])[0].numpy()
    assert np.all(pymdp_gain > 0) and np.all(aiflow_gain > 0)
    bound = policy_len * sum(float((1 / (6 * p**2)).max()) for p in pA) + 1e-5
    np.testing.assert_allclose(aiflow_gain, pymdp_gain, atol=bound)


@pytest.mark.slow  # pymdp compiles its associative scans: 5 s of JAX
def test_exact_smoothing_over_a_window():
    """test_hmm_associative_scan (hmm_smoother_scan_colstoch, pymdp's exact single-factor smoother): aiflow's
    ``infer_states`` over a window with a control per step (time-varying B) gives the same smoothed marginals,
    with a missing observation (no evidence: aiflow's constant -16) in the middle."""
    rng = np.random.default_rng(15)
    steps, m, r, n = 6, 4, 3, 2
    A = random_categorical(rng, (r, m))
    B = random_categorical(rng, (m, m, n))
    D = random_categorical(rng, (m,))
    actions = rng.integers(n, size=steps - 1)
    obs = rng.integers(r, size=steps)
    observation = torch.tensor(np.eye(r)[obs])
    observation[2] = 0.0
    log_l = log_likelihood(torch.tensor(A), observation)  # (T, m)
    transitions = torch.tensor(np.moveaxis(B[:, :, actions], -1, 0))  # (T-1, m, m), B[s', s]
    smoothed = infer_states(log_stable(torch.tensor(D)), log_l, transitions)
    expected = algos.hmm_smoother_scan_colstoch(
        jnp.asarray(D, dtype=jnp.float32),
        jnp.asarray(transitions.numpy(), dtype=jnp.float32),
        jnp.asarray(log_l.numpy(), dtype=jnp.float32),
    )[3]
    np.testing.assert_allclose(smoothed.numpy(), np.asarray(expected), atol=1e-4)


def test_distributional_observation_conventions():
    """test_agent_distributional_obs: a one-hot observation gives the same log-likelihood in both; a distribution
    over outcomes does not. pymdp (``categorical_obs=True``) uses the expected log-likelihood ``o^T ln A``, aiflow
    the log of the expected likelihood ``ln(A^T o)`` (SPM's soft evidence), documented in the migration page."""
    rng = np.random.default_rng(16)
    A = random_categorical(rng, (3, 4))
    soft = np.array([0.2, 0.5, 0.3])
    ours = log_likelihood(torch.tensor(A), torch.tensor(soft)).numpy()
    theirs = np.asarray(pymdp_maths.compute_log_likelihood_single_modality(jnp.asarray(soft), jnp.asarray(A)))
    np.testing.assert_allclose(ours, np.log(A.T @ soft + np.exp(-16)), atol=1e-12)
    np.testing.assert_allclose(theirs, soft @ np.log(A), atol=1e-5)
    hard = np.eye(3)[1]
    ours = log_likelihood(torch.tensor(A), torch.tensor(hard)).numpy()
    theirs = np.asarray(pymdp_maths.compute_log_likelihood_single_modality(jnp.asarray(hard), jnp.asarray(A)))
    np.testing.assert_allclose(ours, theirs, atol=2e-5)  # ln(A + e^-16) against ln A: 1e-5 at A = 0.01


# ------------------------------------------------------------------------------------------------ bad input
BAD_INPUTS = {
    # name: (the table pymdp's validate_normalization sees, how it is corrupted, the name aiflow's error gives)
    "A_not_normalised": ("A", lambda A, B: ([A[0] * 2], B), "likelihood A[modality=0]"),
    "A_zero_column": ("A", lambda A, B: ([A[0] * np.array([1.0, 0.0])], B), "likelihood A[modality=0]"),
    "B_not_normalised": ("B", lambda A, B: (A, [B[0] * 0.5]), "transition B[factor=0, control=0]"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_tables_fail_loudly_in_both(case):
    """test_agent_validate_normalization_raises_on_bad_A / _B and test_utils_jax's zero-filled and unnormalised
    cases: what pymdp's validate_normalization rejects, from_pymdp rejects with the table's name."""
    which, corrupt, name = BAD_INPUTS[case]
    A = [np.array([[0.9, 0.2], [0.1, 0.8]])]
    B = [np.stack([np.eye(2), np.array([[0.3, 0.6], [0.7, 0.4]])], axis=-1)]
    A, B = corrupt(A, B)
    table = A[0] if which == "A" else B[0]
    with pytest.raises(ValueError):
        utils.validate_normalization(jnp.asarray(table), axis=0, tensor_name=which)
    with pytest.raises(ValueError, match=re.escape(name)):
        from_pymdp(A, B, [np.zeros(2)], [np.array([0.5, 0.5])])
