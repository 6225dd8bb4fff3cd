"""What an MPPI iteration costs beyond its rollout, in one run: omni-push MPPI K = 500 and push-pull M3P2I 2 x 250
(and push-pull MPPI K = 500 as its baseline), T = 8, on this machine's CPU.

Every controller closes the loop from its task's start (box A of ``omni-push``; ``middle-corner`` of ``push-pull``
with the task's push and pull modes and costs-to-go), the real world a nominal planar-push simulator stepped with
each input, for ``--steps`` control steps after a warm-up of 10; the controller and the real world are reset at the
start of every round, and the rounds of all rows are interleaved (``--rounds``) so that load from other processes
hits all rows alike. Rows: each controller with the torch stages and with ``fused=True``, with the planning worlds
on 1 and on 2 rollout threads (:meth:`physics.simulator.WarpSimulator.set_threads`).

Per row, medians over all steps of all rounds of:

* ``iteration``: one ``command`` call (the real world's step excluded);
* ``rollout``: the simulator's rollout call inside it (reset excluded): ``planner.rollout`` on the general
  stages, ``planner.rollout_into`` (the same launch into persistent buffers, without the TensorDict) on the fused
  controllers' recorded evaluation (:mod:`aiflow.mppi.recorded_evaluation`);
* ``rollout() alone``: the public ``planner.rollout`` of the same inputs from the same reset state, called on its
  own right after ``command`` (CPU time, one thread): the same denominator for every row;
* the mean iteration over the mean ``rollout() alone`` as well (the medians hide the iterations that draw a
  bank of noise, every 16th with Halton splines; the control rate is set by the mean);
* iteration and rollout in CPU time of the calling thread (``time.thread_time``: robust to other processes; with 2
  threads it misses the worker's share, so only the one-thread rows use it) and in wall-clock time.

Ratios printed: iteration / rollout and iteration / rollout() alone on one thread (CPU), the speed-up of the
iteration and of the rollout from 1 to 2 threads (wall), M3P2I 2 x 250 / push-pull MPPI K = 500 (CPU, one thread).
With ``--pytorch-mppi`` the script also times pytorch_mppi under ``torch.compile`` on the same physics in torch
(:mod:`mppi_vs_pytorch_mppi`, omni-push box A, K = 500, T = 8) against both aiflow paths, command by command on
the same states (CPU time), compile time reported apart. With ``--phases`` a last round (one thread, after the
table's rounds, so it does not slow them) times the stages of every fused row from inside ``command``: the state
check (none on the recorded evaluation: the simulator's reset tests the state), the sampling stage, the
simulator's reset, the rollout, the step and terminal costs, the finiteness test of the rollout and the fused
updates (M3P2I: per mode and the global blend), each as the median CPU time per iteration; "rest" is the iteration
minus their sum (the sums over time, the plan shift, TensorDicts, bookkeeping, Python). The load average
(``os.getloadavg``) at the start and at the end is printed.

Where a fused MPPI or M3P2I runs its iteration as captured Warp CPU graphs (:mod:`aiflow.mppi.captured_iteration`,
``capture``; the planar-push rollout scores its own steps, on two threads in one graph per thread), the rollout
is not timed apart: its ``rollout`` column is the ``rollout() alone`` of the same inputs, and its stages are the
state check, the reset, the captured evaluation (the sampling, rollout, costs, finiteness test and sums together) and
the captured update (the fused updates).

With ``--split`` a last round (one thread) splits every captured row's iteration into the replays of its graphs
(``wp.capture_launch``, timed) and everything around them (the Python and torch of ``command``: the reset, the
checks, the noise bank's cursor and refill, the sums, the bookkeeping), each against the row's ``rollout() alone``.

With ``--general-fused`` every fused controller also runs as a row of its own with stages 1 and 2 on the general
path (its recorded evaluation switched off): the in-run reference of the recorded evaluation, at the same load.

Usage: ``PYTHONPATH=. python benchmarks/mppi_iteration.py [--steps 150] [--rounds 3] [--phases] [--general-fused]
[--split] [--pytorch-mppi]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
import types
from pathlib import Path

import torch
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parent))

from m3p2i_rate import controllers as push_pull_controllers  # noqa: E402

from tasks import _push_pull, omni_push  # noqa: E402
from tasks._push import initial_state, make_controller  # noqa: E402

SAMPLES, HORIZON = 500, 8


class Row:
    """One controller in its closed loop, with its planner's rollout timed from inside ``command``."""

    def __init__(self, name, controller, real, start):
        self.name, self.controller, self.real, self.start = name, controller, real, start
        self.planner = controller.model.simulator
        self.cpu: dict[int, list[float]] = {}
        self.wall: dict[int, list[float]] = {}
        self.rollout_cpu: dict[int, list[float]] = {}
        self.rollout_wall: dict[int, list[float]] = {}
        self.alone_cpu: dict[int, list[float]] = {}
        self._rollout = self.planner.rollout
        self._inside: list[tuple[float, float]] = []
        self._controls: list[torch.Tensor] = []

        def timed(function):
            def call(controls, *buffers):
                wall, cpu = time.perf_counter(), time.thread_time()
                out = function(controls, *buffers)
                self._inside.append((time.thread_time() - cpu, time.perf_counter() - wall))
                self._controls.append(controls)  # a fresh tensor of every call: no copy in the timed call
                return out

            return call

        # the general stages call rollout, the fused controllers' recorded evaluation rollout_into
        self.planner.rollout = timed(self.planner.rollout)
        self._rollout_into = timed(self.planner.rollout_into) if hasattr(self.planner, "rollout_into") else None

    def _tap_rollout_into(self, threads: int) -> bool:
        """Time ``rollout_into`` from inside ``command``, except where the iteration runs as captured graphs (a
        tapped ``rollout_into`` would switch them off); returns whether it taps."""
        if self._rollout_into is None:
            return False
        self.planner.__dict__.pop("rollout_into", None)
        captures = False
        if getattr(self.controller, "capture", 0):
            self.real.reset(self.start)  # a state with every entry, as the loop observes it
            state = self.real.state
            if hasattr(self.controller, "_stack_state"):  # M3P2I: the observed state of every mode
                state = self.controller._stack_state(state)
            recorded = self.controller.recorded_evaluation(state)
            captures = recorded is not None and self.controller._captured_iteration(recorded) is not None
        if not captures:
            self.planner.rollout_into = self._rollout_into
        return not captures

    def round(self, threads: int, steps: int) -> None:
        """One closed loop of ``steps`` timed steps (after 10 untimed) with ``threads`` rollout threads."""
        if self.planner.threads != threads:
            self.planner.set_threads(threads)
        self.controller.reset()
        self.real.reset(self.start)
        for key in (self.cpu, self.wall, self.rollout_cpu, self.rollout_wall, self.alone_cpu):
            key.setdefault(threads, [])
        self._tap_rollout_into(threads)
        for step in range(steps + 10):
            state = self.real.state
            self._inside.clear()
            self._controls.clear()
            wall, cpu = time.perf_counter(), time.thread_time()
            action = self.controller.command(state)
            cpu, wall = time.thread_time() - cpu, time.perf_counter() - wall
            captured = not self._inside  # the captured graphs ran the rollout: its inputs are the recorded buffer
            if captured:
                recorded = self.controller._captured.recorded
                self._controls.append(recorded.controls.view(-1, *recorded.controls.shape[2:]).clone())
            # the public rollout of the same inputs on its own, from the same reset state (the same for every row)
            alone, alone_wall = time.thread_time(), time.perf_counter()
            self._rollout(self._controls[0])
            alone, alone_wall = time.thread_time() - alone, time.perf_counter() - alone_wall
            self.real.step(action)
            if step >= 10:
                self.cpu[threads].append(cpu)
                self.wall[threads].append(wall)
                # inside the graphs the rollout is not timed apart: its time on its own stands in for it
                self.rollout_cpu[threads].append(alone if captured else self._inside[0][0])
                self.rollout_wall[threads].append(alone_wall if captured else self._inside[0][1])
                self.alone_cpu[threads].append(alone)


def _cpu_timed(owner, name: str, times: list[float]) -> None:
    """Replace ``owner.name`` by a wrapper that appends the CPU time of each call to ``times``."""
    function = getattr(owner, name)

    def timed(*args, **kwargs):
        began = time.thread_time()
        out = function(*args, **kwargs)
        times.append(time.thread_time() - began)
        return out

    setattr(owner, name, timed)


PHASES = (
    "state check",
    "sample",
    "reset",
    "rollout",
    "step costs",
    "terminal costs",
    "finiteness",
    "fused update",
    "captured evaluation",
    "captured update",
)


def phases_table(rows: list[Row], steps: int) -> None:
    """Median CPU ms per iteration of each stage of the fused rows (one thread), from a round of their own."""
    import aiflow.mppi.m3p2i as m3p2i_module
    import aiflow.mppi.models as models_module
    import aiflow.mppi.mppi as mppi_module
    import aiflow.mppi.stages as stages_module

    try:
        from aiflow.mppi.recorded_evaluation import RecordedEvaluation
    except ImportError:  # the code before the recorded evaluation (a before / after comparison)
        RecordedEvaluation = None

    print(f"\nstages of the fused iteration, one thread, {steps} steps, median CPU ms per iteration")
    print("| controller | " + " | ".join(PHASES) + " | rest | iteration |")
    print("|---|" + "---|" * (len(PHASES) + 2))
    for row in rows:
        if not row.name.endswith("fused"):
            continue
        times: dict[str, list[float]] = {name: [] for name in PHASES}
        controller, planner, cost = row.controller, row.planner, row.controller.model.cost
        # (owner, attribute, phase): the general stages' calls and the recorded evaluation's alike
        timed = [(controller, "_check_state", "state check"), (stages_module, "sample_controls", "sample"),
                 (planner, "reset", "reset"), (planner, "rollout", "rollout"), (planner, "rollout_into", "rollout"),
                 (cost, "forward", "step costs"), (cost, "terminal", "terminal costs"),
                 (models_module, "non_finite_worlds", "finiteness"),
                 (RecordedEvaluation, "non_finite_worlds", "finiteness"), (mppi_module, "fused_update", "fused update"),
                 (m3p2i_module, "fused_update", "fused update")]  # fmt: skip
        try:  # the bound fused updates (their class's call) and the recorded evaluation's bound cost
            from aiflow.mppi.weighting import BoundFusedUpdate

            timed.append((BoundFusedUpdate, "__call__", "fused update"))
        except ImportError:  # the code before the bound launches (a before / after comparison)
            pass
        if planner.threads != 1:
            planner.set_threads(1)
        if row._tap_rollout_into(1) is False and row._rollout_into is not None:  # the captured graphs run
            from aiflow.mppi.captured_iteration import CapturedIteration

            # the sampling, rollout, costs, finiteness and sums run inside CapturedIteration.evaluate, the fused
            # updates (M3P2I: per mode and the global blend) inside CapturedIteration.update
            timed = [(controller, "_check_state", "state check"), (planner, "reset", "reset"),
                     (CapturedIteration, "evaluate", "captured evaluation"),
                     (CapturedIteration, "update", "captured update")]  # fmt: skip
        recorded = list(getattr(controller, "_recorded", {}).values())
        bound_costs = [(r, r._bound) for r in recorded if getattr(r, "_bound", None) is not None]
        for r, _ in bound_costs:  # a NamedTuple of two callables: timed through a holder object
            holder = types.SimpleNamespace(step_costs=r._bound.step_costs, terminal=r._bound.terminal)
            timed += [(holder, "step_costs", "step costs"), (holder, "terminal", "terminal costs")]
            r._bound = holder
        timed = [entry for entry in timed if entry[0] is not None and hasattr(entry[0], entry[1])]
        originals, names = [entry[:2] for entry in timed], [entry[2] for entry in timed]
        saved = [(owner, name, getattr(owner, name)) for owner, name in originals]
        for (owner, attribute), phase in zip(originals, names, strict=True):
            _cpu_timed(owner, attribute, times[phase])
        counts = {name: 0 for name in PHASES}
        iterations = []
        row.controller.reset()
        row.real.reset(row.start)
        if planner.threads != 1:
            planner.set_threads(1)
        for step in range(steps + 10):
            before = {name: len(values) for name, values in times.items()}
            state = row.real.state
            began = time.thread_time()
            action = controller.command(state)
            iterations.append(time.thread_time() - began)
            row.real.step(action)
            if step < 10:  # warm-up: drop this step's samples
                for name, values in times.items():
                    del values[before[name] :]
            else:
                for name, values in times.items():
                    counts[name] = max(counts[name], len(values) - before[name])
        for owner, attribute, function in saved:
            setattr(owner, attribute, function)
        for r, bound in bound_costs:
            r._bound = bound
        # a stage called n times per iteration counts n times its median call
        per_iteration = {name: counts[name] * median_ms(values) if values else 0.0 for name, values in times.items()}
        iteration = median_ms(iterations[10:])
        rest = iteration - sum(per_iteration.values())
        cells = " | ".join(f"{per_iteration[name]:.3f}" for name in PHASES)
        print(f"| {row.name} | {cells} | {rest:.3f} | {iteration:.3f} |")


def omni_push_row(fused: bool) -> Row:
    config = omni_push.Config(trials=1, num_samples=SAMPLES, horizon=HORIZON)
    case = omni_push.cases()["box_A"]
    planner, real = omni_push.simulators(case, 1, config)
    controller = make_controller(
        case, planner, 1, SAMPLES, HORIZON, config.noise_sigma,
        (config.eta_min_fraction, config.eta_max_fraction), 0, "cpu", fused=fused,
    )  # fmt: skip
    controller.record = False
    start = initial_state(case, 1, 0.0, torch.Generator())[0]
    return Row(f"omni-push MPPI K={SAMPLES}" + (" fused" if fused else ""), controller, real, start)


def push_pull_rows(fused: bool) -> list[Row]:
    configuration = _push_pull.CONFIGURATIONS["middle-corner"]
    start = _push_pull.start_states(configuration, 1, torch.Generator().manual_seed(0))[0]
    built = push_pull_controllers(configuration.goal, 0.04, fused)
    suffix = " fused" if fused else ""
    rows = []
    for name in ("MPPI K=500", "M3P2I 2x250 (push, pull)"):
        real = _push_pull.simulators(1, 1, 1, 0.04, 0)[1]
        rows.append(Row(f"push-pull {name}{suffix}", built[name], real, start))
    return rows


#: builders of the fused, captured rows by name (the controllers that the side-by-side scripts time call by call)
FUSED_ROWS = {
    "omni-push MPPI K=500": lambda: omni_push_row(True),
    "push-pull MPPI K=500": lambda: next(row for row in push_pull_rows(True) if "MPPI K=500" in row.name),
    "push-pull M3P2I 2x250": lambda: next(row for row in push_pull_rows(True) if "M3P2I" in row.name),
}


def side_by_side_arguments(description: str) -> argparse.Namespace:
    """``--steps`` and ``--rounds`` of a script that times copies of a controller call by call, one torch thread;
    prints the engine versions and the load average."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, warp {wp.config.version}, load average at start {os.getloadavg()}")
    return args


def general_stages(row: Row) -> Row:
    """``row`` with its controller's stages 1 and 2 on the general path (its recorded evaluation switched off)."""
    row.controller.recorded_evaluation = lambda state: None
    row.name += " (general stages 1-2)"
    return row


def median_ms(values: list[float]) -> float:
    return 1e3 * statistics.median(values)


def pytorch_mppi_table(iterations: int) -> None:
    """pytorch_mppi + torch.compile on the torch planar push against aiflow's two paths (omni-push box A)."""
    from mppi_vs_pytorch_mppi import TorchController, build, paired_iterations

    case = omni_push.cases()["box_A"]
    config = omni_push.Config(trials=1, num_samples=SAMPLES)
    limits = torch.tensor([config.max_speed, config.max_speed, 1.0])
    start = initial_state(case, 1, 0.0, torch.Generator().manual_seed(0))
    aiflow, planner, real, dynamics, cost = build(SAMPLES, config, case, 0)
    fused, *_ = build(SAMPLES, config, case, 0)
    fused.fused = True
    torch.manual_seed(0)
    compiled = TorchController(dynamics, cost, SAMPLES, config.horizon, config.noise_sigma, 0.05, limits, True)
    began = time.perf_counter()
    compiled.command(start[0])
    compile_s = time.perf_counter() - began
    controllers = {"aiflow torch stages": aiflow, "aiflow fused": fused, "pytorch_mppi + torch.compile": compiled}
    with torch.no_grad():
        times = paired_iterations(controllers, real, start[0], iterations)
    print(f"\nomni-push box A, K={SAMPLES}, T={config.horizon}, one thread, {iterations} commands on the same states, "
          f"CPU ms per command (median); pytorch_mppi compile {compile_s:.0f} s (lambda_ 0.05)")  # fmt: skip
    print("| controller | CPU ms | pytorch_mppi + compile / this (median of the per-command ratios) |")
    print("|---|---|---|")
    for name, samples in times.items():
        ratios = [t / a for t, a in zip(times["pytorch_mppi + torch.compile"]["cpu"], samples["cpu"], strict=True)]
        print(f"| {name} | {statistics.median(samples['cpu']):.3f} | {statistics.median(ratios):.2f}x |")


def split_table(rows: list[Row], steps: int) -> None:
    """The captured rows' iteration split into the captured graphs' replays and everything around them (Python and
    torch), against ``rollout() alone``, one thread, in a round of their own (CPU time, medians)."""
    import aiflow.mppi.captured_iteration as captured_module

    replays: list[float] = []
    replay = wp.capture_launch

    def timed(graph, *args, **kwargs):
        began = time.thread_time()
        replay(graph, *args, **kwargs)
        replays.append(time.thread_time() - began)

    print(f"\ncaptured iteration: graphs and what runs around them, one thread, {steps} steps, median CPU ms")
    print("| controller | iteration | graphs | around the graphs (Python, torch) | rollout() alone | iteration / alone "
          "| graphs / alone |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    captured_module.wp.capture_launch = timed  # the module's wp is warp itself: every replay is timed
    try:
        for row in rows:
            if not getattr(row.controller, "capture", 0) or not row.name.endswith("fused"):
                continue
            if row.planner.threads != 1:
                row.planner.set_threads(1)
            row.controller.reset()
            row.real.reset(row.start)
            total, graphs, alone = [], [], []
            for step in range(steps + 10):
                replays.clear()
                began = time.thread_time()
                action = row.controller.command(row.real.state)
                elapsed = time.thread_time() - began
                spent = sum(replays)
                recorded = row.controller._captured.recorded
                controls = recorded.controls.view(-1, *recorded.controls.shape[2:]).clone()
                began = time.thread_time()
                row._rollout(controls)
                alone_s = time.thread_time() - began
                row.real.step(action)
                if step >= 10 and spent > 0:
                    total.append(elapsed)
                    graphs.append(spent)
                    alone.append(alone_s)
            if not total:
                continue
            around = [t - g for t, g in zip(total, graphs, strict=True)]
            iteration, graph, rest, base = (median_ms(v) for v in (total, graphs, around, alone))
            print(f"| {row.name} | {iteration:.3f} | {graph:.3f} | {rest:.3f} | {base:.3f} | {iteration / base:.2f}x | "
                  f"{graph / base:.2f}x |")  # fmt: skip
    finally:
        captured_module.wp.capture_launch = replay


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--pytorch-mppi", action="store_true", help="also pytorch_mppi + torch.compile")
    parser.add_argument("--phases", action="store_true", help="also the stages of the fused rows (one thread)")
    parser.add_argument("--general-fused", action="store_true",
                        help="also every fused controller with stages 1 and 2 on the general path")  # fmt: skip
    parser.add_argument("--split", action="store_true",
                        help="also the captured rows split into graph replays and the rest (one thread)")  # fmt: skip
    parser.add_argument("--iterations", type=int, default=40, help="commands of the pytorch_mppi comparison")
    args = parser.parse_args()
    torch.set_num_threads(1)
    load_start = os.getloadavg()
    print(f"torch {torch.__version__}, warp {__import__('warp').config.version}, load average at start "
          f"{load_start[0]:.2f} / {load_start[1]:.2f} / {load_start[2]:.2f} (1 / 5 / 15 min)")  # fmt: skip
    rows = [omni_push_row(False), omni_push_row(True), *push_pull_rows(False), *push_pull_rows(True)]
    if args.general_fused:
        rows += [general_stages(row) for row in (omni_push_row(True), *push_pull_rows(True))]
    for _ in range(args.rounds):
        for threads in (1, 2):
            for row in rows:
                row.round(threads, args.steps)
    print(f"\n{args.rounds} rounds x {args.steps} steps per row and thread count, T={HORIZON}; medians in ms")
    print("| controller | iteration CPU (1 thread) | rollout CPU (1 thread) | iteration / rollout | rollout() alone "
          "CPU | iteration / rollout() alone | mean iteration / mean rollout() alone | iteration wall 1 / 2 threads | "
          "speed-up | rollout wall 1 / 2 threads | rollout speed-up |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    cpu = {}
    for row in rows:
        iteration, rollout = median_ms(row.cpu[1]), median_ms(row.rollout_cpu[1])
        alone = median_ms(row.alone_cpu[1])
        cpu[row.name] = iteration
        walls = [median_ms(row.wall[n]) for n in (1, 2)]
        rollout_walls = [median_ms(row.rollout_wall[n]) for n in (1, 2)]
        means = statistics.mean(row.cpu[1]) / statistics.mean(row.alone_cpu[1])
        print(f"| {row.name} | {iteration:.3f} | {rollout:.3f} | {iteration / rollout:.2f}x | {alone:.3f} | "
              f"{iteration / alone:.2f}x | {means:.2f}x | {walls[0]:.3f} / {walls[1]:.3f} | "
              f"{walls[0] / walls[1]:.2f}x | "
              f"{rollout_walls[0]:.3f} / {rollout_walls[1]:.3f} | "
              f"{rollout_walls[0] / rollout_walls[1]:.2f}x |")  # fmt: skip
    for suffix in ("", " fused"):
        ratio = cpu[f"push-pull M3P2I 2x250 (push, pull){suffix}"] / cpu[f"push-pull MPPI K=500{suffix}"]
        print(f"M3P2I 2x250 / MPPI K=500 (push-pull, CPU, one thread){suffix}: {ratio:.3f}")
    if args.phases:
        phases_table(rows, args.steps)
    if args.split:
        split_table(rows, args.steps)
    if args.pytorch_mppi:
        pytorch_mppi_table(args.iterations)
    load_end = os.getloadavg()
    print(f"\nload average at the end {load_end[0]:.2f} / {load_end[1]:.2f} / {load_end[2]:.2f} (1 / 5 / 15 min)")


if __name__ == "__main__":
    main()
