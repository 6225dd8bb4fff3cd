"""aiflow + Warp against pytorch_mppi + the same contact physics in torch, on omni-push box A, in one run.

What a user who wants physics in the loop would write instead of aiflow: the planar-push equations of
:mod:`physics.planar_push` (contacts with friction, obstacles, 4 sub-steps per control step, the same K
randomised worlds) as batched torch dynamics (:mod:`planar_push_torch`), driven by pytorch_mppi with the same
push cost written on its state vector. For K in {500, 5000}, T = 8:

* **ms per control iteration**: both controllers command from the same states (those of an aiflow closed loop
  on the nominal real world), call by call interleaved, after warm-up; medians, the 25-75 % spread, and the
  speed-up as the median of the per-pair ratios; in CPU time of the one thread that does the work (robust to
  other processes on a shared machine) and in wall-clock time. ``pytorch_mppi + compile`` is the same controller after
  ``MPPI.compile()`` (``torch.compile`` of the dynamics and the cost; compile time reported apart).
* **model only**: one Warp rollout of K x T against the torch dynamics looped over T (the eager code).
* **closed loop**: ``--episodes`` episodes of box A with each controller (fresh controller per episode, seed =
  episode), the real world the nominal ``PlanarPush``, the task's time limit and success test
  (:func:`tasks._push.run_episodes`); the compiled controller computes the same maths and is not re-run.

Settings shared where the libraries allow: K, T, the input bounds, the cost and its weights, the noise scale
(aiflow: Halton splines with 4 knots and per-knot std ``noise_sigma``; pytorch_mppi: white Gaussian noise per
step with covariance ``diag(noise_sigma^2)``). aiflow adapts its temperature each iteration (eta in
[0.05 K, 0.10 K]); pytorch_mppi's ``lambda_`` is fixed: its closed loop runs for each of ``--lambdas`` (default
the median temperature aiflow's adaptation chose in its episodes at that K, and 0.05, the best of 0.05 / 0.48 /
5 in a two-episode try at K = 500); the timed pytorch_mppi uses the first. pytorch_mppi adds its perturbation
cost ``lambda u^T Sigma^-1 eps``, aiflow (``use_control_cost=False``) does not. Everything on one CPU thread
(``torch.set_num_threads(1)``; Warp CPU kernels are single-threaded).

Usage: ``PYTHONPATH=. python benchmarks/mppi_vs_pytorch_mppi.py [--quick] [--samples 500,5000] [--episodes N]
[--lambdas aiflow,0.05] [--no-compile] [--fused] [--json FILE]``; ``--fused`` times aiflow's no-gradient fast
path (``MPPI(fused=True)``: the captured iteration) instead of its torch stages.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch
from planar_push_torch import TorchPlanarPush, push_cost_on_vector, to_state_vector

from tasks import omni_push
from tasks._push import initial_state, make_controller, run_episodes


def spread(values) -> tuple[float, float, float]:
    """(median, 25th, 75th percentile)."""
    values = np.asarray(values, dtype=float)
    return float(np.median(values)), float(np.percentile(values, 25)), float(np.percentile(values, 75))


class TorchController:
    """pytorch_mppi over the torch planar push, with the ``command(state TensorDict)`` of aiflow's MPPI (so
    :func:`tasks._push.run_episodes` drives it): the command is clipped to the bounds (pytorch_mppi returns
    its unclipped nominal input)."""

    def __init__(self, dynamics, cost, samples, horizon, noise_sigma, lambda_, limits, compile_model=False):
        import pytorch_mppi

        self.limits = limits
        self.mppi = pytorch_mppi.MPPI(
            dynamics,
            cost,
            nx=14,
            noise_sigma=torch.diag(torch.tensor(noise_sigma) ** 2),
            num_samples=samples,
            horizon=horizon,
            lambda_=lambda_,
            u_min=-limits,
            u_max=limits,
            U_init=torch.zeros(horizon, 3),
        )
        if compile_model:
            self.mppi.compile(dynamic=False)
        self.history: list = []

    def command(self, state) -> torch.Tensor:
        action = self.mppi.command(to_state_vector(state))
        return torch.maximum(torch.minimum(action, self.limits), -self.limits)


def build(samples: int, config, case, seed: int, fused: bool = False):
    """aiflow's controller (``fused``: its no-gradient fast path, ``MPPI(fused=True)``) and planner, and the scene's
    torch dynamics and cost."""
    planner, real = omni_push.simulators(case, 1, config)
    aiflow = make_controller(
        case, planner, 1, samples, config.horizon, tuple(config.noise_sigma),
        (config.eta_min_fraction, config.eta_max_fraction), seed, "cpu", max_speed=config.max_speed, fused=fused,
    )  # fmt: skip
    dynamics = TorchPlanarPush.from_simulator(planner)
    cost = push_cost_on_vector(case.goal[:2], case.goal[2], case.weights, case.symmetry, case.contact_groups)
    return aiflow, planner, real, dynamics, cost


def episodes(make, case, real, starts, max_time_s: float) -> dict:
    """Run each start as its own episode with a fresh controller ``make(episode)``."""
    rows = {"success": [], "time_s": [], "final_pos_error": [], "beta": [], "wall_s": []}
    for i in range(starts.batch_size[0]):
        controller = make(i)
        began = time.perf_counter()
        result = run_episodes(case, controller, real, starts[i : i + 1], max_time_s)
        rows["wall_s"].append(time.perf_counter() - began)
        rows["success"].append(bool(result["success"][0]))
        rows["time_s"].append(float(result["time_s"][0]))
        rows["final_pos_error"].append(float(result["final_pos_error"][0]))
        rows["beta"].extend(result["beta"].tolist())
    return rows


def paired_iterations(controllers: dict, real, start, iterations: int, warmup: int = 3) -> dict[str, dict]:
    """Wall-clock and CPU ms (``time.thread_time``: this thread only, which does all the work of both
    controllers, and not the time other processes hold the core) per ``command`` of each controller on the same
    states, the first controller driving the real world; the calling order rotates every step so load from other
    processes hits all alike."""
    real.reset(start)
    names = list(controllers)
    samples = {name: {"wall": [], "cpu": []} for name in names}
    for step in range(warmup + iterations):
        state = real.state
        order = names[step % len(names) :] + names[: step % len(names)]
        actions = {}
        for name in order:
            wall, cpu = time.perf_counter(), time.thread_time()
            actions[name] = controllers[name].command(state)
            if step >= warmup:
                samples[name]["cpu"].append(1e3 * (time.thread_time() - cpu))
                samples[name]["wall"].append(1e3 * (time.perf_counter() - wall))
        real.step(actions[names[0]])
    return samples


def model_only(planner, dynamics, start, horizon: int, iterations: int) -> dict[str, list[float]]:
    """CPU ms of one K x T rollout: the Warp kernel against the torch dynamics looped over T, interleaved."""
    samples = planner.num_worlds
    planner.reset(start)
    x = to_state_vector(start).expand(samples, -1)
    controls = 0.3 * torch.randn(samples, horizon, 3, generator=torch.Generator().manual_seed(0))

    def torch_rollout():
        y = x
        for t in range(horizon):
            y = dynamics(y, controls[:, t])

    out: dict[str, list[float]] = {"warp": [], "torch": []}
    for i in range(iterations + 2):
        for name, call in (("warp", lambda: planner.rollout(controls)), ("torch", torch_rollout)):
            began = time.thread_time()
            call()
            if i >= 2:
                out[name].append(1e3 * (time.thread_time() - began))
    return out


def fmt(triple, digits=2) -> str:
    median, low, high = triple
    return f"{median:.{digits}f} [{low:.{digits}f}-{high:.{digits}f}]"


def success_cell(rows) -> str:
    successes = [t for s, t in zip(rows["success"], rows["time_s"], strict=True) if s]
    mean_time = f", {statistics.mean(successes):.1f} s" if successes else ""
    return f"{len(successes)}/{len(rows['success'])}{mean_time}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="K = 500 only, 10 iterations, 1 episode of 10 s")
    parser.add_argument("--samples", type=str, default="500,5000")
    parser.add_argument("--iterations", type=int, default=40)
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--max-time", type=float, default=None, help="episode time limit (default: the task's)")
    parser.add_argument(
        "--lambdas",
        type=str,
        default="aiflow,0.05",
        help="pytorch_mppi temperatures for the closed loop ('aiflow': aiflow's median adapted one)",
    )
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile row")
    parser.add_argument("--fused", action="store_true", help="aiflow's no-gradient fast path (MPPI(fused=True))")
    parser.add_argument("--json", type=str, default=None)
    args = parser.parse_args()
    if args.quick:
        args.samples, args.iterations, args.episodes, args.max_time = "500", 10, 1, args.max_time or 10.0
    torch.set_num_threads(1)
    case = omni_push.cases()["box_A"]
    rows = []
    for samples in (int(k) for k in args.samples.split(",")):
        config = omni_push.Config(trials=1, num_samples=samples)
        max_time = args.max_time or config.max_time_s
        limits = torch.tensor([config.max_speed, config.max_speed, 1.0])
        starts = initial_state(case, args.episodes, config.jitter, torch.Generator().manual_seed(0))
        aiflow, planner, real, dynamics, cost = build(samples, config, case, 0, args.fused)

        def make_aiflow(i, planner=planner, config=config, samples=samples):
            return make_controller(
                case, planner, 1, samples, config.horizon, tuple(config.noise_sigma),
                (config.eta_min_fraction, config.eta_max_fraction), i, "cpu", max_speed=config.max_speed,
                fused=args.fused,
            )  # fmt: skip

        ours = episodes(make_aiflow, case, real, starts, max_time)
        adapted = statistics.median(ours["beta"])
        lambdas = [adapted if v == "aiflow" else float(v) for v in args.lambdas.split(",")]

        def make_torch(i, lambda_, dynamics=dynamics, cost=cost, samples=samples, config=config, limits=limits, **kw):
            torch.manual_seed(i)
            return TorchController(dynamics, cost, samples, config.horizon, config.noise_sigma, lambda_, limits, **kw)

        theirs = {lam: episodes(lambda i, lam=lam: make_torch(i, lam), case, real, starts, max_time) for lam in lambdas}
        controllers = {"aiflow": aiflow, "pytorch_mppi": make_torch(0, lambdas[0])}
        compile_s = None
        if not args.no_compile:
            compiled = make_torch(0, lambdas[0], compile_model=True)
            began = time.perf_counter()
            compiled.command(starts[0])
            compile_s = time.perf_counter() - began
            controllers["pytorch_mppi + compile"] = compiled
        with torch.no_grad():
            times = paired_iterations(controllers, real, starts[0], args.iterations)
            model = model_only(planner, dynamics, starts[0], config.horizon, max(5, args.iterations // 4))
        ratios = {
            clock: {
                name: [t / a for t, a in zip(times[name][clock], times["aiflow"][clock], strict=True)] for name in times
            }
            for clock in ("cpu", "wall")
        }
        rows.append(
            {
                "K": samples,
                "T": config.horizon,
                "aiflow_median_beta": adapted,
                "ms": {clock: {name: spread(times[name][clock]) for name in times} for clock in ("cpu", "wall")},
                "speedup": {clock: {name: spread(v) for name, v in ratios[clock].items()} for clock in ratios},
                "model_ms": {name: spread(values) for name, values in model.items()},
                "compile_s": compile_s,
                "episodes": {"aiflow": ours, **{f"pytorch_mppi lambda_={lam:.3g}": got for lam, got in theirs.items()}},
                "max_time_s": max_time,
            }
        )
        print_tables(rows[-1:])  # each K as soon as it is measured
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(rows, handle, indent=2)


def print_tables(rows) -> None:
    for clock, title in (("cpu", "CPU ms (this thread)"), ("wall", "wall-clock ms")):
        print(f"\n{title} per control iteration, median [25-75 %], same states, interleaved, one CPU thread")
        print("| K | T | aiflow + Warp | pytorch_mppi + torch physics | speed-up | pytorch_mppi + compile | speed-up |")
        print("|---|---|---|---|---|---|---|")
        for r in rows:
            ms, speedup = r["ms"][clock], r["speedup"][clock]
            cells = [str(r["K"]), str(r["T"]), fmt(ms["aiflow"]), fmt(ms["pytorch_mppi"], 1),
                     fmt(speedup["pytorch_mppi"], 1) + "x"]  # fmt: skip
            if "pytorch_mppi + compile" in ms:
                cells += [fmt(ms["pytorch_mppi + compile"], 1), fmt(speedup["pytorch_mppi + compile"], 1) + "x"]
            else:
                cells += ["-", "-"]
            print("| " + " | ".join(cells) + " |")
    print("\nmodel only: CPU ms per K x T rollout, median [25-75 %]")
    print("| K | Warp rollout | torch rollout (eager) | ratio | torch.compile time s |")
    print("|---|---|---|---|---|")
    for r in rows:
        warp, torch_ms = r["model_ms"]["warp"], r["model_ms"]["torch"]
        compile_s = f"{r['compile_s']:.0f}" if r["compile_s"] is not None else "-"
        print(f"| {r['K']} | {fmt(warp)} | {fmt(torch_ms, 1)} | {torch_ms[0] / warp[0]:.0f}x | {compile_s} |")
    print("\nclosed loop, omni-push box A: successes / episodes, mean time to success (aiflow: adapted temperature)")
    print("| K | controller | success | time limit s | episode wall time s (mean) |")
    print("|---|---|---|---|---|")
    for r in rows:
        for name, episode_rows in r["episodes"].items():
            if name == "aiflow":
                name = f"aiflow (median beta {r['aiflow_median_beta']:.3g})"
            wall = statistics.mean(episode_rows["wall_s"])
            cells = f"{r['K']} | {name} | {success_cell(episode_rows)} | {r['max_time_s']:.0f} | {wall:.1f}"
            print(f"| {cells} |", flush=True)


if __name__ == "__main__":
    main()
