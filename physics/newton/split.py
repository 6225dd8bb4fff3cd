"""K Newton worlds stepped as n contiguous chunks on n CPU threads, behind the simulator contract.

A Warp CPU kernel runs on the thread that launches it, and a replayed CPU graph (:func:`warp.capture_launch`) is
one native call that releases the GIL, so n chunks of worlds, each a Newton model of its own with its own
captured graph, run on n cores (:class:`physics.threads.ThreadTeam`). World ``w`` of chunk ``i`` is world
``first_i + w`` of the whole set: its randomised parameters are drawn for the whole set and sliced
(:class:`~physics.newton.worlds.NewtonWorlds`'s ``part``), and its physics is the same sequence of operations as in
one model of K worlds (contacts are generated pair by pair in the same order, and no sum mixes worlds), so every
world's rollout is bit-identical to the one-model run.

Build it with :meth:`NewtonWorlds.threaded <physics.newton.worlds.NewtonWorlds.threaded>` (or the same classmethod
of a subclass such as :class:`~physics.newton.gripper.GripperWorlds`)::

    planner = NewtonWorlds.threaded(500, scene, randomisation, seed=0, threads=2)
    planner.reset(state)
    out = planner.rollout(controls)       # (500, T, 7) -> states (500, T), contact forces (500, T, C)
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict

from physics.protocol import Randomisation, Rollout, Simulator, Step, check_finite
from physics.threads import ThreadTeam


class SplitWorlds(Simulator):
    """The worlds of ``parts`` (Newton world sets of one scene and class, chunk i holding the worlds ``first_i ..``
    of the whole set, in order) as one simulator of ``sum(num_worlds)`` worlds, one thread per part."""

    def __init__(self, parts: Sequence[Simulator]):
        parts = list(parts)
        if not parts or len({type(part) for part in parts}) != 1:
            raise ValueError("parts: expected world sets of one class")
        firsts = [part.part[0] for part in parts]
        sizes = [part.num_worlds for part in parts]
        total = sum(sizes)
        expected = [sum(sizes[:i]) for i in range(len(parts))]
        if firsts != expected or any(part.part[1] != total for part in parts):
            raise ValueError(f"parts: expected consecutive chunks of {total} worlds, got firsts {firsts}")
        self.parts, self.num_worlds = parts, total
        self.slices = [slice(first, first + size) for first, size in zip(firsts, sizes, strict=True)]
        head = parts[0]
        self.scene, self.dt, self.device = head.scene, head.dt, head.device
        self.state_spec, self.control_spec = head.state_spec, head.control_spec
        self.contact_groups = head.contact_groups
        self.joint_count, self.lower, self.upper = head.joint_count, head.lower, head.upper
        self.velocity_limit = head.velocity_limit
        self.team = ThreadTeam(len(parts), name="aiflow-newton")

    @property
    def threads(self) -> int:
        """The number of chunks (and threads)."""
        return len(self.parts)

    @property
    def parameters(self) -> dict[str, torch.Tensor]:
        """The per-world parameters ``{name: (K,)}`` of the whole set."""
        names = self.parts[0].parameters
        return {name: torch.cat([part.parameters[name] for part in self.parts]) for name in names}

    # ------------------------------------------------------------------ state
    def reset(self, state: TensorDict) -> None:
        """Set every world to ``state`` (batch ``()`` or ``(K,)``; keys of ``state_spec``)."""
        entries = self.state_spec.validate(state, self.num_worlds)
        for name, value in entries.items():
            check_finite(f"state[{name!r}]", value)
        for part, rows in zip(self.parts, self.slices, strict=True):
            part._load({name: value[rows] for name, value in entries.items()})

    def _gather(self, pieces: list[TensorDict]) -> TensorDict:
        state = torch.cat([piece if piece.batch_size else piece.unsqueeze(0) for piece in pieces])
        return state[0] if self.num_worlds == 1 else state

    @property
    def state(self) -> TensorDict:
        """The observed state of every world (batch ``(K,)``), with ``ee_pos`` and ``ee_quat``."""
        return self._gather([part.state for part in self.parts])

    def end_effector_pose(self) -> TensorDict:
        """``ee_pos`` ``(K, 3)`` and ``ee_quat`` ``(K, 4)`` at the observed joints."""
        return torch.cat([part.end_effector_pose() for part in self.parts])

    # ------------------------------------------------------------------ simulation
    def rollout(self, controls: torch.Tensor) -> Rollout:
        """Controls ``(K, T, m)`` from the observed state (left unchanged), each chunk on its thread; states
        ``(K, T)``, contact forces ``(K, T, C)``."""
        controls = self.check_controls(controls)
        self._prepare(controls.shape[1])
        results = self._on_threads(lambda part, rows: part._run(controls[rows]))
        record = torch.cat([record for record, _ in results])
        forces = torch.cat([forces for _, forces in results])
        return Rollout(self.parts[0]._split(record, tuple(record.shape[:2])), forces)

    def _on_threads(self, work) -> list:
        """``work(part, rows)`` for every chunk, chunk i on thread i; the results in chunk order."""
        results: list = [None] * len(self.parts)

        def task(i: int):
            def run() -> None:
                results[i] = work(self.parts[i], self.slices[i])

            return run

        self.team.run([task(i) for i in range(len(self.parts))])
        return results

    def _prepare(self, horizon: int) -> None:
        """Capture each part's graph of this horizon one after the other (Warp captures one graph per device at
        a time); a dictionary look-up once they exist."""
        for part in self.parts:
            part._buffers_for(horizon)

    def step(self, control: torch.Tensor) -> Step:
        """One control period with ``control`` ``(m,)`` or ``(K, m)``; the result becomes the observed state."""
        control = self.check_control(control)
        self._prepare(1)
        results = self._on_threads(lambda part, rows: part.step(control[rows]))
        state = self._gather([result.state for result in results])
        forces = torch.cat([result.contact_forces.reshape(-1, len(self.contact_groups)) for result in results])
        return Step(state, forces[0] if self.num_worlds == 1 else forces)

    def clone(self, num_worlds: int = 1, randomisation: Randomisation | None = None, seed: int = 0) -> SplitWorlds:
        """A new split world set of the same scene on as many threads as it has worlds, up to this one's
        (nominal parameters unless ``randomisation``), with the same control law."""
        head = self.parts[0]
        worlds = split(type(head), num_worlds, head.scene, randomisation, seed, head.device, head.capture,
                       min(self.threads, num_worlds))  # fmt: skip
        worlds.set_control_law(head.control_law)
        return worlds

    # ------------------------------------------------------------------ per-world inputs, sliced by chunk
    def place_obstacles(self, positions: torch.Tensor, radii: torch.Tensor | None = None) -> None:
        """:meth:`NewtonWorlds.place_obstacles` of every chunk, with its rows of per-world ``(K, N, ...)``
        inputs."""
        positions = torch.as_tensor(positions, dtype=torch.float32)
        radii = None if radii is None else torch.as_tensor(radii, dtype=torch.float32)
        for part, rows in zip(self.parts, self.slices, strict=True):
            part.place_obstacles(
                positions[rows] if positions.ndim == 3 else positions,
                None if radii is None else (radii[rows] if radii.ndim == 2 else radii),
            )

    def set_control_law(self, law=None) -> None:
        """:meth:`NewtonWorlds.set_control_law <physics.newton.worlds.NewtonWorlds.set_control_law>` of every
        chunk (each maps its own rows, on its thread)."""
        for part in self.parts:
            part.set_control_law(law)

    @property
    def behaviours(self) -> tuple[str, ...]:
        """The per-world behaviours of the parts (e.g. ``("gripper",)``)."""
        return getattr(self.parts[0], "behaviours", ())

    def set_behaviour(self, name: str, values) -> None:
        """``set_behaviour`` of every chunk with its rows of ``values`` (a scalar or ``(K,)``)."""
        values = torch.as_tensor(values, dtype=torch.float32)
        if values.ndim > 1 or (values.ndim == 1 and values.shape[0] != self.num_worlds):
            raise ValueError(f"values: expected a scalar or ({self.num_worlds},), got {tuple(values.shape)}")
        for part, rows in zip(self.parts, self.slices, strict=True):
            part.set_behaviour(name, values[rows] if values.ndim else values)


def split(cls, num_worlds: int, scene, randomisation: Randomisation | None, seed: int, device: str, capture: bool,
          threads: int) -> SplitWorlds:  # fmt: skip
    """``num_worlds`` worlds of ``cls`` (a :class:`~physics.newton.worlds.NewtonWorlds` class) as ``threads``
    equal contiguous chunks. Equal: a chunk is a model of its own, so its size is fixed when it is built
    (:class:`physics.threads.Balance` cannot move worlds between models), and a woken worker's 25-50 us start lag
    is far below a rollout's milliseconds."""
    from physics.threads import balanced_sizes

    sizes = balanced_sizes(num_worlds, [0.0] * threads, [1.0] * threads)
    firsts = [sum(sizes[:i]) for i in range(threads)]
    return SplitWorlds([cls(n, scene, randomisation, seed, device, capture, part=(first, num_worlds))
                        for n, first in zip(sizes, firsts, strict=True)])  # fmt: skip
