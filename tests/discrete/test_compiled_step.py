"""The in-memory compiled lean step (``lean_step()``, :class:`aiflow.discrete.ahead.CompiledStep`): the exported
step compiled by inductor and called without TorchDynamo. It gives the eager lean step's numbers on the T-maze
(the composed step) over carried beliefs, compiles once per batch size, reads the model's tensors at every call
(parameter changes are seen), runs without gradient even where gradients are enabled, and passes a traced
graph's lifted constants."""

import torch
from test_ahead_of_time_step import _same, _tmaze_model
from tmaze import CENTRE, CUE, NULL

from aiflow.discrete import ahead
from aiflow.discrete.ahead import CompiledStep


def test_compiled_step_equals_the_eager_lean_step_once_compiled_per_batch_and_follows_changes():
    model = _tmaze_model()
    assert model._composed
    compiled, eager = model.lean_step(), model.lean_step(compile=False)
    assert isinstance(compiled, CompiledStep)
    with torch.inference_mode():
        observation = model.observation_from_indices(torch.tensor([[CENTRE, NULL, NULL], [CUE, NULL, 1]]))
        prior = model.initial_state.expand(2, -1, -1).contiguous()
        carried = prior
        for _ in range(5):  # the carried prior_next is a transposed view: the step takes it as it comes
            carried = _same(compiled, eager, observation, carried)[1]
        assert compiled.compiled == 1
        _same(compiled, eager, observation[:1], prior[:1])  # another batch size: a second graph
        assert compiled.compiled == 2
    # an in-place change of a parameter: read at the next call (an input, not a constant); the composed tables no
    # longer hold, so they are made again and the step compiled again
    with torch.no_grad():
        model.log_habits.add_(torch.linspace(0.0, 4.0, model.log_habits.numel()))
    with torch.inference_mode():
        _same(compiled, eager, observation, prior)
    assert compiled.compiled == 3


def test_compiled_step_runs_without_gradient_where_gradients_are_enabled():
    model = _tmaze_model()
    observation = model.observation_from_indices(torch.tensor([[CENTRE, NULL, NULL]]))
    prior = model.initial_state.expand(1, -1, -1).contiguous()
    assert torch.is_grad_enabled()
    action, prior_next, posterior, q_pi = model.lean_step()(observation, prior)
    assert not any(t.requires_grad for t in (prior_next, posterior, q_pi))
    with torch.no_grad():
        reference = model.lean_step(compile=False)(observation, prior)
    assert torch.equal(action, reference[0])
    torch.testing.assert_close(q_pi, reference[3], rtol=1e-5, atol=1e-6)


class _WithLiteral(torch.nn.Module):
    """A stand-in model whose step makes a tensor literal, which the export lifts as a constant input."""

    def __init__(self):
        super().__init__()
        self.scale = torch.nn.Parameter(torch.tensor([2.0, 3.0]))

    def _lean_forward(self, observation, prior):
        offset = torch.tensor([0.5, -0.5])
        out = prior * self.scale + offset + observation.sum()
        return out.argmax(-1), out, out, out.softmax(-1), None


def test_compiled_step_passes_the_lifted_constants_of_the_graph(monkeypatch):
    lifted, original = [], ahead._graph_inputs

    def graph_inputs(program, user):
        positions, extra = original(program, user)
        lifted.append(len(extra))
        return positions, extra

    model = _WithLiteral()
    step = CompiledStep(model)
    monkeypatch.setattr(ahead, "_graph_inputs", graph_inputs)
    observation, prior = torch.ones(3, 2), torch.arange(6.0).reshape(3, 2)
    ours = step(observation, prior)
    theirs = model._lean_forward(observation, prior)[:4]
    for a, b in zip(ours, theirs, strict=True):
        torch.testing.assert_close(a, b.detach())
    with torch.no_grad():
        model.scale.mul_(-1.0)  # the parameter is an input of the graph: the change is read
    torch.testing.assert_close(step(observation, prior)[1], model._lean_forward(observation, prior)[1].detach())
    assert step.compiled == 1 and lifted == [1]  # the literal came in as a lifted constant
