"""The lean step compiled from its exported graph: :meth:`~aiflow.discrete.model.CategoricalModel.lean_step`
(in memory, by inductor: :class:`CompiledStep`) and ``lean_step(ahead_of_time=True)`` (by AOTInductor into a
library cached on disk: :class:`AheadOfTimeStep`).

Both take the same step (``_lean_forward``: the perception-action step without input checks, the same numbers as
``forward`` with ``action_mode="max_plan"``), exported once per batch size with ``torch.export`` as a pure
function of the observation, the prior and every tensor of the model. A call is then a call of the compiled graph
with those tensors: no TorchDynamo guards, no autograd wrapper, no Python between the kernels, which at batch 1 is
most of what ``torch.compile`` of the method costs (its guards over the model's attributes and its frame wrapper
took about twice the kernels' time on the T-maze).

The model's tensors (parameters, buffers and tensor attributes) are inputs of the compiled function, not
constants baked into it, so a compiled step stays valid when they change (learning, ``load_state_dict``, edits
under ``torch.no_grad()``) and the compiled code does not depend on their values. The ahead-of-time library's file
is named by a hash of the exported program (its graph and the shapes and dtypes of its inputs) and the torch
version, under a cache directory (``cache_dir``, else ``$AIFLOW_CACHE_DIR``, else ``$XDG_CACHE_HOME/aiflow`` or
``~/.cache/aiflow``): a fresh process exports the step again (a trace, under a second) and loads the library
instead of compiling it (tens of seconds).

When the composed step's tables no longer hold (the flag it returns; see ``_lean_checked``) they are made again
and the step exported again: its structure may have changed (another grouping, or the dense rollout).
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

import torch
import torch.utils._pytree as pytree
from torch import nn
from torch.nn.utils.stateless import _reparametrize_module

from .lean import _ONE, _SUBNORMAL


def default_cache_dir() -> Path:
    """``$AIFLOW_CACHE_DIR``, else ``$XDG_CACHE_HOME/aiflow``, else ``~/.cache/aiflow``."""
    if os.environ.get("AIFLOW_CACHE_DIR"):
        return Path(os.environ["AIFLOW_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "aiflow"


def _tensor_slots(model: nn.Module) -> list[tuple[str, dict, str, bool]]:
    """Every tensor the model holds: ``(qualified name, the dict it lives in, its key, plain)`` for the parameters,
    the buffers and the plain tensor attributes (``plain``) of the model and its submodules, in a fixed order."""
    slots, seen = [], set()
    for prefix, module in model.named_modules():
        head = f"{prefix}." if prefix else ""
        entries = [(kind, key, False) for kind in (module._parameters, module._buffers) for key in kind]
        entries += [(vars(module), key, True) for key in vars(module)]
        for owner, key, plain in entries:
            name = head + key
            if isinstance(owner[key], torch.Tensor) and name not in seen:
                seen.add(name)
                slots.append((name, owner, key, plain))
    return slots


class _PureStep(nn.Module):
    """``(observation, prior, *tensors) -> _lean_forward(observation, prior)`` with the model's tensors replaced by
    the inputs while it is traced."""

    def __init__(self, model: nn.Module, slots: list[tuple[str, dict, str, bool]]):
        super().__init__()
        object.__setattr__(self, "model", model)  # not a submodule: its tensors are inputs, not this module's state
        self.slots = slots

    def forward(self, observation: torch.Tensor, prior: torch.Tensor, *tensors: torch.Tensor):
        registered = {name: t for (name, _, _, plain), t in zip(self.slots, tensors, strict=True) if not plain}
        plain = [(owner, key, t) for (_, owner, key, is_plain), t in zip(self.slots, tensors, strict=True) if is_plain]
        saved = [(owner, key, owner[key]) for owner, key, _ in plain]
        try:
            for owner, key, tensor in plain:
                owner[key] = tensor
            with _reparametrize_module(self.model, registered):
                return self.model._lean_forward(observation, prior)
        finally:
            for owner, key, tensor in saved:
                owner[key] = tensor


def _graph_inputs(program: torch.export.ExportedProgram, user: int) -> tuple[list[int], list[torch.Tensor]]:
    """Where the exported graph's ``user`` inputs sit among its flat inputs, and the lifted constants, parameters
    and buffers of the others, in the graph's order (the pure step lifts none when every tensor of the model is an
    input, but a traced ``torch.tensor`` literal is a lifted constant)."""
    kinds = torch.export.graph_signature.InputKind
    positions, extra, tensors = [], [], {**program.state_dict, **program.constants}
    for index, spec in enumerate(program.graph_signature.input_specs):
        if spec.kind == kinds.USER_INPUT:
            positions.append(index)
        else:
            extra.append((index, tensors[spec.target]))
    if len(positions) != user:
        raise RuntimeError(f"the exported lean step takes {len(positions)} user inputs, expected {user}")
    return positions, extra


class ExportedStep:
    """The lean step of a :class:`~aiflow.discrete.model.CategoricalModel` exported per batch size as a pure
    function of ``(observation, prior, *tensors)`` (the model's tensors, read at every call) and compiled by a
    subclass's ``_compile``: ``step(observation (B, G, R), prior (B, F, M)) -> (action (B, F), prior_next (B, F,
    M), posterior (B, F, M), plan_posterior (B, P))``, the outputs of ``forward`` with ``action_mode="max_plan"``.

    No input checks (the inputs must be valid, as for every lean step) and no gradient (a call runs under
    ``torch.no_grad()``). Subnormal floats are flushed to zero during a call (see ``lean_step``). When the composed
    step's tables no longer hold (its flag), they are made again and the step exported again.
    """

    def __init__(self, model: nn.Module):
        self.model = model
        self._runners: dict[tuple, object] = {}
        self._slots: list[tuple[str, dict, str, bool]] = []  # set by each export (_build)

    def _tensors(self) -> list[torch.Tensor]:
        return [owner[key] for _, owner, key, _ in self._slots]

    def _compile(self, program: torch.export.ExportedProgram, inputs: list[torch.Tensor]):
        """A callable ``f(flat inputs) -> flat outputs`` of the exported step (``inputs``: the example inputs)."""
        raise NotImplementedError

    def _build(self, observation: torch.Tensor, prior: torch.Tensor):
        self._slots = _tensor_slots(self.model)
        inputs = [observation, prior, *(t.detach() for t in self._tensors())]
        program = torch.export.export(_PureStep(self.model, self._slots), tuple(inputs), strict=False)
        return self._compile(program, inputs)

    def _run(self, observation: torch.Tensor, prior: torch.Tensor) -> list:
        # compiled for dense inputs (a carried prior_next is a transposed view): a copy of a few entries per agent
        observation, prior = observation.contiguous(), prior.contiguous()
        key = (tuple(observation.shape), tuple(prior.shape), observation.dtype, prior.dtype, observation.device)
        runner = self._runners.get(key)
        if runner is None:
            runner = self._runners[key] = self._build(observation, prior)
        return runner([observation, prior, *self._tensors()])

    def __call__(self, observation: torch.Tensor, prior: torch.Tensor) -> tuple[torch.Tensor, ...]:
        flushing = _SUBNORMAL * _ONE == 0.0  # this thread already flushes subnormal numbers
        if not flushing:
            torch.set_flush_denormal(True)
        try:
            with torch.no_grad():
                *out, stale = self._run(observation, prior)
                if stale is not None and bool(stale):  # the composed tables no longer hold: new tables, new program
                    self.model._composed = self.model._setup_composed(gate=True)
                    self._runners.clear()
                    *out, _ = self._run(observation, prior)
            return tuple(out)
        finally:
            if not flushing:
                torch.set_flush_denormal(False)


class CompiledStep(ExportedStep):
    """The lean step compiled in memory by inductor (``lean_step()``, the default): the exported graph compiled by
    ``torch._inductor.compile`` with the C++ wrapper, called directly. Unlike ``torch.compile`` of the method,
    no TorchDynamo frame evaluation, guard set or recompile limit lies between the caller and the kernels; what
    guards would check is this object's key (the inputs' shapes, dtypes and device; the model's tensors are inputs).
    The first call per key exports the step (under a second) and compiles it (seconds; inductor's own caches make
    a later process faster). ``compiled`` counts the compiles."""

    def __init__(self, model: nn.Module):
        super().__init__(model)
        self.compiled = 0

    def _compile(self, program: torch.export.ExportedProgram, inputs: list[torch.Tensor]):
        positions, extra = _graph_inputs(program, len(inputs))
        lifted: list = [None] * (len(positions) + len(extra))
        for index, tensor in extra:
            lifted[index] = tensor

        def arguments(values: list[torch.Tensor]) -> list:
            """The graph's flat inputs: ``values`` at the user inputs' positions, the lifted tensors elsewhere."""
            flat = list(lifted)
            for index, tensor in zip(positions, values, strict=True):
                flat[index] = tensor
            return flat

        function = torch._inductor.compile(program.graph_module, arguments(inputs), options={"cpp_wrapper": True})
        self.compiled += 1
        if not extra:  # the user inputs are the graph's inputs, in order
            return lambda values: function(*values)
        return lambda values: function(*arguments(values))


class AheadOfTimeStep(ExportedStep):
    """The lean step compiled ahead of time by AOTInductor (module docstring; ``lean_step(ahead_of_time=True)``):
    the exported program's library is cached on disk under ``cache_dir`` by a hash of the program, so a later
    process loads it instead of compiling it. ``compiled`` and ``loaded`` count how often each happened."""

    def __init__(self, model: nn.Module, cache_dir: str | os.PathLike | None = None):
        super().__init__(model)
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        self.compiled = self.loaded = 0

    def _compile(self, program: torch.export.ExportedProgram, inputs: list[torch.Tensor]):
        signature = [torch.__version__, program.graph_module.code, str(program.graph_signature)]
        signature += [f"{tuple(t.shape)}:{t.dtype}" for t in inputs]
        key = hashlib.sha256("\n".join(signature).encode()).hexdigest()[:32]
        path = self.cache_dir / f"lean-step-{key}.pt2"
        if path.exists():
            self.loaded += 1
        else:
            self.cache_dir.mkdir(parents=True, exist_ok=True)
            handle, temporary = tempfile.mkstemp(suffix=".pt2", dir=self.cache_dir)
            os.close(handle)
            try:
                torch._inductor.aoti_compile_and_package(program, package_path=temporary)
                os.replace(temporary, path)  # atomic: another process never reads a half-written library
            finally:
                if os.path.exists(temporary):
                    os.remove(temporary)
            self.compiled += 1
        loader = torch._inductor.aoti_load_package(str(path)).loader
        output_spec = pytree.treespec_loads(loader.get_call_spec()[1])

        def run(values: list[torch.Tensor]) -> list:
            return pytree.tree_unflatten(loader.boxed_run(values), output_spec)

        return run
