"""Control rate of the push-pull closed loop: M3P2I with N = 2 modes x K = 250 samples against plain MPPI with
K = 500 on the same scene, T = 8, one CPU thread, in one run.

Three controllers, each closing the loop from the same ``middle-corner`` start for a number of control steps
(after a warm-up; the real world is a nominal planar-push simulator stepped with each input):

* ``MPPI K=500``: plain :class:`aiflow.mppi.MPPI` with the push cost;
* ``M3P2I 2x250 (push, push)``: two identical push modes, so the difference to plain MPPI is the multi-modal
  bookkeeping alone (stacked costs, per-mode temperatures, the global temperature, blend and shares);
* ``M3P2I 2x250 (push, pull)``: the task's modes (pull adds its actuation term and suction in its worlds).

Every cost is the task's default, with its terminal cost-to-go per skill.

With ``--fused`` each of the three also runs with stages 3 and 4 (per-mode and global temperature search,
weights, plan update) as one Warp launch each (``fused=True``, :mod:`aiflow.mppi.weighting`); the ratios of the
fused rows are to the fused plain MPPI.

The rounds of all controllers are interleaved (``--rounds`` rounds of ``--steps`` steps each) so that a noisy, shared
machine slows all of them alike; the report gives the median iteration time of ``command`` (the real world's
step is not counted) in wall-clock time and in process CPU time (``time.process_time``: on a machine shared with
other jobs the wall clock also counts time the thread waited for a core), the rates, and the ratios to plain
MPPI.

Usage: ``python benchmarks/m3p2i_rate.py [--steps 200] [--rounds 3] [--fused]``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from aiflow.mppi import MPPI
from aiflow.mppi.costs.push_pull import PULL_WEIGHTS, PUSH_WEIGHTS, PushPullCost
from aiflow.mppi.m3p2i import M3P2I, Mode
from tasks import _push_pull, push_pull

TOTAL, HORIZON = 500, 8


def controllers(goal, dt, fused: bool = False):
    limits = torch.tensor([0.5, 0.5, 1.0])
    common = dict(control_dim=3, horizon=HORIZON, noise_sigma=torch.tensor([0.4, 0.4, 0.8]), sampler="halton",
                  num_knots=4, adaptation="bisection", u_min=-limits, u_max=limits, seed=0, record=False,
                  fused=fused)  # fmt: skip
    to_go = _push_pull.configured_cost_to_go(push_pull.Config())  # the task's terminal cost-to-go per skill
    planner, _ = _push_pull.simulators(1, 1, TOTAL, dt, 0)
    plain = MPPI(planner, PushPullCost(goal, PUSH_WEIGHTS, dt, cost_to_go=to_go["push"]), num_samples=TOTAL,
                 eta_bounds=(0.05 * TOTAL, 0.1 * TOTAL), **common)  # fmt: skip
    half = TOTAL // 2
    out = {"MPPI K=500": plain}
    for label, weights in (("push, push", (PUSH_WEIGHTS, PUSH_WEIGHTS)), ("push, pull", (PUSH_WEIGHTS, PULL_WEIGHTS))):
        planner, _ = _push_pull.simulators(1, 2, half, dt, 0)
        second = "pull" if weights[1] is PULL_WEIGHTS else "push"
        modes = [Mode("push", PushPullCost(goal, weights[0], dt, cost_to_go=to_go["push"])),
                 Mode(second if second == "pull" else "push2",
                      PushPullCost(goal, weights[1], dt, cost_to_go=to_go[second]),
                      behaviours={"suction": 1.0} if second == "pull" else {})]  # fmt: skip
        out[f"M3P2I 2x{half} ({label})"] = M3P2I(planner, modes, num_samples=half,
                                                 eta_bounds=(0.05 * half, 0.1 * half), **common)  # fmt: skip
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--fused", action="store_true", help="also every controller with fused=True")
    args = parser.parse_args()
    torch.set_num_threads(1)
    configuration = _push_pull.CONFIGURATIONS["middle-corner"]
    dt = 0.04
    ctrls = controllers(configuration.goal, dt)
    if args.fused:
        ctrls.update({f"{name} fused": ctrl for name, ctrl in controllers(configuration.goal, dt, True).items()})
    start = _push_pull.start_states(configuration, 1, torch.Generator().manual_seed(0))[0]
    reals = {name: _push_pull.simulators(1, 1, 1, dt, 0)[1] for name in ctrls}
    times: dict[str, list[float]] = {name: [] for name in ctrls}
    cpu: dict[str, list[float]] = {name: [] for name in ctrls}
    for _ in range(args.rounds):
        for name, ctrl in ctrls.items():
            real = reals[name]
            real.reset(start)
            ctrl.reset()
            for step in range(args.steps + 10):
                state = real.state
                began, began_cpu = time.perf_counter(), time.process_time()
                action = ctrl.command(state)
                elapsed, elapsed_cpu = time.perf_counter() - began, time.process_time() - began_cpu
                real.step(action)
                if step >= 10:
                    times[name].append(elapsed)
                    cpu[name].append(elapsed_cpu)
    print(f"push-pull middle-corner, T={HORIZON}, one CPU thread, {args.rounds} x {args.steps} control steps")
    for label, table in (("wall clock", times), ("CPU time", cpu)):
        print(f"median iteration, {label}:")
        for name, values in table.items():
            baseline = statistics.median(table["MPPI K=500 fused" if name.endswith("fused") else "MPPI K=500"])
            median = statistics.median(values)
            print(f"{name:>32}: {1e3 * median:.3f} ms -> {1 / median:5.0f} Hz   ratio to MPPI {median / baseline:.3f}")


if __name__ == "__main__":
    main()
