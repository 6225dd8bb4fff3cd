"""The lean step compiled ahead of time: :meth:`~aiflow.discrete.model.CategoricalModel.lean_step` with
``ahead_of_time=True``.

The same step as the compiled lean step (``_lean_forward``: the perception-action step without input checks, the
same numbers as ``forward`` with ``action_mode="max_plan"``), exported once per batch size with ``torch.export``
as a pure function of the observation, the prior and every tensor of the model, and compiled by AOTInductor into
a shared library. A call is then one call into that library: no guards, no autograd wrapper, no Python between
the kernels, which at batch 1 is most of what the ``torch.compile`` step costs.

The model's tensors (parameters, buffers and tensor attributes) are inputs of the compiled function, not
constants baked into it, so a compiled step stays valid when they change (learning, ``load_state_dict``, edits
under ``torch.no_grad()``) and the library does not depend on their values. Its file is named by a hash of the
exported program (its graph and the shapes and dtypes of its inputs) and the torch version, under a cache
directory (``cache_dir``, else ``$AIFLOW_CACHE_DIR``, else ``$XDG_CACHE_HOME/aiflow`` or ``~/.cache/aiflow``):
a fresh process exports the step again (a trace, seconds) and loads the library instead of compiling it (tens of
seconds).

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


class AheadOfTimeStep:
    """The lean step of a :class:`~aiflow.discrete.model.CategoricalModel` compiled ahead of time (module
    docstring): ``step(observation (B, G, R), prior (B, F, M)) -> (action (B, F), prior_next (B, F, M),
    posterior (B, F, M), plan_posterior (B, P))``, the outputs of ``forward`` with ``action_mode="max_plan"``.

    No input checks (the inputs must be valid, as for every lean step) and no gradient. The first call at a batch
    size exports the step and compiles it (or loads it from the cache directory); ``compiled`` and ``loaded``
    count how often each happened.
    """

    def __init__(self, model: nn.Module, cache_dir: str | os.PathLike | None = None):
        self.model = model
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        self.compiled = self.loaded = 0
        self._runners: dict[int, tuple] = {}
        self._slots: list[tuple[str, dict, str, bool]] = []  # set by each export (_build)

    def _tensors(self) -> list[torch.Tensor]:
        return [owner[key] for _, owner, key, _ in self._slots]

    def _build(self, observation: torch.Tensor, prior: torch.Tensor) -> tuple:
        """Export the step at this batch size, then load its library from the cache or compile it there."""
        self._slots = _tensor_slots(self.model)
        tensors = [t.detach() for t in self._tensors()]
        with torch.no_grad():
            program = torch.export.export(
                _PureStep(self.model, self._slots), (observation, prior, *tensors), strict=False
            )
        signature = [torch.__version__, program.graph_module.code, str(program.graph_signature)]
        signature += [f"{tuple(t.shape)}:{t.dtype}" for t in (observation, prior, *tensors)]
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
        runner = torch._inductor.aoti_load_package(str(path))
        output_spec = pytree.treespec_loads(runner.loader.get_call_spec()[1])
        return runner.loader, output_spec

    def _run(self, observation: torch.Tensor, prior: torch.Tensor) -> tuple:
        batch = observation.shape[0]
        entry = self._runners.get(batch)
        if entry is None:
            entry = self._runners[batch] = self._build(observation, prior)
        loader, output_spec = entry
        flat = loader.boxed_run([observation, prior, *self._tensors()])
        return pytree.tree_unflatten(flat, output_spec)

    def __call__(self, observation: torch.Tensor, prior: torch.Tensor) -> tuple[torch.Tensor, ...]:
        flushing = _SUBNORMAL * _ONE == 0.0  # this thread already flushes subnormal numbers
        if not flushing:
            torch.set_flush_denormal(True)
        try:
            *out, stale = self._run(observation, prior)
            if stale is not None and bool(stale):  # the composed tables no longer hold: new tables, new program
                self.model._composed = self.model._setup_composed(gate=True)
                self._runners.clear()
                *out, _ = self._run(observation, prior)
            return tuple(out)
        finally:
            if not flushing:
                torch.set_flush_denormal(False)
