"""The lean step compiled ahead of time (``lean_step(ahead_of_time=True)``): the numbers of the eager lean step on
the T-maze (the composed step), carried over many steps; it follows parameter changes (its tensors are inputs, not
constants); a second step object, like a fresh process, loads the compiled library from the cache directory."""

import torch
from tmaze import CENTRE, CUE, NULL, tmaze

from aiflow.discrete import from_pymdp


def _tmaze_model():
    A, B, C, D, A_deps, B_deps = tmaze()
    return from_pymdp(A, B, C, D, A_dependencies=A_deps, B_dependencies=B_deps, policy_len=2)


def _same(ahead, eager, observation, prior):
    ours, theirs = ahead(observation, prior), eager(observation, prior)
    assert len(ours) == 4
    assert torch.equal(ours[0], theirs[0])  # the action
    for a, b in zip(ours[1:], theirs[1:], strict=True):  # next prior, posterior, plan posterior
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-6)
    return ours


def test_ahead_of_time_step_equals_the_eager_lean_step_follows_changes_and_is_cached(tmp_path):
    model = _tmaze_model()
    assert model._composed  # the T-maze takes the composed step: its stale flag is exercised below
    with torch.inference_mode():
        observation = model.observation_from_indices(torch.tensor([[CENTRE, NULL, NULL], [CUE, NULL, 1]]))
        prior = model.initial_state.expand(2, -1, -1).contiguous()
        eager = model.lean_step(compile=False)
        ahead = model.lean_step(ahead_of_time=True, cache_dir=tmp_path)
        _same(ahead, eager, observation, prior)
        assert (ahead.compiled, ahead.loaded) == (1, 0)
        carried = prior
        for _ in range(6):  # beliefs carried from step to step
            carried = _same(ahead, eager, observation, carried)[1]
    # a parameter changed in place: the compiled step reads it (an input, not a baked constant); the composed tables
    # no longer hold, so they are made again and the step exported again: the same program, loaded from the cache
    with torch.no_grad():
        model.log_habits.add_(torch.linspace(0.0, 4.0, model.log_habits.numel()))
    with torch.inference_mode():
        _same(ahead, eager, observation, prior)
    assert (ahead.compiled, ahead.loaded) == (1, 1)
    # a new step object (as a fresh process would make) loads the library instead of compiling it
    with torch.inference_mode():
        again = model.lean_step(ahead_of_time=True, cache_dir=tmp_path)
        _same(again, eager, observation, prior)
    assert (again.compiled, again.loaded) == (0, 1)
    assert len(list(tmp_path.glob("lean-step-*.pt2"))) == 1
