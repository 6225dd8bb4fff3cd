"""Models written for pymdp, in one line: :func:`from_pymdp` converts pymdp-style inputs to a
:class:`~aiflow.discrete.model.CategoricalModel`.

pymdp's conventions (Heins et al. 2022, "pymdp: A Python library for active inference in discrete state spaces",
JOSS 7(73)), and what the converter does with them:

- ``A``, ``B``, ``C``, ``D``, ``E`` are numpy object arrays or lists (one array per modality / factor); a single
  array is one modality / factor. Arrays may be numpy, jax or torch.
- ``B[f]`` is ``(m_f, *m_deps(f), n_f)``, ``B[f][s', s, a]`` (control last): moved to aiflow's control-first
  ``(n_f, m_f, *m_deps(f))``.
- ``C[g]`` holds log-preferences (any real numbers, ``0`` = indifferent): read with ``preference_mode="log"``.
- ``A_dependencies`` / ``B_dependencies`` are pymdp v1's dependency lists; ``policies`` its ``(P, L, F)`` array.
- ``pA``, ``pB``, ``pD`` are its Dirichlet parameters, ``pB[f]`` in ``B``'s layout (control last, moved like ``B``);
  a ``None`` entry leaves that table fixed.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from .model import CategoricalModel


def _arrays(value, name: str, allow_none: bool = False) -> list:
    """A list of arrays from an object array, a list, or a single numeric array."""
    if value is None:
        raise ValueError(f"{name}: expected an array or a list of arrays, got None")
    if isinstance(value, np.ndarray) and value.dtype == object:
        items = list(value)
    elif isinstance(value, (list, tuple)):
        items = list(value)
    else:
        items = [value]
    out = []
    for i, item in enumerate(items):
        if item is None and allow_none:
            out.append(None)
            continue
        if item.is_complex() if isinstance(item, torch.Tensor) else np.iscomplexobj(item):
            raise ValueError(f"{name}[{i}]: expected real numbers, got complex values")  # a cast drops the imaginary
        try:
            array = np.asarray(item, dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{name}[{i}]: expected a numeric array, got {type(item).__name__}") from error
        out.append(torch.tensor(array))  # a copy: jax arrays and broadcasts are read-only
    return out


def from_pymdp(
    A,
    B,
    C=None,
    D=None,
    E=None,
    A_dependencies: Sequence[Sequence[int]] | None = None,
    B_dependencies: Sequence[Sequence[int]] | None = None,
    policy_len: int = 1,
    policies=None,
    gamma: float = 1.0,
    alpha: float = 1.0,
    dtype: torch.dtype = torch.float32,
    pA=None,
    pB=None,
    pD=None,
    **kwargs,
) -> CategoricalModel:
    """A :class:`CategoricalModel` from pymdp-style ``A, B, C, D, E``.

    Parameters
    ----------
    A : G arrays ``(r_g, *m_deps(g))``.
    B : F arrays ``(m_f, *m_deps(f), n_f)`` (pymdp's layout).
    C : G log-preference vectors ``(r_g,)`` (``None`` = none).
    D : F priors ``(m_f,)``.
    E : ``(P,)`` habits.
    A_dependencies, B_dependencies : pymdp v1 dependency lists; default each modality g on factor g when G == F
        (as pymdp), or on all factors otherwise; each factor on itself.
    policy_len, policies : the plans (pymdp's ``(P, L, F)`` array, or all of length ``policy_len``).
    gamma, alpha : policy and action precision.
    pA, pB, pD : pymdp's Dirichlet parameters, shaped like ``A``, ``B`` (pymdp's layout, control last) and ``D``;
        ``None`` entries are tables not learned (aiflow's ``likelihood_concentration``, ``transition_concentration``
        control first, ``initial_concentration``).
    kwargs : passed on to :class:`CategoricalModel` (e.g. ``joint_limit``, ``learn``).
    """
    likelihoods = _arrays(A, "A")
    transitions = _arrays(B, "B")
    num_factors = len(transitions)
    if A_dependencies is None:
        if len(likelihoods) == num_factors and all(a.ndim == 2 for a in likelihoods):
            A_dependencies = [[g] for g in range(num_factors)]
        else:
            for g, a in enumerate(likelihoods):
                if a.ndim - 1 > num_factors:
                    raise ValueError(
                        f"A[{g}]: shape {tuple(a.shape)} has {a.ndim - 1} state axes for {num_factors} factors; "
                        "expected (r, *m_deps) without a batch axis (drop pymdp v1's leading batch dimension) or "
                        "give A_dependencies"
                    )
            A_dependencies = [list(range(a.ndim - 1)) for a in likelihoods]
    preferences = None if C is None else _arrays(C, "C", allow_none=True)
    initial = None if D is None else _arrays(D, "D")
    plans = None if policies is None else torch.tensor(np.array(policies))  # a copy (may be read-only), ints checked
    if E is not None and (E.is_complex() if isinstance(E, torch.Tensor) else np.iscomplexobj(E)):
        raise ValueError("E: expected real numbers, got complex values")
    habits = None if E is None else torch.tensor(np.asarray(E, dtype=np.float64))  # a copy, as for A-D
    for pymdp_name, name, value in (
        ("pA", "likelihood_concentration", pA),
        ("pB", "transition_concentration", pB),
        ("pD", "initial_concentration", pD),
    ):
        if value is None:
            continue
        if name in kwargs:
            raise ValueError(f"{pymdp_name}, {name}: give one of them, not both")
        value = _arrays(value, pymdp_name, allow_none=True)
        if pymdp_name == "pB":  # pymdp's (m, *m_deps, n) -> aiflow's (n, m, *m_deps), as for B
            value = [None if b is None else (b.unsqueeze(-1) if b.ndim == 2 else b).movedim(-1, 0) for b in value]
        kwargs[name] = value
    return CategoricalModel(
        likelihoods,
        transitions,
        preferences,
        initial,
        plans=plans,
        policy_len=policy_len,
        habits=habits,
        policy_precision=gamma,
        action_precision=alpha,
        dtype=dtype,
        preference_mode="log",
        likelihood_dependencies=A_dependencies,
        transition_dependencies=B_dependencies,
        transition_layout="pymdp",
        **kwargs,
    )
