"""Shared machinery of the Warp simulators: per-world parameters and their randomisation, reset, rollout,
step, and the differentiable (``wp.Tape``) rollout wrapped as a ``torch.autograd.Function``.

Data-oriented split (Newton / Warp style):

* *model*: per-world parameters ``world_params`` ``(K, P)`` (masses, frictions, sizes; named by
  ``param_names``, viewable as a TensorDict through :attr:`WarpSimulator.params`) plus constants fixed at
  construction (time step, gains, obstacles);
* *state*: ``(K, D)`` rows laid out by ``state_layout`` (e.g. ``robot_pos`` 2, ``robot_vel`` 2);
* *control*: ``(K, T, m)`` input sequences handed to :meth:`WarpSimulator.rollout`.

Randomisation: per world and per parameter,

    relative uniform:  p_k = p_nominal (1 + a u_k),  u_k ~ U(-1, 1)        (masses, frictions; a = 0.3)
    additive Gaussian: p_k = p_nominal + s z_k,      z_k ~ N(0, 1)         (sizes; s = 1-5 mm)

re-drawn by :meth:`WarpSimulator.resample`. A "real world" is the same class built with ``num_worlds=1`` and
``randomisation=None`` (nominal parameters), advanced with :meth:`WarpSimulator.step`.

Subclasses provide the kernels: ``_rollout_inputs`` (the fused kernel: the whole time loop in one launch, one
thread per world, forward only) and ``_record_substep`` (one sub-step as differentiable launches, recorded on
a tape by :meth:`WarpSimulator.rollout_differentiable`); optionally ``costed_rollout_launch`` (the fused kernel that
also writes each step's cost from a caller's ``wp.func``, :meth:`WarpSimulator.rollout_costed_into`).
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import math
import numbers
import weakref
from collections.abc import Callable, Mapping, Sequence
from typing import ClassVar

import torch
import warp as wp
from tensordict import TensorDict

from physics.protocol import Randomisation, Rollout, Simulator, StateSpec, Step, check_finite
from physics.replay import RecordedLaunch
from physics.threads import Balance, ThreadTeam, balanced_sizes

__all__ = ["MIN_SIZE", "Randomisation", "WarpSimulator", "torch_stream"]

# Smallest size a Gaussian size perturbation may produce (m): keeps radii and half extents positive.
MIN_SIZE = 1.0e-3


def _torch_device(device: str) -> torch.device:
    return torch.device(str(wp.device_to_torch(device)))


def torch_stream(device: torch.device):
    """Context that runs Warp launches on torch's current CUDA stream (so kernels and torch ops on the shared
    buffers are ordered); a no-op on the CPU."""
    if device.type != "cuda":
        return contextlib.nullcontext()
    return wp.ScopedStream(wp.stream_from_torch(torch.cuda.current_stream(device)))


def check_positive(name: str, value) -> float:
    """``value`` as a float if it is a finite real number > 0 (a ``ValueError`` naming ``name`` otherwise): a
    setting of inf or NaN would reach the kernels as a non-finite step, radius or gain."""
    number = isinstance(value, numbers.Real) and not isinstance(value, bool)
    if not (number and 0.0 < value < math.inf):
        raise ValueError(f"{name} must be positive and finite, got {value!r}")
    return float(value)


def _in_turn(first: Callable[[], None], then: Callable[[], None]) -> None:
    """``first()``, then ``then()`` (one rollout thread's task of two launches)."""
    first()
    then()


class WarpSimulator(Simulator):
    """Base of the batched Warp simulators (the contract of :mod:`physics.protocol`).

    Parameters
    ----------
    num_worlds : int
        K, the number of simulated worlds (one thread each).
    nominal : Mapping[str, float]
        nominal value of every name in ``param_names``.
    randomisation : Randomisation | None
        per-world noise; ``None`` keeps every world nominal.
    dt : float
        control period (s); each control step is integrated in ``substeps`` semi-implicit Euler sub-steps.
    substeps : int
        sub-steps per control step (penalty contact needs ``h = dt / substeps`` well below ``sqrt(m / k)``).
    device : str
        Warp device, e.g. ``"cpu"`` or ``"cuda:0"``; tensors live on the matching torch device.
    seed : int
        seed of the generator used by :meth:`resample`.
    """

    state_layout: ClassVar[tuple[tuple[str, int], ...]]
    param_names: ClassVar[tuple[str, ...]]
    contact_groups: ClassVar[tuple[str, ...]]

    def __init__(
        self,
        num_worlds: int,
        nominal: Mapping[str, float],
        randomisation: Randomisation | None,
        dt: float,
        substeps: int,
        device: str,
        seed: int,
    ) -> None:
        if isinstance(num_worlds, bool) or not isinstance(num_worlds, int) or num_worlds < 1:
            raise ValueError(f"num_worlds must be a positive int, got {num_worlds!r}")
        check_positive("dt", dt)
        if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
            raise ValueError(f"substeps must be a positive int, got {substeps!r}")
        missing = set(self.param_names) - set(nominal)
        if missing:
            raise ValueError(f"nominal is missing parameters {sorted(missing)}")
        for name in self.param_names:
            if not float(nominal[name]) >= 0.0:
                raise ValueError(f"nominal {name} must be finite and non-negative, got {nominal[name]!r}")
        if randomisation is not None:
            for table in (randomisation.relative_uniform, randomisation.additive_gaussian):
                for name, value in table.items():
                    if name not in self.param_names:
                        raise ValueError(f"randomisation names unknown parameter {name!r}; known {self.param_names}")
                    if not 0.0 <= float(value) < (1.0 if table is randomisation.relative_uniform else float("inf")):
                        raise ValueError(f"randomisation of {name} must be in [0, 1) / >= 0, got {value!r}")
        self.num_worlds = num_worlds
        self.dt = float(dt)
        self.substeps = substeps
        self.device = str(wp.get_device(device))
        self.torch_device = _torch_device(self.device)
        self.randomisation = randomisation
        self.nominal = torch.tensor(
            [float(nominal[name]) for name in self.param_names], dtype=torch.float32, device=self.torch_device
        )
        self.world_params = self.nominal.expand(num_worlds, -1).contiguous()
        self._generator = torch.Generator(device="cpu").manual_seed(seed)
        self.state_dim = sum(size for _, size in self.state_layout)
        self.state_spec = StateSpec(
            tuple((name, (size,)) for name, size in self.state_layout),
            optional=frozenset(name for name, _ in self.state_layout if name.endswith("_vel")),
        )
        self.num_contact_groups = len(self.contact_groups)
        self._initial = torch.zeros(num_worlds, self.state_dim, dtype=torch.float32, device=self.torch_device)
        self._initial_wp = wp.from_torch(self._initial)
        self._launches, self._descriptors, self._pointers = None, None, None
        self.threads, self._team, self._balance, self._sizes = 1, None, None, None
        if randomisation is not None:
            self.resample()

    # ------------------------------------------------------------------ model
    @property
    def params(self) -> TensorDict:
        """Per-world parameters as a TensorDict, batch ``(K,)``, entries ``(K,)`` (views of ``world_params``)."""
        return TensorDict(
            {name: self.world_params[:, i] for i, name in enumerate(self.param_names)},
            batch_size=(self.num_worlds,),
        )

    def resample(self) -> None:
        """Draw new per-world parameters from the nominal ones and ``randomisation`` (module docstring)."""
        params = self.nominal.expand(self.num_worlds, -1).clone().cpu()
        if self.randomisation is not None:
            for name, spread in self.randomisation.relative_uniform.items():
                i = self.param_names.index(name)
                u = torch.rand(self.num_worlds, generator=self._generator) * 2.0 - 1.0
                params[:, i] = params[:, i] * (1.0 + float(spread) * u)
            for name, std in self.randomisation.additive_gaussian.items():
                i = self.param_names.index(name)
                z = torch.randn(self.num_worlds, generator=self._generator)
                params[:, i] = (params[:, i] + float(std) * z).clamp_min(MIN_SIZE)
        self.world_params.copy_(params.to(self.torch_device))

    # ------------------------------------------------------------------ state
    def _pack(self, rows: torch.Tensor) -> dict[str, torch.Tensor]:
        out, start = {}, 0
        for name, size in self.state_layout:
            out[name] = rows[..., start : start + size]
            start += size
        return out

    def _unpack(self, state: TensorDict) -> torch.Tensor:
        """``(K, D)`` rows from a state TensorDict of batch ``(K,)``, or one ``(1, D)`` row (to broadcast) from
        batch ``()`` (missing velocities are zero)."""
        one = isinstance(state, TensorDict) and not state.batch_size  # one state for every world: stack one row
        entries = self.state_spec.validate(state, 1 if one else self.num_worlds, self.torch_device)
        rows = torch.cat(list(entries.values()), dim=-1)
        check_finite("state", rows)
        return rows

    def state_entries(self, rows: torch.Tensor) -> dict[str, torch.Tensor]:
        """The named state entries (``state_layout``) of state rows ``(..., D)``, as views of ``rows``."""
        return self._pack(rows)

    def reset(self, state: TensorDict) -> None:
        """Set every world to the observed ``state`` (batch ``()``, broadcast to all K worlds; batch ``(K,)``
        sets each world)."""
        if isinstance(state, TensorDict) and not state.batch_size:
            # the control-rate case, one observed state with every entry in place: one cat, one finiteness sum
            try:  # TensorDict.__getitem__ is a third of .get(name, default)'s cost; a missing entry: the general path
                values = [state[name] for name, _ in self.state_layout]
            except KeyError:
                values = [None] * len(self.state_layout)
            if all(v is not None and v.dtype == torch.float32 and v.shape == (size,) and v.device == self.torch_device
                   for v, (_, size) in zip(values, self.state_layout, strict=True)):  # fmt: skip
                rows = torch.cat(values)
                check_finite("state", rows)
                self._initial.copy_(rows)
                return
        self._initial.copy_(self._unpack(state))

    def reset_rows(self, rows: torch.Tensor) -> None:
        """:meth:`reset` from state rows (laid out by ``state_layout``), without a TensorDict: ``rows`` ``(B, D)``
        float32 with ``K = B G``, world ``b G + g`` starting from row b (``B = K``: one row per world; ``B = 1``:
        one state for all), e.g. B problems of G samples each. The rows are tested for finiteness."""
        batch = rows.shape[0] if rows.dim() == 2 else 0
        if (rows.dim() != 2 or rows.shape[1] != self.state_dim or batch < 1 or self.num_worlds % batch
                or rows.dtype != torch.float32):  # fmt: skip
            raise ValueError(f"rows: expected float32 state rows (B, {self.state_dim}) with B dividing "
                             f"K={self.num_worlds}, got {rows.dtype} {tuple(rows.shape)}")  # fmt: skip
        check_finite("state", rows)
        self._initial.view(batch, self.num_worlds // batch, self.state_dim).copy_(rows[:, None])

    @property
    def state(self) -> TensorDict:
        """The current (reset or stepped) state: batch ``()`` for one world, ``(K,)`` otherwise."""
        rows = self._initial[0] if self.num_worlds == 1 else self._initial
        return TensorDict(self._pack(rows.clone()), batch_size=tuple(rows.shape[:-1]))

    # --------------------------------------------------------------- rollouts
    def _check_controls(self, controls: torch.Tensor) -> torch.Tensor:
        return self.check_controls(controls).detach().to(device=self.torch_device, dtype=torch.float32).contiguous()

    def rollout(self, controls: torch.Tensor) -> Rollout:
        """Roll out ``controls`` ``(K, T, m)`` from the reset state in one kernel launch (forward only).

        Returns states (TensorDict batch ``(K, T)``, the state after each control step) and contact forces
        ``(K, T, C)`` (per group, the sum over contacts of the contact force magnitude, averaged over sub-steps).
        """
        controls = self._check_controls(controls)
        k, horizon, _ = controls.shape
        states = torch.empty(k, horizon, self.state_dim, device=self.torch_device)
        contacts = torch.empty(k, horizon, self.num_contact_groups, device=self.torch_device)
        with torch_stream(self.torch_device):
            self._launch_fused(controls, states, contacts, horizon)
        return Rollout(TensorDict(self._pack(states), batch_size=(k, horizon)), contacts)

    def rollout_into(self, controls: torch.Tensor, states: torch.Tensor, contacts: torch.Tensor) -> None:
        """:meth:`rollout` into the caller's buffers, without TensorDicts: ``controls`` ``(K, T, m)``, state rows
        ``states`` ``(K, T, D)`` (laid out by ``state_layout``; :meth:`state_entries` names them) and ``contacts``
        ``(K, T, C)``, all float32, contiguous, on the simulator's device (a control loop that keeps its buffers
        between calls). The controls are not tested for finiteness: non-finite inputs give non-finite rows."""
        horizon = self._check_buffers(controls, states, contacts)
        with torch_stream(self.torch_device):
            self._launch_fused(controls, states, contacts, horizon)

    def _check_buffers(self, controls: torch.Tensor, *outputs: torch.Tensor) -> int:
        """``controls`` ``(K, T, m)`` and the outputs (states ``(K, T, D)``, contacts ``(K, T, C)``, then the step
        costs ``(K, T)`` where given) as :meth:`rollout_into` takes them; returns T."""
        k, horizon = self.num_worlds, controls.shape[1] if controls.dim() == 3 else 0
        expected = ((k, horizon, self.control_dim), (k, horizon, self.state_dim), (k, horizon, self.num_contact_groups),
                    (k, horizon))  # fmt: skip
        names = ("controls", "states", "contacts", "costs")
        for name, value, shape in zip(names, (controls, *outputs), expected, strict=False):
            if (tuple(value.shape) != shape or value.dtype != torch.float32 or not value.is_contiguous()
                    or value.device != self.torch_device or horizon < 1):  # fmt: skip
                raise ValueError(f"{name}: expected a contiguous float32 tensor {shape} on {self.torch_device} "
                                 f"(T >= 1), got {value.dtype} {tuple(value.shape)} on {value.device}")  # fmt: skip
        return horizon

    def costed_rollout_launch(self, step_cost: wp.Function, parameters, controls: torch.Tensor, states: torch.Tensor,
                              contacts: torch.Tensor, costs: torch.Tensor,
                              worlds: slice | None = None) -> tuple[wp.Kernel, int, list] | None:  # fmt: skip
        """``(kernel, dim, inputs)`` of the fused rollout that also writes each control step's cost ``costs``
        ``(K, T)`` (``step_cost``, a ``wp.func`` of the signature that the subclass documents, with ``parameters``, a
        value of a Warp struct) over the worlds ``worlds`` (default all), for ``wp.launch`` (e.g. inside a graph
        capture); buffers as :meth:`rollout_into`'s. ``inputs`` end with ``(first_world, parameters, states,
        contacts, costs)``: the arrays are whole, the launch's ``dim`` threads score the worlds from ``first_world``
        on (``worlds.start``). None where the simulator offers no such kernel (this default)."""
        return None

    def scored_rollout_round(
        self, step_cost: wp.Function, parameters, controls: torch.Tensor, states: torch.Tensor, contacts: torch.Tensor,
        costs: torch.Tensor, prologue: tuple[wp.Kernel, Sequence, int] | None = None,
    ) -> tuple[Callable[[], None], tuple] | None:  # fmt: skip
        """With :meth:`set_threads`: the scored rollout (:meth:`costed_rollout_launch`) recorded once per rollout
        thread over these buffers; returns ``(run, launches)``: ``run()`` replays thread i's launch over chunk i of
        the current :attr:`chunk_sizes` (its dimension and first world set, no re-recording) in one balanced round
        (:meth:`run_chunks`); the caller keeps ``launches`` alive with the buffers. ``prologue`` ``(kernel, inputs,
        index)``: a launch of one thread per world whose input ``index`` is the first world of the launch (e.g. the
        sampling of the worlds' inputs), recorded per thread too and replayed over the same chunk on the same thread
        right before its rollout. None without rollout threads or where the simulator offers no scored rollout."""
        launch = self.costed_rollout_launch(step_cost, parameters, controls, states, contacts, costs)
        if launch is None or self._team is None:
            return None
        kernel, dim, inputs = launch
        first_world = len(inputs) - 5
        launches = [RecordedLaunch(kernel, dim, inputs, device=self.device) for _ in range(self.threads)]
        runs = [launch.run for launch in launches]
        per_thread = [[(launch, first_world)] for launch in launches]  # each thread's launches, first-world index
        if prologue is not None:
            pro_kernel, pro_inputs, pro_first = prologue
            before = [RecordedLaunch(pro_kernel, dim, pro_inputs, device=self.device) for _ in range(self.threads)]
            for own, launch in zip(per_thread, before, strict=True):
                own.append((launch, pro_first))
            runs = [functools.partial(_in_turn, first.run, then.run) for first, then in zip(before, launches,
                                                                                           strict=True)]  # fmt: skip

        def run() -> None:
            start = 0
            for own, size in zip(per_thread, self.chunk_sizes, strict=True):
                for recorded, index in own:
                    recorded.set_dim(size)
                    recorded.set_scalars(index, (start,))
                start += size
            self.run_chunks(runs)

        return run, (per_thread, inputs, prologue)

    def rollout_costed_into(self, step_cost: wp.Function, parameters, controls: torch.Tensor, states: torch.Tensor,
                            contacts: torch.Tensor, costs: torch.Tensor) -> None:  # fmt: skip
        """:meth:`rollout_into` that also writes the step costs ``costs`` ``(K, T)`` (:meth:`costed_rollout_launch`),
        in one launch on this thread; ValueError where the simulator offers no such kernel."""
        self._check_buffers(controls, states, contacts, costs)
        launch = self.costed_rollout_launch(step_cost, parameters, controls, states, contacts, costs)
        if launch is None:
            raise ValueError(f"step_cost: {type(self).__name__} offers no rollout with step costs")
        kernel, dim, inputs = launch
        with torch_stream(self.torch_device):
            wp.launch(kernel, dim=dim, inputs=inputs, device=self.device)

    def step(self, control: torch.Tensor) -> Step:
        """Advance the worlds by one control step with ``control`` ``(m,)`` (one world) or ``(K, m)``, keep
        the result as the new state and return it with the step's contact forces (:class:`Step`)."""
        result = self.rollout(self.check_control(control)[:, None, :])
        rows = torch.cat([result.states[name][:, 0] for name, _ in self.state_layout], dim=-1)
        self._initial.copy_(rows)
        forces = result.contact_forces[:, 0]
        return Step(self.state, forces[0] if self.num_worlds == 1 else forces)

    def rollout_differentiable(self, controls: torch.Tensor, world_params: torch.Tensor | None = None) -> Rollout:
        """Roll out with one recorded launch per sub-step on a ``wp.Tape``; gradients of any scalar function
        of the returned states and contact forces flow back to ``controls`` ``(K, T, m)`` and ``world_params``
        ``(K, P)`` (default: this simulator's parameters, as a leaf without gradient).

        Same equations and outputs as :meth:`rollout` (up to float rounding); slower (``2 T substeps`` launches).
        """
        self.check_controls(controls)  # type, (K, T, m), finiteness: the contract's named errors
        if world_params is None:
            world_params = self.world_params
        if tuple(world_params.shape) != tuple(self.world_params.shape):
            raise ValueError(f"world_params must have shape {tuple(self.world_params.shape)}")
        if not torch.isfinite(world_params).all():
            raise ValueError("world_params contain NaN or infinite values")
        k, horizon, _ = controls.shape
        substates, subcontacts = _TapeRollout.apply(self, controls, world_params)
        s = self.substeps
        states = substates[s::s].transpose(0, 1)
        contacts = subcontacts.reshape(horizon, s, k, self.num_contact_groups).mean(dim=1).transpose(0, 1)
        return Rollout(TensorDict(self._pack(states), batch_size=(k, horizon)), contacts)

    def set_threads(self, threads: int) -> None:
        """Split every fused rollout into ``threads`` contiguous chunks of worlds, each launched from its own
        thread (:class:`physics.threads.ThreadTeam`: Warp releases the GIL while a CPU kernel runs, so the chunks
        run on separate cores). The chunk sizes start equal and are then balanced from the measured start and
        per-world times (:class:`physics.threads.Balance`), so that the chunks end together. Results are
        identical to one launch (one Warp thread per world either way). ``1`` (default) is a single launch; on
        CUDA one launch already fills the device, so the setting only applies to the CPU."""
        if isinstance(threads, bool) or not isinstance(threads, int) or not 1 <= threads <= self.num_worlds:
            raise ValueError(f"threads: expected an int in [1, num_worlds={self.num_worlds}], got {threads!r}")
        if self._team is not None:
            self._team.close()
        self.threads, self._launches, self._descriptors = threads, None, None
        self._team, self._balance, self._sizes = None, None, None
        if threads > 1 and self.torch_device.type == "cpu":
            self._team = ThreadTeam(threads, name="warp-rollout")
            weakref.finalize(self, self._team.close)
            self._balance = Balance(threads)
            self._sizes = balanced_sizes(self.num_worlds, [0.0] * threads, [1.0] * threads)  # equal to start with

    @property
    def chunk_sizes(self) -> tuple[int, ...]:
        """Worlds per rollout thread (balanced over the calls; ``(K,)`` with one thread)."""
        return (self.num_worlds,) if self._sizes is None else tuple(self._sizes)

    def _record(self, controls: torch.Tensor, states: torch.Tensor, contacts: torch.Tensor, horizon: int, worlds):
        """Record the fused launch over the worlds ``worlds`` (a slice): the per-world arrays (controls, outputs,
        parameters, initial state) are bound as views of those rows. Returns ``(launch, controls_index,
        horizon_index)``, the positions of the per-call arguments."""
        whole = (wp.from_torch(controls), wp.from_torch(states), wp.from_torch(contacts))
        kernel, inputs = self._rollout_inputs(*whole, horizon)
        if inputs[-3] != horizon or inputs[-2] is not whole[1] or inputs[-1] is not whole[2]:
            raise RuntimeError("_rollout_inputs must end with (horizon, states, contacts)")
        controls_index = next(i for i, x in enumerate(inputs) if x is whole[0])
        per_world = (*whole, *self._per_world_inputs())
        inputs = [x[worlds] if any(x is y for y in per_world) else x for x in inputs]
        count = worlds.stop - worlds.start
        return RecordedLaunch(kernel, count, inputs, device=self.device), controls_index, len(inputs) - 3

    def _launch_fused(self, controls: torch.Tensor, states: torch.Tensor, contacts: torch.Tensor, horizon: int) -> None:
        """Launch the fused rollout kernel on contiguous ``controls``, ``states``, ``contacts``.

        Each chunk's launch is recorded once (:class:`physics.replay.RecordedLaunch`) and replayed with only the
        per-call arguments swapped in: the horizon and three array descriptors (``array_t``) whose data pointers are set
        to this call's tensors plus the chunk's row offset (the descriptors are rebuilt only when a shape or the chunk
        bounds change). One chunk: one launch on this thread; with :meth:`set_threads` the thread team runs one
        chunk per thread and the launches are re-recorded when the balance moves the chunk bounds."""
        sizes = self.chunk_sizes
        if self._launches is None:
            bounds = list(itertools.accumulate(sizes, initial=0))
            chunks = [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
            self._launches = [(self._record(controls, states, contacts, horizon, rows), rows) for rows in chunks]
            self._descriptors = None
            self._pointers = None
        tensors = (controls, states, contacts)
        key = tuple((t.shape, t.stride()) for t in tensors)
        if self._descriptors is None or self._descriptors[0] != key:
            per_chunk = []
            for _, rows in self._launches:
                descriptors = [wp.from_torch(t[rows], return_ctype=True) for t in tensors]
                for descriptor in descriptors:  # re-pointed every call: keep no reference to this call's tensors
                    descriptor._ref = descriptor._gradref = None
                per_chunk.append([(d, d.data - t.data_ptr()) for d, t in zip(descriptors, tensors, strict=True)])
            self._descriptors = (key, per_chunk)
            self._pointers = None
        pointers = (controls.data_ptr(), states.data_ptr(), contacts.data_ptr())
        last = self._pointers or (None, None, None)
        per_chunk = self._descriptors[1]
        for ((launch, controls_index, horizon_index), _), chunk in zip(self._launches, per_chunk, strict=True):
            positions = (controls_index, horizon_index + 1, horizon_index + 2)
            for (descriptor, offset), pointer, previous, position in zip(chunk, pointers, last, positions, strict=True):
                if pointer != previous:  # only the arguments whose tensor moved (persistent outputs stay bound)
                    descriptor.data = pointer + offset
                    launch.set_arrays(position, (descriptor,))
            launch.set_scalars(horizon_index, (horizon,))
        self._pointers = pointers
        if self._team is None:
            self._launches[0][0][0].run(self.torch_device)
        else:
            self.run_chunks([launch.run for (launch, _, _), _ in self._launches])

    def run_chunks(self, tasks: Sequence[Callable[[], None]]) -> None:
        """Run ``tasks[i]``, the work over the worlds of chunk i (:attr:`chunk_sizes`), on rollout thread i
        (:meth:`set_threads`), and balance the chunks from their measured times as the fused rollout does: the chunk
        sizes may change after the call (a caller that recorded launches over the chunks records them again)."""
        sizes = self.chunk_sizes
        starts, ends = self._team.run(tasks)
        self._balance.observe(sizes, starts, ends)
        proposal = self._balance.propose(sizes)
        if proposal is not None:
            self._sizes, self._launches = proposal, None

    # ------------------------------------------------------------ subclasses
    def _per_world_inputs(self) -> tuple:
        """The Warp arrays among the fused kernel's inputs that are indexed by world (first axis K), besides the
        controls and outputs: with :meth:`set_threads` each chunk's launch gets their rows of its worlds. Subclasses
        with more per-world arrays (e.g. per-world behaviours) add them."""
        return (self._params_wp, self._initial_wp)

    def _rollout_inputs(self, controls: wp.array, states: wp.array, contacts: wp.array, horizon: int):
        """``(kernel, inputs)`` of the fused rollout kernel; ``inputs`` end with ``(horizon, states, contacts)``."""
        raise NotImplementedError

    def _record_substep(
        self,
        j: int,
        controls: wp.array,
        params: wp.array,
        substates: wp.array,
        subcontacts: wp.array,
    ) -> None:
        """Launch sub-step ``j`` (control step ``j // substeps``): read ``substates[j]`` ``(K, D)``, write
        ``substates[j + 1]`` and ``subcontacts[j]`` ``(K, C)``; only writes to fresh arrays (tape-safe)."""
        raise NotImplementedError


class _TapeRollout(torch.autograd.Function):
    """``(controls (K, T, m), world_params (K, P)) -> (substates (T S + 1, K, D), subcontacts (T S, K, C))``.

    Forward records every sub-step launch on a ``wp.Tape``; backward seeds the tape with the incoming
    gradients and returns the adjoints of the controls and the parameters."""

    @staticmethod
    def forward(ctx, sim: WarpSimulator, controls: torch.Tensor, world_params: torch.Tensor):
        k, horizon, _ = controls.shape
        n = horizon * sim.substeps
        controls_wp = wp.from_torch(controls.detach().float().contiguous().clone(), requires_grad=True)
        params_wp = wp.from_torch(world_params.detach().float().contiguous().clone(), requires_grad=True)
        substates = wp.zeros((n + 1, k, sim.state_dim), dtype=float, device=sim.device, requires_grad=True)
        subcontacts = wp.zeros((n, k, sim.num_contact_groups), dtype=float, device=sim.device, requires_grad=True)
        tape = wp.Tape()
        with torch_stream(sim.torch_device):
            wp.copy(substates, sim._initial_wp, count=k * sim.state_dim)
            with tape:
                for j in range(n):
                    sim._record_substep(j, controls_wp, params_wp, substates, subcontacts)
        ctx.tape = tape
        ctx.torch_device = sim.torch_device
        ctx.arrays = (controls_wp, params_wp, substates, subcontacts)
        return wp.to_torch(substates).clone(), wp.to_torch(subcontacts).clone()

    @staticmethod
    def backward(ctx, grad_substates: torch.Tensor, grad_subcontacts: torch.Tensor):
        controls_wp, params_wp, substates, subcontacts = ctx.arrays
        with torch_stream(ctx.torch_device):
            ctx.tape.backward(
                grads={
                    substates: wp.from_torch(grad_substates.float().contiguous()),
                    subcontacts: wp.from_torch(grad_subcontacts.float().contiguous()),
                }
            )
        grad_controls = wp.to_torch(controls_wp.grad).clone()
        grad_params = wp.to_torch(params_wp.grad).clone()
        ctx.tape.zero()
        return None, grad_controls, grad_params
