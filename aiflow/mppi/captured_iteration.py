"""The no-gradient MPPI and M3P2I iteration over a Warp simulator as two captured Warp CPU graphs, with the input
checks, the noise bank's refill, the finiteness test and the sum over the horizon (torch) and the reading of the
command left to Python.

For B problems, K samples, horizon T, m inputs and a Warp simulator of ``B K`` worlds, one iteration (after the caller
reset the worlds to the observed state; :meth:`CapturedIteration.run` for MPPI, :meth:`CapturedIteration.evaluate`
then :meth:`CapturedIteration.update` for :class:`aiflow.mppi.m3p2i.M3P2I`):

1. the evaluation graph: ``V_k = clip(U + s_b E_k, u_min, u_max)`` ``(B, K, T, m)`` with the special samples first (the
   zero-noise sample ``U``, the previous best sample, the null input; ``sample_worlds_kernel``, ``E`` the call's slice
   of a persistent noise bank, its index read from a one-entry device array); the rollout of ``V`` into the recorded
   evaluation's buffers (the simulator's fused kernel, as :meth:`physics.simulator.WarpSimulator.rollout_into` launches
   it); the cost's launches: the weighted push step costs ``c = sum_i w_i phi_i`` ``(B, K, T)``
   (``aiflow.mppi.costs.push_kernel.push_cost_kernel``), or the push-pull step costs and, where a mode has one, the
   terminal cost-to-go ``(B, K)`` (``push_pull_kernel`` and ``cost_to_go_kernel`` of :mod:`aiflow.mppi.costs.push_pull`,
   one row of weights, obstacle, speed limit and cost-to-go per problem: the modes of M3P2I in one launch each). With n
   rollout threads (:meth:`physics.simulator.WarpSimulator.set_threads`) the sampling is a graph of its own, then the
   simulator's own threaded rollout runs (``rollout_into``: its balanced chunks of worlds, one recorded launch per
   thread, as on the recorded path), then n cost graphs, one per thread of the simulator's team, each over its n-th of
   the K samples of every problem (the same kernels on views of those samples); a new thread count recaptures. Where the
   simulator offers a rollout that scores its own steps (:meth:`physics.simulator.WarpSimulator.costed_rollout_launch`:
   the planar push) and the cost a step cost of that signature (the weighted push cost's ``push_rollout_step_cost``, the
   push-pull costs' ``push_pull_rollout_step_cost`` with the cost-to-go after the last step), the rollout and the cost's
   launches are one launch (``fuse_step_costs``, default on): each world's thread writes ``c[b, k, t]`` after its step t
   from the same ``wp.func`` terms and bound tables, so the step costs are those of the separate launches to the bit;
   with n threads, two recorded launches per thread over its chunk of worlds, in one round of the team: the sampling of
   just those worlds' inputs (``sample_worlds_kernel`` over the chunk), then their scored rollout
   (:meth:`physics.simulator.WarpSimulator.scored_rollout_round` with the sampling as its prologue: the simulator's
   balanced chunks, which move without a recapture), so no stage before the update runs on one thread alone. Measured at
   K = 500, T = 8 on this CPU, the graph with the scored rollout takes what the rollout followed by the cost's launch
   takes (within about 1 %: the costs' arithmetic stays, only their pass over the cached rollout goes); with two threads
   it saves the second round of the team (5-10 % of the evaluation);
2. torch, as :meth:`aiflow.mppi.recorded_evaluation.RecordedEvaluation.evaluate`: ``c = +inf`` in every world
   with a NaN or infinite state entry or contact force (one sum over the rollout's buffer), ``S = sum_t gamma^t
   c_t (+ gamma^T c_T)`` ``(B, K)``, and where finite step costs overflow their float32 sum, the float64 sum and the
   torch stages (:meth:`CapturedIteration.evaluate` returns None); M3P2I then sets ``S = +inf`` for its inactive
   modes (in place) and, with E > 1 episodes, copies the mode-major rows of the global blend into persistent
   buffers (with E = 1 they are views);
3. the update graph: the fused updates in order (:class:`aiflow.mppi.weighting.BoundFusedUpdate`: temperature,
   weights, ``U*``, best sample and the warm-started plan): MPPI's, or M3P2I's per-mode update and its global blend
   (``alpha_u`` smoothing, the blend's shift and the mode shares stay torch after it).

The sampling kernel computes what :func:`aiflow.mppi.stages.sample_controls` computes (the same additions,
products and clips per element) and the other launches are the recorded evaluation's, in the same order, so the
commands equal those of the recorded launches run one by one to the bit (tested). The sum over the horizon stays
torch: a Warp kernel adds the steps in order, torch's sum in another order for most T (T = 6: they differ in the
last bit), and the finiteness test is cheaper as torch's vectorised sum (a Warp kernel for both, one thread per
sample over its 112 state and contact entries and 8 step costs, took about 0.2 ms at K = 500, T = 8, against about
0.03 ms for the torch operations). A graph replays its launches in C++ (about 1 us plus 0.3 us per
launch), against 5-7 us per recorded launch (which rebuilds its argument struct at every call) and the Python of
the cost module and the fused update around them.

The noise slice index: on the CPU a device array is host memory, so Python writes the index through a NumPy view
(one store, about 0.1 us) instead of a counter that the graph advances; the sampler's own position stays the one
source of truth, and a refill (every 16 calls with Halton splines, torch, outside the graph) is copied into the
persistent bank the graph reads (:meth:`aiflow.mppi.samplers.HaltonSplineSampler.keep_bank_in`). Gaussian noise is
drawn by torch into that bank every call (the generator stream of :class:`aiflow.mppi.samplers.GaussianSampler`).

What the graphs bind is compared every call (:meth:`CapturedIteration.key`, and the updates and their inputs'
addresses for the update graph): the recorded evaluation, the plan, best-sample and noise-scale buffers, the tiled
bounds, the special samples, the sampler and its bank's shape, the rollout threads, the cost module (for M3P2I its
stack of modes), its push model or push-pull module and scalars, the bound parameter tables, and the fused updates;
a change recaptures (new bounds, another K or T, new modes, another thread count). On the controller's
control-rate path (``MPPI._trusted_iteration``: nothing set on the controller since its last
full call, the same model, cost, simulator, sampler and bound buffers) the controller's part of the key is known
unchanged: only the cost's part, the bounds, the bank, the rollout threads and the fusion flags are compared, and the
update graph's inputs are not. New goals (``set_goal``), weights
edited in place or replaced, and the push-pull costs' obstacle rows (set every step by the task) are copied into the
bound tables instead: a recapture costs about 1.7 ms (K = 500, T = 8), a controller whose goal moves every call
would pay it every call. M3P2I with a global temperature search that is not fused (``adaptation="multiplicative"``
with global eta bounds) runs the recorded launches.
"""

from __future__ import annotations

import functools
import math

import torch
import warp as wp

from aiflow.mppi import stages
from aiflow.mppi.costs.base import CostStack, WeightedCost
from aiflow.mppi.costs.push import FusedPushTerms
from aiflow.mppi.costs.push_kernel import (
    PushStepCostParameters,
    _check_model,
    _check_rollout,
    push_cost_kernel,
    push_rollout_step_cost,
)
from aiflow.mppi.costs.push_pull import (
    PushPullCost,
    PushPullStepCostParameters,
    StackedPushPullCost,
    _cost_to_go_rows,
    cost_to_go_kernel,
    push_pull_kernel,
    push_pull_rollout_step_cost,
)
from aiflow.mppi.recorded_evaluation import RecordedEvaluation
from aiflow.mppi.samplers import GaussianSampler, HaltonSplineSampler
from aiflow.mppi.temperature import all_finite
from aiflow.mppi.weighting import BoundFusedUpdate
from physics.planar_push import PlanarPush
from physics.replay import scoped_capture
from physics.simulator import WarpSimulator

__all__ = ["CapturedIteration", "SampleInputs", "capture_available", "sample_worlds_kernel"]


@wp.struct
class SampleInputs:
    """What the sampling kernels read and write: the noise bank ``(n, B, K, T m)`` and the index of the call's slice
    in it (a one-entry array), the plan and best sample ``(B, T m)``, the noise scales ``(B,)``, the bounds ``(T m,)``,
    the flags (0 / 1) of the special samples, of the scaled noise and of each bound, and the controls ``V`` ``(B, K,
    T m)`` they write."""

    noise: wp.array4d(dtype=wp.float32)
    cursor: wp.array(dtype=wp.int32)
    plan: wp.array2d(dtype=wp.float32)
    best: wp.array2d(dtype=wp.float32)
    noise_scale: wp.array(dtype=wp.float32)
    u_min: wp.array(dtype=wp.float32)
    u_max: wp.array(dtype=wp.float32)
    zero_noise_sample: int
    best_sample: int
    null_sample: int
    scaled: int
    lower: int
    upper: int
    controls: wp.array3d(dtype=wp.float32)


@wp.func
def sample_row(s: SampleInputs, b: int, k: int):
    """Row k of problem b of ``V``: ``V[b, k] = clip(U_b + s_b E[cursor[0], b, k], u_min, u_max)``, or the special
    sample of index k (the zero-noise sample ``U_b``, the best sample, the null input, in the order of
    :func:`aiflow.mppi.stages.sample_controls`, each of them clipped too)."""
    call = s.cursor[0]
    special = int(-1)  # noqa: UP018 (Warp dynamic variables)
    index = int(0)  # noqa: UP018
    if s.zero_noise_sample != 0:
        if k == index:
            special = 0
        index += 1
    if s.best_sample != 0:
        if k == index:
            special = 1
        index += 1
    if s.null_sample != 0:
        if k == index:
            special = 2
    for d in range(s.controls.shape[2]):
        value = float(0.0)  # noqa: UP018
        if special == 0:
            value = s.plan[b, d]
        elif special == 1:
            value = s.best[b, d]
        elif special == -1:
            epsilon = s.noise[call, b, k, d]
            if s.scaled != 0:
                epsilon = epsilon * s.noise_scale[b]
            value = epsilon + s.plan[b, d]
        if s.lower != 0:
            value = wp.max(value, s.u_min[d])
        if s.upper != 0:
            value = wp.min(value, s.u_max[d])
        s.controls[b, k, d] = value


@wp.kernel(enable_backward=False)
def sample_worlds_kernel(s: SampleInputs, first_world: int):
    """Thread i: the row of world ``w = first_world + i`` (sample ``w mod K`` of problem ``w // K``; module
    docstring): a launch of ``B K`` threads from world 0 samples all of ``V``, one over a chunk of worlds just their
    inputs (one launch per rollout thread, before that thread rolls its chunk out)."""
    w = first_world + wp.tid()
    samples = s.controls.shape[1]
    b = w // samples
    sample_row(s, b, w - b * samples)


_AVAILABLE: list[bool] = []


def capture_available() -> bool:
    """Whether this Warp captures CPU graphs (tested once by an empty capture)."""
    if not _AVAILABLE:
        try:
            wp.init()
            with scoped_capture():
                pass
            _AVAILABLE.append(True)
        except Exception:  # a Warp without CPU capture
            _AVAILABLE.append(False)
    return _AVAILABLE[0]


def _same(a: tuple, b: tuple | None) -> bool:
    """Whether two keys hold the same objects (``is``) and equal numbers."""
    if b is None or len(a) != len(b):
        return False
    return all(x is y or (type(x) in (int, float, bool, tuple) and x == y) for x, y in zip(a, b, strict=True))


def _idle() -> None:
    """A thread's task where it has no samples to score."""


def _hooked(module) -> bool:
    return bool(module._forward_hooks or module._forward_pre_hooks)


class _BoundTables:
    """The graph's own copies of a cost's parameter tables: a table is copied into its bound buffer when the
    cost hands over another tensor or edited it in place (its ``_version``); a new shape gets a new buffer (hence a
    new key, a recapture)."""

    def __init__(self):
        self._entries: dict[int, tuple[torch.Tensor, torch.Tensor, int]] = {}

    def sync(self, index: int, source: torch.Tensor) -> torch.Tensor:
        """The bound buffer of table ``index`` holding ``source``'s values."""
        entry = self._entries.get(index)
        if entry is not None and entry[1] is source and entry[2] == source._version:
            return entry[0]
        if entry is None or entry[0].shape != source.shape:
            bound = source.detach().to(torch.float32).clone().contiguous()
        else:
            bound = entry[0]
            bound.copy_(source)
        self._entries[index] = (bound, source, source._version)
        return bound


class _PushCostLaunch:
    """The weighted push cost (:func:`aiflow.mppi.costs.push.push_cost` with its fused terms, no terminal weight):
    one launch of ``push_cost_kernel``, no terminal cost."""

    def __init__(self):
        self._weights: torch.Tensor | None = None
        self._weights_from = None  # the cost's detached weights last copied into the bound weights
        self._goals: tuple[torch.Tensor, ...] | None = None  # the bound goal rows
        self._goals_from = None  # the model's rows they copy
        self._push_model = None

    @staticmethod
    def applies(cost) -> bool:
        """Whether ``cost`` is the weighted push cost with its fused terms, no terminal weight and no hooks."""
        return (type(cost) is WeightedCost and type(cost.fused) is FusedPushTerms and cost.terminal_weight == 0
                and not _hooked(cost))  # fmt: skip

    def _copy_goals(self, push_model) -> None:
        """The push model's goal rows (goal, alignment goal, goal yaw) copied into the bound goal buffers after
        ``set_goal`` replaced them: a new goal needs no recapture unless the rows' shapes changed (new buffers, hence
        a new key)."""
        if push_model._goal_ctypes is self._goals_from:
            return
        goals = (push_model.goal_pos, push_model.alignment_goal, push_model.goal_yaw)
        if self._goals is None or any(a.shape != b.shape for a, b in zip(self._goals, goals, strict=True)):
            self._goals = tuple(goal.clone() for goal in goals)
        else:
            for bound, goal in zip(self._goals, goals, strict=True):
                bound.copy_(goal)
        self._goals_from = push_model._goal_ctypes

    def prepare(self, cost, recorded: RecordedEvaluation) -> tuple:
        """Copy new weights and goals into the bound buffers; returns what the launch binds (for the key)."""
        push_model = self._push_model = cost.fused._terms_model(recorded.contacts.shape[-1])
        weights = cost.detached_weights()
        if weights is not self._weights_from:  # taken again: the log-weights changed
            self._weights_from = weights
            weights = weights.reshape(-1, weights.shape[-1])
            if self._weights is None or self._weights.shape != weights.shape:
                self._weights = weights.clone()  # the graph's own buffer (a new one: a new key)
            else:
                self._weights.copy_(weights)
        self._copy_goals(push_model)
        return (cost, cost.fused, push_model, *self._goals, self._weights)

    def launch(self, cost, recorded: RecordedEvaluation, step_costs: torch.Tensor, terminal: torch.Tensor,
               samples: slice) -> tuple:  # fmt: skip
        """Issue the launch over the samples ``samples`` inside a capture (the arguments of
        ``push_kernel._launch_inputs``, in its order, as views of those samples); returns what the graph reads, to
        keep alive."""
        batch = recorded.shape[0]
        states, fused, push_model = recorded.rollout.states, cost.fused, self._push_model
        _, groups, object_yaw = _check_rollout(states[fused.robot_key], states[fused.object_key],
                                               states[fused.yaw_key], recorded.rollout.contact_forces)  # fmt: skip
        _check_model(push_model, groups, batch)
        rollout_arrays = (states[fused.robot_key], states[fused.object_key], object_yaw,
                          recorded.rollout.contact_forces)  # fmt: skip
        inputs = [wp.from_torch(x.detach()[:, samples]) for x in rollout_arrays]
        inputs += [wp.from_torch(x) for x in self._goals]
        inputs += [wp.from_torch(push_model._groups, dtype=wp.int32), push_model.period, wp.from_torch(self._weights)]
        outputs = [wp.from_torch(step_costs[:, samples])]
        wp.launch(push_cost_kernel, dim=(batch, samples.stop - samples.start), inputs=inputs, outputs=outputs,
                  device=recorded.simulator.device)  # fmt: skip
        return inputs, outputs, push_model

    def fusable(self, cost, recorded: RecordedEvaluation) -> bool:
        """Whether the rollout can score its own steps (:meth:`rollout_step_cost`): a planar-push simulator, whose
        state rows hold the positions and yaw that the fused terms read."""
        fused = cost.fused
        return isinstance(recorded.simulator, PlanarPush) and (fused.robot_key, fused.object_key, fused.yaw_key) == (
            "robot_pos", "object_pos", "object_yaw")  # fmt: skip

    def rollout_step_cost(self, cost, recorded: RecordedEvaluation, terminal: torch.Tensor) -> tuple:
        """``(step cost wp.func, its parameters)`` for the simulator's costed rollout: the bound goals, weights and
        groups that :meth:`launch` binds (the same values, hence the same step costs), after :meth:`prepare`."""
        push_model = self._push_model
        _check_model(push_model, recorded.contacts.shape[-1], recorded.shape[0])
        parameters = PushStepCostParameters()
        parameters.goal_pos, parameters.alignment_goal, parameters.goal_yaw = (wp.from_torch(x) for x in self._goals)
        parameters.groups = wp.from_torch(push_model._groups, dtype=wp.int32)
        parameters.period = push_model.period
        parameters.weights = wp.from_torch(self._weights)
        parameters.samples = recorded.shape[1]
        return push_rollout_step_cost, parameters

    def has_terminal(self) -> bool:
        return False


class _PushPullLaunches:
    """The push-pull costs (:class:`aiflow.mppi.costs.push_pull.PushPullCost`, its stacked rows
    :class:`~aiflow.mppi.costs.push_pull.StackedPushPullCost`, alone or as the one module of a
    :class:`~aiflow.mppi.costs.base.CostStack`, M3P2I's): the step-cost launch (``push_pull_kernel``) and, where a
    member has a cost-to-go, the terminal launch (``cost_to_go_kernel``), with the arguments of the cost's bound
    launches (``push_pull._bind``): its ``_kernel_arguments`` and cost-to-go table, copied into bound tables."""

    def __init__(self):
        self._tables = _BoundTables()
        self._bound: tuple = ()
        self._scalars: tuple = ()

    @staticmethod
    def module(cost):
        """The push-pull module that scores every row of ``cost`` (None where there is none or a hook runs)."""
        if type(cost) is CostStack:
            if len(cost._runs) != 1 or _hooked(cost):
                return None
            module = cost._runs[0][1]
        else:
            module = cost
        if type(module) not in (PushPullCost, StackedPushPullCost) or _hooked(module):
            return None
        return module

    @classmethod
    def applies(cls, cost) -> bool:
        """Whether ``cost`` is a push-pull cost (:meth:`module`)."""
        return cls.module(cost) is not None

    def prepare(self, cost, recorded: RecordedEvaluation) -> tuple:
        """Read the cost's parameters (the members' weights, goal, obstacles, speed limits and cost-to-go) into the
        bound tables; returns what the launches bind (for the key)."""
        module = self.module(cost)
        device = recorded.device
        weights, goal, obstacle, speed_limit, dt, margin, gate = module._kernel_arguments(device)
        if type(module) is PushPullCost:
            to_go, rows = (module.cost_to_go,), 1
        else:
            to_go, rows = tuple(member.cost_to_go for member in module.members), module.rows
        table = _cost_to_go_rows(to_go, rows, device)
        sources = (weights, goal, obstacle, speed_limit) + (() if table is None else (table["packed"],))
        self._bound = tuple(self._tables.sync(i, source) for i, source in enumerate(sources))
        self._scalars = (float(dt), float(margin), float(gate))
        runs = cost._runs if type(cost) is CostStack else None
        return (cost, runs, module, *self._bound, *self._scalars)

    def launch(self, cost, recorded: RecordedEvaluation, step_costs: torch.Tensor, terminal: torch.Tensor,
               samples: slice) -> tuple:  # fmt: skip
        """Issue the launches over the samples ``samples`` inside a capture (views of those samples); returns what
        the graph reads, to keep alive."""
        states = recorded.rollout.states
        rollout = [wp.from_torch(x.detach()[:, samples]) for x in (states["robot_pos"], states["object_pos"],
                                                                    states["object_yaw"],
                                                                    recorded.rollout.contact_forces)]  # fmt: skip
        controls = wp.from_torch(recorded.controls[:, samples])
        tables = [wp.from_torch(x) for x in self._bound]
        device = recorded.simulator.device
        dim = (recorded.shape[0], samples.stop - samples.start)
        outputs = [wp.from_torch(step_costs[:, samples])]
        wp.launch(push_pull_kernel, dim=dim, inputs=[*rollout, controls, *tables[:4], *self._scalars], outputs=outputs,
                  device=device)  # fmt: skip
        if self.has_terminal():
            outputs.append(wp.from_torch(terminal[:, samples]))
            wp.launch(cost_to_go_kernel, dim=dim, inputs=[*rollout[:3], tables[4], tables[1]], outputs=outputs[1:],
                      device=device)  # fmt: skip
        return rollout, controls, tables, outputs

    def fusable(self, cost, recorded: RecordedEvaluation) -> bool:
        """Whether the rollout can score its own steps (:meth:`rollout_step_cost`): a planar-push simulator with
        the omnidirectional input, whose ``(v_1, v_2)`` are the controls the step cost reads."""
        return isinstance(recorded.simulator, PlanarPush) and recorded.simulator.control_dim == 3

    def rollout_step_cost(self, cost, recorded: RecordedEvaluation, terminal: torch.Tensor) -> tuple:
        """``(step cost wp.func, its parameters)`` for the simulator's costed rollout: the bound tables and scalars
        that :meth:`launch` binds (the same values, hence the same step costs), and the cost-to-go into ``terminal``
        ``(B, K)`` after the last step where a member has one; after :meth:`prepare`."""
        parameters = PushPullStepCostParameters()
        parameters.weights, parameters.goal, parameters.obstacle, parameters.speed_limit = (
            wp.from_torch(x) for x in self._bound[:4]
        )
        parameters.dt, parameters.margin, parameters.actuation_distance = self._scalars
        if self.has_terminal():
            parameters.table, parameters.terminal = wp.from_torch(self._bound[4]), 1
        else:  # read by no thread
            parameters.table, parameters.terminal = wp.from_torch(terminal[:1, :1]), 0
        parameters.cost_to_go = wp.from_torch(terminal)
        parameters.last_step = recorded.shape[2] - 1
        parameters.samples = recorded.shape[1]
        return push_pull_rollout_step_cost, parameters

    def has_terminal(self) -> bool:
        """Whether a member has a terminal cost-to-go (then ``prepare`` bound its table)."""
        return len(self._bound) == 5


_COSTS = (_PushCostLaunch, _PushPullLaunches)


class CapturedIteration:
    """The graphs of one controller's no-gradient iteration (module docstring) over ``recorded``'s buffers.

    Attributes
    ----------
    fuse_step_costs : score the steps inside the rollout where the simulator and the cost offer it (default True;
        False: the rollout, then the cost's launch, as before; the same costs either way).
    sample_on_threads : with rollout threads and the scored rollout, each thread samples its own chunk's inputs
        before rolling them out (default True; False: the sampling as a graph on the calling thread first, as
        before; the same samples either way).

    Parameters
    ----------
    recorded : the controller's :class:`aiflow.mppi.recorded_evaluation.RecordedEvaluation` (its buffers are the
        graphs' controls, state rows and contact forces).
    """

    fuse_step_costs: bool = True
    sample_on_threads: bool = True

    def __init__(self, recorded: RecordedEvaluation):
        self.recorded = recorded
        batch, samples, horizon, m = recorded.shape
        device = recorded.device
        self.step_costs = torch.empty(batch, samples, horizon, dtype=torch.float32, device=device)
        self.terminal = torch.empty(batch, samples, dtype=torch.float32, device=device)
        self.costs = torch.empty(batch, samples, dtype=torch.float32, device=device)
        self._cursor = torch.zeros(1, dtype=torch.int32, device=device)
        self._cursor_np = self._cursor.numpy()  # host memory: the index is one store
        self._float64: torch.Tensor | None = None
        self._zero_bound = torch.zeros(horizon * m, dtype=torch.float32, device=device)
        self._bank: torch.Tensor | None = None
        self._launches = None  # the cost's launches (_PushCostLaunch or _PushPullLaunches)
        self._key: tuple | None = None
        self._quick: tuple | None = None  # (bounds, bank, team, flags, cost key) of the key: the trusted comparison
        self._graph = None  # (the evaluation graph, or the sampling and the per-thread cost graphs; what they read)
        self._cost_tasks: list = []  # the per-thread cost graphs' replays (several rollout threads)
        self._scored_round = None  # several threads, fused: one round of the scored rollout's per-thread launches
        self._fused = False  # whether the graphs roll out with the step costs inside the rollout
        self._update_key: tuple | None = None
        self._update = None  # (update graph, the arrays it reads)

    @staticmethod
    def applies(controller, recorded: RecordedEvaluation) -> bool:
        """Whether the graphs can run ``controller``'s iteration over ``recorded``: a CPU Warp simulator with its
        own ``rollout_into`` (any number of rollout threads), the Halton or Gaussian sampler, the weighted push cost
        (:func:`aiflow.mppi.costs.push.push_cost` with its fused terms, no terminal weight, no hooks) or a push-pull
        cost (``PushPullCost``, ``StackedPushPullCost``, or one of them as the one module of a ``CostStack``: M3P2I's;
        no hooks), no control-cost term, and CPU capture available (any discount)."""
        simulator, cost, sampler = recorded.simulator, controller.model.cost, controller.sampler
        return (
            recorded.device.type == "cpu"
            and isinstance(simulator, WarpSimulator)
            and "rollout_into" not in simulator.__dict__
            and type(sampler) in (HaltonSplineSampler, GaussianSampler)
            and sampler.scale_tril.dtype == torch.float32
            and any(launches.applies(cost) for launches in _COSTS)
            and not controller.use_control_cost
            and capture_available()
        )

    def key(self, controller, cost_key: tuple, bounds) -> tuple:
        """What the evaluation graph binds (module docstring), as objects and numbers compared by identity (numbers
        by value)."""
        sampler = controller.sampler
        plan, best, scale = controller.plan, controller.best_sample, controller.noise_scale
        return (
            plan, plan.data_ptr(), best, best.data_ptr(), scale, scale.data_ptr(), *bounds,
            bool(controller.zero_noise_sample), bool(controller.previous_plan_sample), bool(controller.null_sample),
            bool(controller._scaled_noise), sampler, tuple(self._bank.shape), self.recorded.simulator._team,
            type(self._launches), *cost_key, self._fused, self.sample_on_threads,
        )  # fmt: skip

    def _draw_noise(self, controller) -> None:
        """The call's noise into the bank the graph reads, and its index into the cursor."""
        batch, samples, horizon, m = self.recorded.shape
        sampler = controller.sampler
        if type(sampler) is HaltonSplineSampler:
            bank, index = sampler.next_in_bank(batch, samples, horizon, controller.generator)
            if bank is not self._bank:
                if self._bank is None or self._bank.shape != bank.shape:
                    self._bank = torch.empty_like(bank)
                sampler.keep_bank_in(self._bank)
            self._cursor_np[0] = index
            return
        if self._bank is None:
            self._bank = torch.empty(1, batch, samples, horizon, m, dtype=torch.float32, device=self.recorded.device)
        sampler(batch, samples, horizon, controller.generator, out=self._bank[0])
        self._cursor_np[0] = 0

    def _capture(self, controller, bounds) -> None:
        """Record the evaluation graph from the bound arrays (a CPU capture records, it does not run)."""
        recorded = self.recorded
        batch, samples, horizon, m = recorded.shape
        width = horizon * m
        simulator = recorded.simulator
        controls = recorded.controls
        u_min, u_max = (self._zero_bound if u is None else u.reshape(width) for u in bounds)
        best = controller.best_sample if controller.previous_plan_sample else controller.plan
        sample_arrays = (self._bank.view(self._bank.shape[0], batch, samples, width), self._cursor,
                         controller.plan.view(batch, width), best.view(batch, width), controller.noise_scale, u_min,
                         u_max)  # fmt: skip
        flags = (controller.zero_noise_sample, controller.previous_plan_sample, controller.null_sample,
                 controller._scaled_noise, bounds[0] is not None, bounds[1] is not None)  # fmt: skip
        controls_rows = controls.view(batch * samples, horizon, m)
        rollout_kernel, rollout_inputs = simulator._rollout_inputs(
            wp.from_torch(controls_rows), wp.from_torch(recorded.states), wp.from_torch(recorded.contacts), horizon
        )
        device = simulator.device
        cost = controller.model.cost
        team = simulator._team
        step_cost = self._launches.rollout_step_cost(cost, recorded, self.terminal) if self._fused else None
        cost_rows = self.step_costs.view(batch * samples, horizon)

        def costed_rollout(worlds: slice) -> list:
            kernel, dim, inputs = simulator.costed_rollout_launch(*step_cost, controls_rows, recorded.states,
                                                                  recorded.contacts, cost_rows, worlds)  # fmt: skip
            wp.launch(kernel, dim=dim, inputs=inputs, device=device)
            return inputs

        sample_inputs = SampleInputs()
        (sample_inputs.noise, sample_inputs.cursor, sample_inputs.plan, sample_inputs.best, sample_inputs.noise_scale,
         sample_inputs.u_min, sample_inputs.u_max) = (wp.from_torch(x) for x in sample_arrays)  # fmt: skip
        (sample_inputs.zero_noise_sample, sample_inputs.best_sample, sample_inputs.null_sample, sample_inputs.scaled,
         sample_inputs.lower, sample_inputs.upper) = (int(flag) for flag in flags)  # fmt: skip
        sample_inputs.controls = wp.from_torch(controls.view(batch, samples, width))
        graphs = [None]
        on_threads = team is not None and step_cost is not None and self.sample_on_threads
        if not on_threads:
            with scoped_capture() as capture:
                wp.launch(sample_worlds_kernel, dim=batch * samples, inputs=[sample_inputs, 0], device=device)
                if team is None and step_cost is not None:  # the rollout scores its own steps
                    cost_arrays = [costed_rollout(slice(0, simulator.num_worlds)), step_cost]
                elif team is None:
                    wp.launch(rollout_kernel, dim=simulator.num_worlds, inputs=rollout_inputs, device=device)
                    cost_arrays = [self._launches.launch(cost, recorded, self.step_costs, self.terminal,
                                                         slice(0, samples))]  # fmt: skip
            graphs = [capture.graph]
        self._scored_round = None
        if team is not None and step_cost is not None:
            # one recorded launch per rollout thread over its chunk of worlds (their sampling first, on_threads)
            prologue = None
            if on_threads:
                prologue = (sample_worlds_kernel, [sample_inputs, 0], 1)
            self._scored_round, launches = simulator.scored_rollout_round(*step_cost, controls_rows, recorded.states,
                                                                          recorded.contacts, cost_rows,
                                                                          prologue=prologue)  # fmt: skip
            cost_arrays = [step_cost, launches]
        elif team is not None:  # the rollout on the simulator's threads, then one cost graph per thread (its samples)
            chunks = min(team.threads, samples)  # fewer samples than threads: the other threads idle
            bounds_k = [samples * i // chunks for i in range(chunks + 1)]
            cost_arrays = []
            for start, stop in zip(bounds_k[:-1], bounds_k[1:], strict=True):
                with scoped_capture() as capture:
                    cost_arrays.append(self._launches.launch(cost, recorded, self.step_costs, self.terminal,
                                                             slice(start, stop)))  # fmt: skip
                graphs.append(capture.graph)
        # the graphs read these arrays where they were at capture: keep them (and their Warp views) alive
        self._graph = (tuple(graphs), (sample_arrays, sample_inputs, rollout_inputs, cost_arrays, bounds, controls,
                                       controls_rows))  # fmt: skip
        self._cost_tasks = [functools.partial(wp.capture_launch, graph) for graph in graphs[1:]]
        if team is not None and self._scored_round is None:
            self._cost_tasks += [_idle] * (team.threads - len(self._cost_tasks))

    def evaluate(self, controller, trusted: bool = False) -> torch.Tensor | None | bool:
        """Stages 1 and 2 of ``controller`` from the worlds' reset state (the evaluation graph, then the finiteness
        test and the sum over the horizon): the costs ``S`` ``(B, K)`` (this object's buffer, overwritten by the
        next call; the controls are ``recorded.controls``), or None where a float32 sum overflowed although the step
        and terminal costs are finite (the caller then updates from the costs summed in float64,
        :meth:`float64_costs`). ``trusted``: the controller's part of the key (its buffers, flags and sampler) is
        known unchanged since the last call (``MPPI._trusted_iteration``), so only the
        cost's part, the bounds, the noise bank, the rollout threads and the fusion are compared; False (before
        any side effect) where the cost no longer fits the graphs."""
        recorded = self.recorded
        batch, samples, _, _ = recorded.shape
        cost = controller.model.cost
        if self._launches is None or not self._launches.applies(cost):
            if trusted:
                return False
            self._launches = next(launches for launches in _COSTS if launches.applies(cost))()
        cost_key = self._launches.prepare(cost, recorded)
        fused = self._fused = self.fuse_step_costs and self._launches.fusable(cost, recorded)
        self._draw_noise(controller)
        bounds = controller.step_bounds()
        quick = self._quick
        team = recorded.simulator._team
        if not (trusted and quick is not None and quick[0] is bounds and quick[1] is self._bank and quick[2] is team
                and quick[3] == (fused, self.sample_on_threads) and _same(cost_key, quick[4])):  # fmt: skip
            key = self.key(controller, cost_key, bounds)
            if not _same(key, self._key):
                self._capture(controller, bounds)
                self._key = key
            self._quick = (bounds, self._bank, team, (fused, self.sample_on_threads), cost_key)
        graphs, keep = self._graph
        if graphs[0] is not None:  # None: the rollout threads sample their own worlds (_capture)
            wp.capture_launch(graphs[0])
        simulator = recorded.simulator
        if self._scored_round is not None:  # the scored rollout's chunks on the simulator's threads, balanced
            self._scored_round()
        elif len(graphs) > 1:  # the simulator's threaded rollout (its balanced chunks), the costs on the same threads
            simulator.rollout_into(keep[-1], recorded.states, recorded.contacts)
            simulator._team.run(self._cost_tasks)
        step_costs = self.step_costs
        terminal = self.terminal if self._launches.has_terminal() else None
        broken = recorded.non_finite_worlds()
        if broken is not None:  # a world that blew up must not steer the plan (RecordedEvaluation.evaluate)
            step_costs = step_costs.masked_fill(broken.view(batch, samples, 1), math.inf)
            if terminal is not None:  # +inf, not inf + NaN
                terminal = terminal.masked_fill(broken.view(batch, samples), math.inf)
        if recorded.gamma == 1.0:
            torch.sum(step_costs, dim=-1, out=self.costs)
            if terminal is not None:
                self.costs.add_(terminal)
        else:
            self.costs.copy_(stages.discounted_costs(step_costs, terminal, recorded.gamma))
        if not all_finite(self.costs) and all_finite(step_costs) and (terminal is None or all_finite(terminal)):
            # a float32 sum overflowed: float64
            self._float64 = stages.discounted_costs(step_costs.double(), None if terminal is None else
                                                    terminal.double(), recorded.gamma)  # fmt: skip
            return None
        return self.costs

    def update(self, launches: tuple[tuple[BoundFusedUpdate, torch.Tensor, torch.Tensor], ...],
               trusted: bool = False) -> None:  # fmt: skip
        """Run the update graph: the fused updates ``(bound update, costs (B', K'), controls (B', K', T, m))`` in
        order, each as its ``__call__`` would (persistent contiguous inputs; captured again when an update or an
        input moved). Their outputs are the updates' :meth:`~aiflow.mppi.weighting.BoundFusedUpdate.outputs`.
        ``trusted``: the same updates of the same buffers as the last call (the control-rate path), not compared."""
        if not (trusted and self._update is not None):
            self._update_inputs(launches)
        for bound, _, _ in launches:
            bound.copy_bounds()
        wp.capture_launch(self._update[0])

    def _update_inputs(self, launches) -> None:
        """Capture the update graph again where an update or an input moved (:meth:`update`)."""
        key = tuple(item for bound, costs, controls in launches
                    for item in (bound, costs.data_ptr(), tuple(costs.shape), controls.data_ptr(),
                                 tuple(controls.shape)))  # fmt: skip
        if not _same(key, self._update_key):
            with scoped_capture() as capture:
                for bound, costs, controls in launches:
                    bound.launch_into_capture(costs, controls)
            self._update, self._update_key = (capture.graph, launches), key

    def run(self, controller, trusted: bool = False) -> tuple[torch.Tensor, ...] | None | bool:
        """One MPPI iteration of ``controller`` from the worlds' reset state: the fused update's ``(U* (B, T, m),
        weights (B, K), eta (B,), rho (B,), feasible (B,))`` (views of the bound update's output, as its call returns
        them), the plan warm-started and beta and the best sample stored; None where a float32 sum overflowed
        although the step costs are finite, False where the cost no longer fits a ``trusted`` call
        (:meth:`evaluate`). ``trusted``: the control-rate path; the controller's bound update is its last one."""
        bound_update = controller._bound_update if trusted else controller._plan_update(self.recorded.shape[1],
                                                                                         warm_start=True)  # fmt: skip
        costs = self.evaluate(controller, trusted)
        if costs is None or costs is False:
            return costs
        self.update(((bound_update, self.costs, self.recorded.controls),), trusted)
        return bound_update.outputs()

    def float64_costs(self) -> torch.Tensor:
        """``S`` ``(B, K)`` of the last evaluation summed in float64 (where :meth:`evaluate` returned None)."""
        return self._float64
