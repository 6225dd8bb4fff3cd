"""Modalities and transitions that depend on several factors: exact posterior against the joint, EFE against an
explicit joint rollout, mean-field fallback, and the independent case unchanged."""

import itertools

import torch

from aiflow.discrete import CategoricalModel


def _coupled_model(seed: int, joint_limit: int = 4096, coupled_transition: bool = False):
    generator = torch.Generator().manual_seed(seed)

    def categorical(*shape):
        x = torch.rand(*shape, generator=generator) + 0.05
        return x / x.sum(0, keepdim=True)

    A = [categorical(3, 2, 3), categorical(2, 3)]  # modality 0 on factors (0, 1), modality 1 on factor 1
    if coupled_transition:
        B = [categorical(2, 2, 2, 3).transpose(0, 1).contiguous(), categorical(3, 3, 2).movedim(-1, 0)]
        B_deps = [[0, 1], [1]]
    else:
        B = [categorical(2, 2, 2).movedim(-1, 0), categorical(3, 3, 2).movedim(-1, 0)]
        B_deps = None
    C = [torch.rand(3, generator=generator), torch.rand(2, generator=generator)]
    D = [categorical(2), categorical(3)]
    return CategoricalModel(
        A,
        B,
        C,
        D,
        preference_mode="probability",
        likelihood_dependencies=[[0, 1], [1]],
        transition_dependencies=B_deps,
        policy_len=2,
        joint_limit=joint_limit,
        transition_layout="control_first",
    )


def test_posterior_equals_the_marginals_of_the_enumerated_joint():
    model = _coupled_model(0)
    observation = model.observation_from_indices([[2, 1], [0, -1], [-1, -1]])
    posterior = model.infer_states(observation, model.initial_state)
    A0, A1 = model.factor_likelihood(0), model.factor_likelihood(1)
    D = model.initial_state
    for b, (o0, o1) in enumerate([(2, 1), (0, None), (None, None)]):
        joint = torch.zeros(2, 3)
        for s0, s1 in itertools.product(range(2), range(3)):
            p = D[0, s0] * D[1, s1]
            p = p * (A0[o0, s0, s1] if o0 is not None else 1.0) * (A1[o1, s1] if o1 is not None else 1.0)
            joint[s0, s1] = p
        joint = joint / joint.sum()
        torch.testing.assert_close(posterior[b, 0, :2], joint.sum(1), atol=1e-5, rtol=0)
        torch.testing.assert_close(posterior[b, 1], joint.sum(0), atol=1e-5, rtol=0)


def test_mean_field_posterior_is_close_when_the_joint_is_too_large_to_enumerate():
    exact, approximate = _coupled_model(1), _coupled_model(1, joint_limit=1)
    observation = exact.observation_from_indices([[2, 1], [0, 0]])
    q_exact = exact.infer_states(observation, exact.initial_state)
    q_mean_field = approximate.infer_states(observation, approximate.initial_state)
    torch.testing.assert_close(q_mean_field.sum(-1), torch.ones(2, 2))
    assert (q_mean_field - q_exact).abs().max() < 0.05


def test_expected_free_energy_equals_an_explicit_joint_rollout_per_plan():
    model = _coupled_model(2)
    belief = model.infer_states(model.observation_from_indices([[1, 0]]), model.initial_state)
    _, G = model.infer_policies(belief)
    A0, A1 = model.factor_likelihood(0), model.factor_likelihood(1)
    B0, B1 = model.factor_transition(0), model.factor_transition(1)
    log_c = model.log_preference
    for p in range(model.num_plans):
        joint = belief[0, 0, :2, None] * belief[0, 1, None, :]
        total = 0.0
        for tau in range(2):
            a0, a1 = model.plans[p, tau]
            joint = B0[a0] @ joint @ B1[a1].T  # independent transitions: q(s0', s1') = B0 q B1^T
            for A, o_dims, lc in ((A0, joint, log_c[0, :3]), (A1, joint.sum(0), log_c[1, :2])):
                o = (A * o_dims).reshape(A.shape[0], -1).sum(-1)
                entropy = -(A * torch.log(A + torch.exp(torch.tensor(-16.0)))).sum(0)
                total += (o * (torch.log(o + torch.exp(torch.tensor(-16.0))) - lc)).sum() + (entropy * o_dims).sum()
        assert abs(float(G[0, p]) - float(total)) < 1e-4


def test_transition_that_depends_on_another_factor_moves_with_that_factors_belief():
    model = _coupled_model(3, coupled_transition=True)
    out = model(model.observation_from_indices([[0, 1], [2, 0]]))
    B0 = model.factor_transition(0)  # (n, 2, 2, 3): next s0 given (s0, s1)
    q0, q1 = out["posterior"][:, 0, :2], out["posterior"][:, 1]
    expected = torch.einsum("bijk,bj,bk->bi", B0[out["action"][:, 0]], q0, q1)
    torch.testing.assert_close(out["prior_next"][:, 0, :2], expected)
    torch.testing.assert_close(out["plan_posterior"].sum(-1), torch.ones(2))
    torch.testing.assert_close(out["average_states"].sum(-1), torch.ones(2, 2, 3))


def test_single_factor_dependency_lists_use_the_independent_fast_path():
    A = [torch.eye(2), torch.eye(3)]
    B = [torch.eye(2).expand(2, 2, 2).clone(), torch.eye(3).unsqueeze(0)]
    model = CategoricalModel(A, B, likelihood_dependencies=[[0], [1]], transition_layout="control_first")
    assert model.independent


def test_lean_step_over_the_joint_equals_forward():
    for model in (_coupled_model(4), _coupled_model(5, coupled_transition=True)):
        observation = model.observation_from_indices([[2, 1], [0, -1], [-1, -1]])
        prior = model.initial_state.expand(3, -1, -1)
        with torch.no_grad():
            reference = model.differentiable_forward(observation, prior)
            action, prior_next, posterior, q_pi = model.lean_step(compile=False)(observation, prior)
        assert torch.equal(action, reference["action"])
        torch.testing.assert_close(posterior, reference["posterior"])
        torch.testing.assert_close(q_pi, reference["plan_posterior"])
        torch.testing.assert_close(prior_next, reference["prior_next"])
