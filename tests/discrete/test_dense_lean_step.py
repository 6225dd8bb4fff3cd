"""The dense lean step (one factor, or dependency lists with own transitions, over a small joint state) gives the
numbers of ``forward``: plan posterior, action and next prior, on the T-maze, a grid world and random models; so does
its composed form (the plans' repeated predictions grouped, ``_lean_composed``), also after the tables change."""

import pytest
import torch
from tmaze import CENTRE, CUE, CUE_LEFT, CUE_RIGHT, LEFT, LOSS, NULL, REWARD, tmaze

from aiflow.discrete import CategoricalModel, enumerate_plans, from_pymdp
from aiflow.discrete.planning import joint_prefix_tree
from benchmarks.discrete_vs_pymdp import grid_problem


def _tmaze_model():
    A, B, C, D, A_deps, B_deps = tmaze()
    return from_pymdp(A, B, C, D, A_dependencies=A_deps, B_dependencies=B_deps, policy_len=2)


def _grid_model(side: int = 7, noise: float = 0.1, policy_len: int = 3, plans=None):
    grid = grid_problem(side, noise)  # the benchmark's grid world: noisy location sensor, goal in the far corner
    return from_pymdp(grid.A, grid.B, grid.C, grid.D, A_dependencies=grid.A_dependencies,
                      B_dependencies=grid.B_dependencies, policy_len=policy_len, policies=plans)  # fmt: skip


def _categorical(generator, *shape):
    x = torch.rand(*shape, generator=generator) + 0.05
    return x / x.sum(0, keepdim=True)


def _random_joint_model(seed: int, plans=None, novelty: bool = False):
    """Two factors (3 and 2 states, 3 and 2 controls), a modality on both and one on each, own transitions."""
    generator = torch.Generator().manual_seed(seed)
    A = [_categorical(generator, 4, 3, 2), _categorical(generator, 3, 3), _categorical(generator, 2, 2)]
    B = [_categorical(generator, 3, 3, 3).movedim(-1, 0), _categorical(generator, 2, 2, 2).movedim(-1, 0)]
    C = [torch.rand(4, generator=generator), torch.rand(3, generator=generator), None]
    D = [_categorical(generator, 3), _categorical(generator, 2)]
    extra = {}
    if novelty:
        extra["likelihood_concentration"] = [a * 4.0 + 0.5 for a in A]
    return CategoricalModel(
        A,
        B,
        C,
        D,
        preference_mode="probability",
        likelihood_dependencies=[[0, 1], [0], [1]],
        plans=plans,
        policy_len=2,
        transition_layout="control_first",
        **extra,
    )


def _random_single_factor_model(seed: int, plans=None):
    generator = torch.Generator().manual_seed(seed)
    A = [_categorical(generator, 3, 5), _categorical(generator, 4, 5)]
    B = [_categorical(generator, 5, 5, 3).movedim(-1, 0)]
    C = [torch.randn(3, generator=generator), torch.randn(4, generator=generator)]
    return CategoricalModel(
        A,
        B,
        C,
        modality_factors=[0, 0],
        plans=plans,
        policy_len=3,
        preference_mode="log",
        transition_layout="control_first",
        policy_precision=2.0,
    )


def _random_observation(model, batch: int, seed: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    indices = torch.stack([torch.randint(-1, r, (batch,), generator=generator) for r in model.outcome_sizes], 1)
    return model.observation_from_indices(indices)


def _assert_equals_forward(model, observation, prior, step=None):
    with torch.no_grad():
        reference = model.differentiable_forward(observation, prior)
        action, prior_next, posterior, q_pi = (step or model.lean_step(compile=False))(observation, prior)
    torch.testing.assert_close(posterior, reference["posterior"], atol=1e-6, rtol=1e-5)
    # forward adds, with independent factors, the free energy F(pi) of the window, the same for every plan but for
    # its rounding (~1e-5 of ~16 n L); the dense step leaves it out, so the default float32 tolerance (atol 1e-5)
    torch.testing.assert_close(q_pi, reference["plan_posterior"])
    # the first control of a most likely plan of forward (plans tied to rounding may share the top)
    q = reference["plan_posterior"]
    top = q >= q.max(-1, keepdim=True).values - 2e-5
    chosen = (model.plans[None, :, 0, :] == action[:, None, :]).all(-1)  # (B, P) plans starting with the action
    assert bool((top & chosen).any(-1).all())
    if int(top.sum(-1).max()) == 1:
        assert torch.equal(action, reference["action"])
    with torch.no_grad():
        torch.testing.assert_close(prior_next, model.predict_next(reference["posterior"], action), atol=1e-6, rtol=1e-5)
    return action, prior_next


def test_tmaze_takes_the_dense_path_and_equals_forward_at_batch_one_and_more():
    model = _tmaze_model()
    assert model._dense and model._composed and not model.independent
    # 4 distinct prefix transitions (the arms are absorbing, a move forgets where it came from) and 15 distinct rows
    assert model._composed_count.shape == (16, 15)
    one = model.observation_from_indices([[CENTRE, NULL, NULL]])
    action, _ = _assert_equals_forward(model, one, model.initial_state.expand(1, -1, -1))
    assert int(action[0, 0]) == CUE
    many = model.observation_from_indices(
        [[CENTRE, NULL, NULL], [CUE, NULL, CUE_LEFT], [CUE, NULL, CUE_RIGHT], [LEFT, REWARD, NULL], [LEFT, LOSS, NULL]]
    )
    prior = model.initial_state.expand(5, -1, -1)
    _assert_equals_forward(model, many, prior)


def test_tmaze_dense_steps_carry_the_belief_as_forward_does():
    model = _tmaze_model()
    observation = model.observation_from_indices([[CENTRE, NULL, NULL], [CUE, NULL, CUE_LEFT]])
    prior = model.initial_state.expand(2, -1, -1)
    for _ in range(3):  # the carried beliefs hold probabilities near e^-64 after a few steps
        _, prior = _assert_equals_forward(model, observation, prior)


def test_grid_takes_the_dense_path_and_equals_forward_at_batch_one_and_more():
    model = _grid_model()
    assert model._dense and model.independent and model.num_plans == 125 and model._dense_reversed
    _assert_equals_forward(model, model.observation_from_indices([[0]]), model.initial_state.expand(1, -1, -1))
    observation = model.observation_from_indices([[0], [8], [24], [47], [-1], [48]])
    prior = torch.softmax(torch.randn(6, 1, 49, generator=torch.Generator().manual_seed(0)), -1)
    _assert_equals_forward(model, observation, prior)


def test_grid_with_a_sampled_plan_set_selects_the_prefixes_of_its_plans():
    plans = enumerate_plans([5], 3)[torch.randperm(125, generator=torch.Generator().manual_seed(1))[:40]]
    model = _grid_model(side=4, plans=plans.numpy())
    assert model._dense and not model._dense_reversed
    assert any(name is not None for name in model._dense_select)
    observation = model.observation_from_indices([[0], [5], [-1]])
    _assert_equals_forward(model, observation, model.initial_state.expand(3, -1, -1))


def _random_prior(model, batch, seed):
    """Random factor beliefs ``(B, F, M)``, zero on the padding."""
    generator = torch.Generator().manual_seed(seed)
    logits = torch.randn(batch, model.num_factors, model.state_mask.shape[1], generator=generator)
    prior = torch.softmax(logits, -1) * model.state_mask
    return prior / prior.sum(-1, keepdim=True)


def _plan_subsets(seed):
    """20 of the 36 two-step plans over controls (3, 2), in random order, and the 27 three-step plans of one factor
    with 3 controls, shuffled."""
    generator = torch.Generator().manual_seed(seed)
    joint_plans = enumerate_plans([3, 2], 2)
    partial = joint_plans[torch.randperm(joint_plans.shape[0], generator=generator)[:20]]
    shuffled = enumerate_plans([3], 3)[torch.randperm(27, generator=generator)]
    return partial, shuffled


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_models_take_the_dense_path_and_equal_forward(seed):
    for model in (_random_joint_model(seed), _random_single_factor_model(seed)):
        assert model._dense
        for batch in (1, 4):
            _assert_equals_forward(model, _random_observation(model, batch, seed), _random_prior(model, batch, seed))


def test_random_models_with_novelty_or_unordered_partial_or_one_step_plans_equal_forward():
    partial, shuffled = _plan_subsets(3)
    for model in (
        _random_joint_model(4, novelty=True),
        _random_joint_model(5, plans=partial),
        _random_single_factor_model(6, plans=shuffled),
        _random_single_factor_model(7, plans=shuffled[:5]),
        _random_single_factor_model(9, plans=enumerate_plans([3], 1)),
    ):
        assert model._dense
        observation = _random_observation(model, 3, 8)
        _assert_equals_forward(model, observation, model.initial_state.expand(3, -1, -1))


def test_joint_prefix_tree_numbers_children_control_major():
    plans = torch.tensor([[[1, 0], [0, 1]], [[1, 0], [2, 0]], [[0, 1], [0, 1]]])  # (P=3, L=2, F=2), n = (3, 2)
    select, leaf = joint_prefix_tree(plans, [3, 2])
    # depth 1: joint controls 2 (= (1, 0)) and 1 (= (0, 1)) -> children 2 and 1 of the root, sorted
    assert select[0].tolist() == [1, 2]
    # depth 2: child c * W_1 + w: plan 0 -> 1 * 2 + 1 = 3, plan 1 -> 4 * 2 + 1 = 9, plan 2 -> 1 * 2 + 0 = 2
    assert select[1].tolist() == [2, 3, 9]
    assert leaf.tolist() == [1, 2, 0]
    complete, _ = joint_prefix_tree(enumerate_plans([2, 3], 2), [2, 3])
    assert [s.tolist() for s in complete] == [list(range(6)), list(range(36))]


def _composed(model):
    """The model with the composed lean step, whatever its gate says."""
    assert model._dense and not model.novelty
    model._composed = model._setup_composed()
    return model


@pytest.mark.parametrize("seed", [0, 1])
def test_the_composed_step_equals_forward_on_models_without_repeated_predictions(seed):
    partial, shuffled = _plan_subsets(seed)
    models = (
        _random_joint_model(seed),
        _random_joint_model(seed + 2, plans=partial),
        _random_single_factor_model(seed),
        _random_single_factor_model(seed + 6, plans=shuffled[:5]),
        _random_single_factor_model(seed + 9, plans=enumerate_plans([3], 1)),
        _grid_model(side=3, policy_len=2),
    )
    for model in models:
        assert not model._composed  # nothing repeats (or the grid's tree is cheaper): the gate keeps the tree
        _composed(model)
        for batch in (1, 4):
            _assert_equals_forward(model, _random_observation(model, batch, seed), _random_prior(model, batch, seed))


def test_the_composed_step_groups_absorbing_states_and_retabulates_when_the_tables_change():
    A, B, C, D, A_deps, B_deps = tmaze(cue_validity=0.8)
    concentration = [torch.as_tensor(a, dtype=torch.float32) * 8.0 + 0.1 for a in A]  # no zeros: rows all differ
    model = from_pymdp(A, B, C, D, A_dependencies=A_deps, B_dependencies=B_deps, policy_len=2)
    transitions = [model.factor_transition(f) for f in range(2)]
    learning = CategoricalModel(
        [a / a.sum(0) for a in concentration],
        transitions,
        list(C),
        list(D),
        preference_mode="log",
        likelihood_dependencies=A_deps,
        transition_dependencies=B_deps,
        policy_len=2,
        transition_layout="control_first",
        likelihood_concentration=concentration,
        novelty=False,
    )
    for m in (model, learning):
        assert m._composed
        # the arms are absorbing and every move forgets where it came from: 20 prefixes, 4 distinct transitions
        assert m._composed_count.shape[0] == 16
    step = learning.lean_step(compile=False)
    observation = learning.observation_from_indices([[CENTRE, NULL, NULL], [CUE, NULL, CUE_LEFT], [LEFT, LOSS, NULL]])
    prior = learning.initial_state.expand(3, -1, -1).contiguous()
    _assert_equals_forward(learning, observation, prior, step)
    before = learning._composed_table.clone()
    with torch.no_grad():
        learning.log_preference[1, 1] += 2.0  # an in-place change of ln C: the same grouping, other tables
    _assert_equals_forward(learning, observation, prior, step)
    assert learning._composed and not torch.equal(before, learning._composed_table)
    with torch.no_grad():
        posterior = learning(observation, prior)["posterior"]
    before = learning._composed_table.clone()
    learning.update_dirichlet(observation, posterior, learning_rate=50.0)  # A changes (through .data)
    _assert_equals_forward(learning, observation, prior, step)
    # tabulated again, or (the learned rows no longer repeating enough) back to the dense rollout
    assert not learning._composed or not torch.equal(before, learning._composed_table)


def test_with_gradients_enabled_the_lean_step_rolls_out_densely_and_reaches_the_parameters():
    model = _tmaze_model()
    model.log_preference.requires_grad_(True)
    observation = model.observation_from_indices([[CENTRE, NULL, NULL], [CUE, NULL, CUE_LEFT]])
    prior = model.initial_state.detach().expand(2, -1, -1).contiguous()
    step = model.lean_step(compile=False)
    with torch.no_grad():
        *_, reference = step(observation, prior)  # the composed step
    assert reference.is_contiguous() and reference.shape == (2, 16)
    *_, q_pi = step(observation, prior)  # the dense rollout, whose tables come from the parameters
    q_pi[:, 0].sum().backward()
    assert model.log_preference.grad is not None and bool(model.log_preference.grad.abs().sum() > 0)
    torch.testing.assert_close(q_pi.detach(), reference)


@pytest.mark.slow
def test_compiled_dense_lean_step_equals_forward():
    with torch.inference_mode():
        for model, observation in (
            (_tmaze_model(), [[CENTRE, NULL, NULL], [CUE, NULL, CUE_LEFT], [LEFT, LOSS, NULL]]),
            (_grid_model(), [[0], [9], [-1]]),
        ):
            step = model.lean_step()
            for batch in (1, 3):
                indices = torch.tensor(observation[:batch])
                prior = model.initial_state.expand(batch, -1, -1).contiguous()
                for _ in range(2):
                    _, prior = _assert_equals_forward(model, model.observation_from_indices(indices), prior, step)
            if model._composed:  # the compiled step also retabulates after an in-place change of the parameters
                model.log_preference[1, 2] -= 3.0
                _assert_equals_forward(model, model.observation_from_indices(indices), prior, step)
