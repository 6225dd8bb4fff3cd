"""Auto-tuning of MPPI cost weights, noise and temperature bounds.

Two tuners:

* :func:`tune_cmaes` - black-box CMA-ES (optuna's ``CmaEsSampler``, ask-and-tell). Every generation's C
  candidates are evaluated by **one** call of a batched objective ``f(theta (C, P)) -> (C,)``: the objective runs
  the candidates as an extra batch dimension of worlds (one MPPI problem per candidate, C * K simulated worlds in
  one rollout), not one after another. Given an optuna ``storage`` (an RDB URL such as ``sqlite:///sweep.db`` or
  ``postgresql://...``, or a journal file on a shared disk) and a ``study_name``, several processes on several
  machines can share one sweep, all started at once.
* :class:`GradientTuner` - gradient descent on the log-weights through the MPPI softmax and a differentiable
  (``wp.Tape``) rollout of the resulting plan:
  ``U*(theta) = sum_k w_k(theta) V_k``, ``w = softmax(-S(theta) / beta)``,
  ``S_k(theta) = sum_t gamma^t sum_i exp(theta_i) phi_{k,t,i}``, loss ``L(rollout(U*))``; the term values
  ``phi`` come from the fused forward rollout (they do not depend on theta), the gradient
  ``dL/dU*`` from the simulator's tape.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import nn


@dataclass
class Parameter:
    """One tuned quantity, searched in ``[low, high]`` (log space when ``log``), starting from ``initial``."""

    name: str
    initial: float
    low: float
    high: float
    log: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"parameter name: expected a non-empty string, got {self.name!r}")
        values = (self.initial, self.low, self.high)
        if any(isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in values):
            raise ValueError(f"parameter {self.name}: expected finite numbers initial, low, high, got {values}")
        if not self.low < self.high or not self.low <= self.initial <= self.high:
            raise ValueError(f"parameter {self.name}: expected low <= initial <= high and low < high")
        if self.log and self.low <= 0:
            raise ValueError(f"parameter {self.name}: a log-scale parameter needs low > 0")


@dataclass
class TuningResult:
    """Best parameters found, their objective value, the per-generation best values and the wall time."""

    best: dict[str, float]
    best_value: float
    history: list[float] = field(default_factory=list)
    wall_time_s: float = 0.0
    evaluations: int = 0


def _open_storage(storage):
    """An optuna storage for ``storage``: an RDB URL (``sqlite:///sweep.db``, ``postgresql://...``) becomes an
    ``RDBStorage`` built with retries, because several workers starting at once on a fresh database race to create
    its schema (the losers get an ``IntegrityError`` or "database is locked"); a storage object (e.g.
    ``JournalStorage``) is used as it is."""
    import optuna
    import sqlalchemy.exc

    if not isinstance(storage, str):
        return storage
    engine_kwargs = {"connect_args": {"timeout": 60}} if storage.startswith("sqlite") else None
    for attempt in range(_ATTEMPTS):
        try:
            return optuna.storages.RDBStorage(storage, engine_kwargs=engine_kwargs)
        except (sqlalchemy.exc.IntegrityError, sqlalchemy.exc.OperationalError, optuna.exceptions.StorageInternalError):
            if attempt == _ATTEMPTS - 1:
                raise
            time.sleep(_backoff(attempt))


def _open_study(storage, study_name: str | None, make_sampler: Callable, seed: int):
    """``(study, created)``: create the study (sampler seeded with ``seed``), or load it when another worker created
    it first. Creation is atomic in the storage (the name is unique), so exactly one worker gets ``created = True``;
    a worker that loads draws from its own random stream (the creator's seed would repeat the creator's draws)."""
    import os
    import socket

    import optuna
    import sqlalchemy.exc

    if storage is None:
        return optuna.create_study(sampler=make_sampler(seed), study_name=study_name), True
    for attempt in range(_ATTEMPTS):
        try:
            return optuna.create_study(sampler=make_sampler(seed), storage=storage, study_name=study_name), True
        except optuna.exceptions.DuplicatedStudyError:
            worker_seed = hash((seed, socket.gethostname(), os.getpid())) % 2**31
            return optuna.load_study(study_name=study_name, storage=storage, sampler=make_sampler(worker_seed)), False
        except (sqlalchemy.exc.OperationalError, optuna.exceptions.StorageInternalError):
            if attempt == _ATTEMPTS - 1:
                raise
            time.sleep(_backoff(attempt))
    raise AssertionError("unreachable")


_ATTEMPTS = 12


def _backoff(attempt: int) -> float:
    """Seconds before retry ``attempt``: exponential with jitter (workers started together spread out)."""
    import random

    return min(2.0, 0.02 * 2**attempt) * (0.5 + random.random())


def tune_cmaes(
    objective: Callable[[torch.Tensor], torch.Tensor],
    parameters: list[Parameter],
    generations: int = 10,
    population: int = 8,
    sigma0: float | None = None,
    seed: int = 0,
    storage=None,
    study_name: str | None = None,
) -> TuningResult:
    """CMA-ES over ``parameters``: each generation asks ``population`` candidates, evaluates them in one batched
    call ``objective(theta (C, P)) -> (C,)`` (lower is better; theta in natural units, columns ordered as
    ``parameters``) and tells the values back. The initial point is evaluated once first (a batch of one), as a
    baseline; a value that is not finite is told as 1e12.

    With ``storage`` (an RDB URL such as ``sqlite:///sweep.db`` or ``postgresql://user@host/db``, or an optuna
    storage object such as ``JournalStorage(JournalFileBackend("sweep.log"))`` on a shared disk) and a
    ``study_name`` the study persists and can be shared: run this function in several processes, on several
    machines, with the same storage and name to spread the sweep. They may all start at once on a fresh storage:
    the schema and the study are created by one of them (the others retry, then load it), only the worker that
    created the study evaluates the initial point, the search space is given to the sampler (no worker waits for
    another's first result), a worker that joins an existing study draws from its own random stream, and a candidate
    that equals one already in the study is discarded (failed) and asked again, so each candidate is evaluated once.
    ``generations`` is per worker; ``evaluations`` counts this worker's.
    """
    import optuna

    if isinstance(generations, bool) or not isinstance(generations, int) or generations < 1:
        raise ValueError(f"generations: expected an int >= 1, got {generations!r}")
    if isinstance(population, bool) or not isinstance(population, int) or population < 2:
        raise ValueError(f"population: expected an int >= 2, got {population!r}")
    if not callable(objective):
        raise ValueError(f"objective: expected a callable theta (C, P) -> (C,), got {type(objective).__name__}")
    if (
        not isinstance(parameters, (list, tuple))
        or not parameters
        or not all(isinstance(p, Parameter) for p in parameters)
        or len({p.name for p in parameters}) != len(parameters)
    ):
        raise ValueError("parameters: expected at least one Parameter, with distinct names")
    if sigma0 is not None and (
        isinstance(sigma0, bool) or not isinstance(sigma0, (int, float)) or not math.isfinite(sigma0) or sigma0 <= 0
    ):
        raise ValueError(f"sigma0: expected None or a finite number > 0, got {sigma0!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
        raise ValueError(f"seed: expected an integer in [0, 2^32), got {seed!r}")
    if storage is not None and not study_name:
        raise ValueError("study_name: expected a name when a storage is given (the workers of a sweep share it)")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    distributions = {p.name: optuna.distributions.FloatDistribution(p.low, p.high, log=p.log) for p in parameters}

    class _FixedSpaceCmaEs(optuna.samplers.CmaEsSampler):
        """optuna's CMA-ES infers its search space from finished trials; ours is known, so a worker can sample
        from the first ask on (with none finished it would fall back to random sampling)."""

        def infer_relative_search_space(self, study, trial):
            return dict(distributions)

    def sampler(worker_seed: int):
        return _FixedSpaceCmaEs(
            x0={p.name: p.initial for p in parameters},
            sigma0=sigma0,
            seed=worker_seed,
            popsize=population,
            n_startup_trials=0,
            warn_independent_sampling=False,
        )

    storage = None if storage is None else _open_storage(storage)
    study, created = _open_study(storage, study_name, sampler, seed)
    names = [p.name for p in parameters]
    began, history, evaluations = time.perf_counter(), [], 0
    if created:
        initial = {p.name: p.initial for p in parameters}
        value = float(objective(torch.tensor([[p.initial for p in parameters]], dtype=torch.float64))[0])
        study.add_trial(
            optuna.trial.create_trial(
                params=initial, distributions=distributions, value=value if math.isfinite(value) else 1e12
            )
        )
        evaluations += 1

    def fresh_trial(seen: set) -> optuna.trial.Trial:
        """Ask a candidate whose parameters are not in ``seen`` (the study's) yet; a repeat is failed and asked
        again."""
        for _ in range(100):
            trial = study.ask(distributions)
            point = tuple(trial.params[name] for name in names)
            if point not in seen:
                seen.add(point)
                return trial
            study.tell(trial, state=optuna.trial.TrialState.FAIL)
        raise RuntimeError("tune_cmaes: the sampler repeated the study's candidates 100 times")

    for _ in range(generations):
        seen = {
            tuple(trial.params.get(name) for name in names)
            for trial in study.get_trials(deepcopy=False)
            if trial.state != optuna.trial.TrialState.FAIL
        }
        trials = [fresh_trial(seen) for _ in range(population)]  # bookkeeping only
        theta = torch.tensor([[trial.params[name] for name in names] for trial in trials], dtype=torch.float64)
        values = objective(theta)
        evaluations += population
        if not isinstance(values, torch.Tensor) or values.shape != (population,):
            shape = tuple(values.shape) if isinstance(values, torch.Tensor) else type(values).__name__
            raise ValueError(f"objective: expected ({population},) values, got {shape}")
        for trial, value in zip(trials, values.tolist(), strict=True):
            study.tell(trial, value if math.isfinite(value) else 1e12)
        history.append(float(values.min()))
    return TuningResult(study.best_params, float(study.best_value), history, time.perf_counter() - began, evaluations)


def ray_objective(evaluate: Callable[..., float], retries: int = 3) -> Callable[[torch.Tensor], torch.Tensor]:
    """A batched objective for :func:`tune_cmaes` whose C candidates run as C Ray tasks on the workers of the Ray
    this process has initialised (``ray.init``: a local one, or a cluster's, as ``aiflow run --workers`` uses):
    ``f(theta (C, P)) -> (C,)`` with ``f(theta)_c = evaluate(theta_c (P,), generation)``, ``generation`` counting
    the calls from 0 (each generation may draw new episodes). ``evaluate`` must be importable on the workers (a
    module-level function, or a ``functools.partial`` of one); a candidate's value depends on
    ``(theta_c, generation)`` only, not on how many workers there are or which one ran it. A worker that dies has
    its candidate rerun (Ray's ``max_retries``, ``retries`` times); an exception in ``evaluate`` is raised here.
    Needs ``aiflow[cluster]``."""
    import ray

    remote = ray.remote(num_cpus=1, max_retries=retries)(_evaluate_candidate)
    generation = [0]

    def objective(theta: torch.Tensor) -> torch.Tensor:
        if theta.dim() != 2:
            raise ValueError(f"theta: expected candidates (C, P), got shape {tuple(theta.shape)}")
        values = ray.get([remote.remote(evaluate, row, generation[0]) for row in theta])
        generation[0] += 1
        return torch.tensor([float(value) for value in values], dtype=torch.float64)

    return objective


def _evaluate_candidate(evaluate: Callable[..., float], theta: torch.Tensor, generation: int) -> float:
    """On a worker: ``evaluate(theta, generation)`` (Ray's remote functions must be plain functions; ``evaluate``
    may be a ``functools.partial``)."""
    return float(evaluate(theta, generation))


class GradientTuner:
    """Adam on a :class:`~aiflow.mppi.costs.WeightedCost`'s ``log_weights`` through the MPPI softmax.

    Parameters
    ----------
    mppi : an :class:`aiflow.mppi.MPPI` over a simulator (``batch = 1``) whose cost is a ``WeightedCost``.
    differentiable_simulator : a one-world simulator with ``reset(state)`` and
        ``rollout_differentiable(controls (1, T, m)) -> Rollout`` (gradients to the controls).
    loss : ``Rollout (1, T) -> scalar`` task loss of the plan (e.g. final object-to-goal distance).
    learning_rate : Adam step size on the log-weights.
    fix_scale : keep the mean log-weight at its initial value after every step. With eta-bounded temperature
        adaptation MPPI is invariant to a common scale of all weights (beta follows it), so only the ratios are
        identifiable; fixing the scale stops the weights from drifting together.
    """

    def __init__(
        self,
        mppi,
        differentiable_simulator,
        loss: Callable,
        learning_rate: float = 0.05,
        fix_scale: bool = True,
    ):
        from aiflow.mppi.costs import WeightedCost

        if not isinstance(mppi.model.cost, WeightedCost):
            raise ValueError("mppi: expected a simulator-backed MPPI whose cost is a WeightedCost")
        if mppi.batch != 1:
            raise ValueError("mppi: the gradient tuner works on one problem (batch = 1)")
        if not callable(loss):
            raise ValueError(f"loss: expected a callable Rollout -> scalar, got {type(loss).__name__}")
        if not callable(getattr(differentiable_simulator, "rollout_differentiable", None)):
            raise ValueError("differentiable_simulator: expected a simulator with rollout_differentiable(controls)")
        rate = learning_rate
        if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not math.isfinite(rate) or rate <= 0:
            raise ValueError(f"learning_rate: expected a finite number > 0, got {learning_rate!r}")
        self.mppi, self.simulator, self.loss = mppi, differentiable_simulator, loss
        self.cost: nn.Module = mppi.model.cost
        self.optimiser = torch.optim.Adam([self.cost.log_weights], lr=learning_rate)
        self.fix_scale = fix_scale
        self._mean_log_weight = float(self.cost.log_weights.detach().mean())

    def step(self, state) -> tuple[torch.Tensor, float]:
        """One MPPI iteration from ``state`` with one gradient step on the log-weights.

        The iteration is MPPI's own stages (:meth:`MPPI.sample_controls`, :meth:`MPPI.evaluate`,
        :meth:`MPPI.weigh`, :meth:`MPPI.update`) with the gradient kept from the log-weights through ``S`` and the
        weights to ``U*``. Returns the first input of the (pre-update) optimal plan ``(m,)`` and the loss value;
        the MPPI plan is warm-started as in :meth:`aiflow.mppi.MPPI.command`.
        """
        from aiflow.mppi.stages import shift_plan

        mppi = self.mppi
        with torch.no_grad():
            controls = mppi.sample_controls()
        costs = mppi.evaluate(state, controls)  # the fused forward rollout; differentiable in the log-weights
        weights, beta, eta, feasible = mppi.weigh(costs)
        optimal = mppi.update(controls, costs, weights, beta, eta, feasible)  # sum_k w_k V_k (1, T, m)
        self.simulator.reset(state)
        loss = self.loss(self.simulator.rollout_differentiable(optimal))
        self.optimiser.zero_grad()
        if bool(feasible.all()) and torch.isfinite(loss):
            loss.backward()
            self.optimiser.step()
            if self.fix_scale:
                with torch.no_grad():
                    self.cost.log_weights.sub_(self.cost.log_weights.mean() - self._mean_log_weight)
        with torch.no_grad():
            mppi.plan.copy_(shift_plan(optimal.detach()))
        return optimal.detach()[0, 0], float(loss.detach())
