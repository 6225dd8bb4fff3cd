"""The tabulated step (``forward`` and ``ActiveInferenceAgent.step`` when no gradient is needed) gives the numbers of
the differentiable step on random models and on the benchmark's three models, in each of its three kinds; the
agent takes it exactly when no gradient is needed; bad inputs still fail naming the argument."""

import copy
import pickle

import pytest
import torch
from test_dense_lean_step import _random_joint_model, _random_observation, _random_prior, _random_single_factor_model

from aiflow.discrete import ActiveInferenceAgent, CategoricalModel, from_pymdp
from aiflow.discrete.flat_kernel import KERNEL_BATCH_LIMIT
from benchmarks.discrete_vs_pymdp import factors_problem, grid_problem, tmaze_problem

KEYS = ("posterior", "free_energy", "expected_free_energy", "plan_posterior", "average_states", "prior_next")


def _benchmark_model(problem):
    p = problem()
    return from_pymdp(p.A, p.B, p.C, p.D, A_dependencies=p.A_dependencies, B_dependencies=p.B_dependencies,
                      policy_len=p.policy_len)  # fmt: skip


def _categorical(generator, *shape):
    x = torch.rand(*shape, generator=generator) + 0.05
    return x / x.sum(0, keepdim=True)


def _random_independent_model(seed: int, novelty: bool = False, **kwargs):
    """Three independent factors (2, 3, 2 states; 2, 3, 1 controls), four modalities, one of them on factor 1."""
    generator = torch.Generator().manual_seed(seed)
    sizes, controls, factors = (2, 3, 2), (2, 3, 1), [0, 1, 1, 2]
    A = [_categorical(generator, r, sizes[f]) for r, f in zip((3, 2, 4, 2), factors, strict=True)]
    B = [_categorical(generator, m, m, n).movedim(-1, 0) for m, n in zip(sizes, controls, strict=True)]
    C = [torch.rand(a.shape[0], generator=generator) for a in A]
    extra = {"likelihood_concentration": [a * 4.0 + 0.5 for a in A]} if novelty else {}
    return CategoricalModel(A, B, C, modality_factors=factors, preference_mode="probability", policy_len=2,
                            transition_layout="control_first", **extra, **kwargs)  # fmt: skip


def _assert_tabulated_equals_differentiable(model, observation, prior, **kwargs):
    with torch.no_grad():
        reference = model.differentiable_forward(observation, prior, **kwargs)
        out = model(observation, prior, **kwargs)
    assert model._tabulated_cache is not None  # the tabulated step ran
    for key in KEYS:
        # forward's free energy of the window, with independent factors, is a sum of ~16 n L and rounds to ~1e-5
        torch.testing.assert_close(out[key], reference[key], atol=1e-5, rtol=1e-5, msg=key)
    q = reference["plan_posterior"]
    top = q >= q.max(-1, keepdim=True).values - 2e-5  # plans tied to rounding may share the top
    chosen = (model.plans[None, :, 0, :] == out["action"][:, None, :]).all(-1)
    assert bool((top & chosen).any(-1).all())
    if int(top.sum(-1).max()) == 1:
        assert torch.equal(out["action"], reference["action"])
    return out


def _kinds(model):
    """The model in each kind of tabulated step it can take (the flat one as its Warp kernel, in NumPy and rolled out
    as a tree)."""
    yield model
    if model._tabulated == "flat":
        model._flat_kernel, model._tabulated_cache = False, None
        yield model
        model._tabulated, model._tabulated_cache = "tree", None
        yield model


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_tabulated_step_equals_the_differentiable_one_on_random_models(seed):
    for built in (_random_joint_model(seed), _random_single_factor_model(seed), _random_independent_model(seed)):
        kinds = []
        for model in _kinds(built):
            kinds.append(model._tabulated)
            for batch in (1, 4):
                observation = _random_observation(model, batch, seed)
                _assert_tabulated_equals_differentiable(model, observation, _random_prior(model, batch, seed))
        assert kinds in (["flat", "flat", "tree"], ["factors"])


def test_the_tabulated_step_equals_the_differentiable_one_with_novelty_and_partial_plans():
    independent = _random_independent_model(3)
    partial = independent.plans[torch.randperm(independent.num_plans, generator=torch.Generator().manual_seed(3))[:7]]
    for built in (
        _random_joint_model(4, novelty=True),
        _random_independent_model(5, novelty=True),
        _random_independent_model(6, plans=partial),
        _random_joint_model(7, plans=_random_joint_model(7).plans[[5, 0, 17, 9]]),
    ):
        for model in _kinds(built):
            observation = _random_observation(model, 3, 8)
            _assert_tabulated_equals_differentiable(model, observation, _random_prior(model, 3, 9))


@pytest.mark.parametrize("problem", [factors_problem, tmaze_problem, grid_problem])
def test_the_benchmark_models_take_the_tabulated_step_and_carry_beliefs_as_the_differentiable_one(problem):
    model = _benchmark_model(problem)
    assert model._tabulated == {"factors": "factors", "tmaze": "flat", "grid": "tree"}[problem().name]
    for batch in (1, 2):  # the factors' plans are summed by a gather at batch 1 and by products at 2
        observation = model.observation_from_indices(torch.tensor([problem().observation] * batch))
        prior = model.initial_state.expand(batch, -1, -1)
        for _ in range(3):  # carried beliefs hold probabilities near e^-64
            prior = _assert_tabulated_equals_differentiable(model, observation, prior)["prior_next"]


def test_the_sampled_action_modes_and_plan_masks_match_the_differentiable_step():
    for model in (_random_joint_model(1), _random_independent_model(2)):
        observation, prior = _random_observation(model, 5, 3), _random_prior(model, 5, 4)
        mask = torch.rand(5, model.num_plans, generator=torch.Generator().manual_seed(5)) > 0.3
        mask[:, 0] = True
        _assert_tabulated_equals_differentiable(model, observation, prior, plan_mask=mask)
        for mode in ("sample", "marginal", "sample_marginal"):
            with torch.no_grad():
                reference = model.differentiable_forward(
                    observation, prior, action_mode=mode, generator=torch.Generator().manual_seed(6)
                )
                out = model(observation, prior, action_mode=mode, generator=torch.Generator().manual_seed(6))
            assert torch.equal(out["action"], reference["action"])
            torch.testing.assert_close(out["prior_next"], reference["prior_next"], atol=1e-6, rtol=1e-5)


def test_the_tables_follow_parameters_changed_in_place_or_replaced():
    model = _random_joint_model(2)
    observation, prior = _random_observation(model, 2, 1), _random_prior(model, 2, 1)
    before = _assert_tabulated_equals_differentiable(model, observation, prior)
    with torch.no_grad():
        model.log_preference.mul_(-3.0)
    after = _assert_tabulated_equals_differentiable(model, observation, prior)
    assert not torch.allclose(before["expected_free_energy"], after["expected_free_energy"])
    model.log_habits = torch.nn.Parameter(torch.log_softmax(torch.randn(model.num_plans), -1), requires_grad=False)
    _assert_tabulated_equals_differentiable(model, observation, prior)


def test_the_agent_takes_the_tabulated_step_exactly_when_no_gradient_is_needed(monkeypatch):
    calls = []
    original = CategoricalModel._tabulated_forward

    def spy(self, *args, **kwargs):
        out = original(self, *args, **kwargs)
        calls.append(out is not None)
        return out

    monkeypatch.setattr(CategoricalModel, "_tabulated_forward", spy)
    model = _benchmark_model(tmaze_problem)
    agent = ActiveInferenceAgent(model)
    observation = model.observation_from_indices(torch.tensor([tmaze_problem().observation]))
    agent.step(observation)  # gradients enabled, but nothing requires one
    assert calls == [True]
    trained = _benchmark_model(tmaze_problem)
    trained.log_preference.requires_grad_(True)
    out = ActiveInferenceAgent(trained).step(observation)
    assert calls == [True] and out["expected_free_energy"].requires_grad  # the differentiable step ran
    with torch.no_grad():
        ActiveInferenceAgent(trained).step(observation)
    assert calls == [True, True]
    wanted = observation.clone().requires_grad_(True)  # a gradient to the observation: differentiable
    assert model(wanted)["posterior"].requires_grad and calls == [True, True, False]
    with torch.no_grad():  # preferences given: differentiable
        model(observation, preferences=torch.zeros(3, 4))
    assert len(calls) == 3


def test_the_agent_loop_equals_the_differentiable_loop_on_the_tmaze():
    model = _benchmark_model(tmaze_problem)
    fast, slow = ActiveInferenceAgent(model), ActiveInferenceAgent(model)
    for indices in ([0, 0, 0], [3, 0, 1], [1, 1, 0]):
        observation = model.observation_from_indices(torch.tensor([indices]))
        out = fast.step(observation)
        reference = model.differentiable_forward(observation, slow.prior)
        slow.prior = reference["prior_next"].detach()
        torch.testing.assert_close(out["plan_posterior"], reference["plan_posterior"], atol=1e-6, rtol=1e-5)
        assert torch.equal(out["action"], reference["action"])
        torch.testing.assert_close(fast.prior, slow.prior, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("problem", [factors_problem, tmaze_problem, grid_problem])
def test_bad_inputs_of_the_tabulated_step_fail_naming_the_argument(problem):
    model = _benchmark_model(problem)
    agent = ActiveInferenceAgent(model)
    good = model.observation_from_indices(torch.tensor([problem().observation]))
    for bad, message in (
        (good * float("nan"), "observation: NaN"),
        (good - 1.0, "observation: negative"),
        (good[:, :, :1], "observation: expected shape"),
        ("one-hot", "observation: expected a numeric array"),
    ):
        with pytest.raises(ValueError, match=message):
            agent.step(bad)
        with pytest.raises(ValueError, match=message), torch.no_grad():
            model(bad)
    prior = model.initial_state.expand(1, -1, -1).clone()
    with pytest.raises(ValueError, match="prior: contains NaN"):
        model(good, prior * float("nan"))
    with pytest.raises(ValueError, match="prior: expected shape"):
        model(good, prior[..., :1])
    with pytest.raises(ValueError, match="mode: expected one of"):
        model(good, action_mode="best")
    with pytest.raises(ValueError, match="plan_mask: every agent"):
        model(good, plan_mask=torch.zeros(model.num_plans, dtype=torch.bool))


def _kernel_batches(model) -> set[int]:
    """The batch sizes the model's flat kernel has run (bound buffers for)."""
    tables = model._tabulated_cache[1]
    return set(tables["kernel"]._runs) if "kernel" in tables else set()


FLAT_MODELS = [
    lambda: _random_joint_model(3),
    lambda: _random_joint_model(8, novelty=True),
    lambda: _random_single_factor_model(4),
    lambda: _benchmark_model(tmaze_problem),
]


@pytest.mark.parametrize("build", FLAT_MODELS)
def test_the_flat_kernel_of_a_few_agents_gives_the_numbers_of_the_numpy_step(build):
    fast, slow = build(), build()
    slow._flat_kernel = False
    assert fast._tabulated == slow._tabulated == "flat"
    for batch in (1, 3, KERNEL_BATCH_LIMIT, KERNEL_BATCH_LIMIT + 1):
        observation, prior = _random_observation(fast, batch, batch), _random_prior(fast, batch, batch + 1)
        for _ in range(3):  # carried beliefs
            with torch.no_grad():
                out, reference = fast(observation, prior), slow(observation, prior)
            for key in KEYS:
                torch.testing.assert_close(out[key], reference[key], atol=1e-6, rtol=1e-5, msg=key)
            q = reference["plan_posterior"]
            if int((q >= q.max(-1, keepdim=True).values - 2e-6).sum(-1).max()) == 1:  # no plans tied to rounding
                assert torch.equal(out["action"], reference["action"])
            prior = reference["prior_next"]
        assert ("kernel" in slow._tabulated_cache[1]) is False
        assert _kernel_batches(fast) == {b for b in (1, 3, KERNEL_BATCH_LIMIT) if b <= batch}  # not above the limit


def test_the_flat_kernel_is_dropped_by_copies_and_pickles_and_rebuilt_on_use():
    model = _benchmark_model(tmaze_problem)
    agent = ActiveInferenceAgent(model)
    observation = model.observation_from_indices(torch.tensor([tmaze_problem().observation]))
    first = agent.step(observation)
    assert _kernel_batches(model) == {1}
    for twin in (copy.deepcopy(agent), pickle.loads(pickle.dumps(agent))):
        assert _kernel_batches(twin.model) == set()
        twin.reset()
        again = twin.step(observation)
        assert _kernel_batches(twin.model) == {1}
        for key in KEYS:
            assert torch.equal(again[key], first[key]), key
    second = agent.step(observation)  # the original's buffers are its own: its results are not overwritten
    assert not torch.equal(second["posterior"], first["posterior"])
    assert torch.equal(first["posterior"], copy.deepcopy(agent).model(observation)["posterior"])


def test_a_float64_model_takes_the_numpy_flat_step():
    p = tmaze_problem()
    model = from_pymdp(p.A, p.B, p.C, p.D, A_dependencies=p.A_dependencies, B_dependencies=p.B_dependencies,
                       policy_len=p.policy_len, dtype=torch.float64)  # fmt: skip
    observation = model.observation_from_indices(torch.tensor([p.observation]))
    out = _assert_tabulated_equals_differentiable(model, observation, None)
    assert out["posterior"].dtype == torch.float64 and "kernel" not in model._tabulated_cache[1]


def test_threads_sharing_a_model_each_get_the_flat_kernel_step_of_their_own_inputs():
    from concurrent.futures import ThreadPoolExecutor

    model, reference = _random_joint_model(9), _random_joint_model(9)
    reference._flat_kernel = False
    inputs = [(_random_observation(model, 2, seed), _random_prior(model, 2, seed + 50)) for seed in range(8)]
    with torch.no_grad():
        expected = [reference(o, q)["posterior"] for o, q in inputs]

    def run(index: int) -> bool:
        o, q = inputs[index % len(inputs)]
        with torch.no_grad():
            return torch.allclose(model(o, q)["posterior"], expected[index % len(inputs)], atol=1e-6, rtol=1e-5)

    with ThreadPoolExecutor(4) as pool:
        assert all(pool.map(run, range(400)))
    assert _kernel_batches(model) == {2}


def test_threads_binding_new_batch_sizes_of_their_own_models_while_others_replay():
    """Warp's CPU graph capture is process-wide: a thread that binds (captures) a new batch size of its model
    while other threads replay theirs must not break them (physics.replay.CPU_CAPTURE_LOCK); failed or crashed
    (segmentation fault, "cannot replay a CPU graph while a CPU graph capture is recording") without it."""
    from concurrent.futures import ThreadPoolExecutor

    models = [_random_joint_model(20 + i) for i in range(4)]
    references = [_random_joint_model(20 + i) for i in range(4)]
    cases = [(i, batch) for batch in (1, 2, 3, 4) for i in range(4)]
    inputs = {case: (_random_observation(models[case[0]], case[1], 7 * case[0] + case[1]),
                     _random_prior(models[case[0]], case[1], 9 * case[0] + case[1])) for case in cases}  # fmt: skip
    with torch.no_grad():
        for reference in references:
            reference._flat_kernel = False
        expected = {case: references[case[0]](*inputs[case])["posterior"] for case in cases}

    def run(index: int) -> bool:
        case = cases[index % len(cases)]
        with torch.no_grad():
            got = models[case[0]](*inputs[case])["posterior"]
        return torch.allclose(got, expected[case], atol=1e-6, rtol=1e-5)

    with ThreadPoolExecutor(4) as pool:
        assert all(pool.map(run, range(320)))
    assert all(_kernel_batches(model) == {1, 2, 3, 4} for model in models)


@pytest.mark.parametrize("limit", [0, 10**9])
def test_the_factor_step_sums_over_plans_by_index_and_by_incidence_alike(monkeypatch, limit):
    import aiflow.discrete.tabulated as tabulated

    monkeypatch.setattr(tabulated, "INDEX_SEQUENCE_LIMIT", limit)  # 0: by each plan's sequence; else products
    for model in (_random_independent_model(10), _benchmark_model(factors_problem)):
        assert model._tabulated == "factors"
        for batch in (1, 3):
            _assert_tabulated_equals_differentiable(
                model, _random_observation(model, batch, 11), _random_prior(model, batch, 12)
            )
