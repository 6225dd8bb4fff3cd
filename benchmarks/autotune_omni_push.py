"""Auto-tuning demo on ``omni-push`` (box, pose A): from a deliberately poor weight set, tune with CMA-ES
(batched candidates) and with the gradient tuner, and report success rate and time before and after, and the
wall time of each tuner.

Usage: ``python benchmarks/autotune_omni_push.py [--generations 5] [--population 8] [--storage sqlite:///s.db]``.
With ``--storage`` and ``--study`` several processes (machines) can share one CMA-ES sweep.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from aiflow.learn.autotune import GradientTuner, Parameter, tune_cmaes
from aiflow.mppi import wrap_angle
from tasks import omni_push
from tasks._push import initial_state, make_controller, pose_errors, summarise

# Robot-object distance dominates, the goal and alignment terms are almost off: the robot hugs the box.
POOR = {
    "w_t": 2.0,
    "w_Op": 0.3,
    "w_Or": 3.0,
    "w_a": 0.05,
    "w_c": 10.0,
    "noise_scale": 1.0,
    "eta_fraction": 0.05,
}
BOUNDS = {
    "w_t": (0.01, 10.0),
    "w_Op": (0.05, 20.0),
    "w_Or": (0.05, 10.0),
    "w_a": (0.01, 5.0),
    "w_c": (0.1, 100.0),
    "noise_scale": (0.3, 2.0),
    "eta_fraction": (0.01, 0.3),
}


def evaluate(params: dict, episodes: int, num_samples: int, max_time_s: float, seed: int) -> dict:
    """Success rate, mean time etc. of ``params`` over ``episodes`` episodes (one batch)."""
    theta = torch.tensor([[params[name] for name in omni_push.TUNED]], dtype=torch.float64)
    result = omni_push.run_with_parameters(theta, episodes, "box_A", num_samples, max_time_s, seed)
    return summarise(result, omni_push.cases()["box_A"])


def gradient_tune(params: dict, episodes: int, num_samples: int, max_time_s: float, learning_rate: float) -> dict:
    """Gradient tuner along ``episodes`` closed-loop episodes: every control step takes one Adam step on the push
    log-weights through the MPPI softmax and the taped rollout of the plan. Returns the tuned parameters."""
    from physics.planar_push import DEFAULT_RANDOMISATION, PlanarPush

    config = omni_push.Config(trials=1, num_samples=num_samples)
    case = omni_push.cases(box_weights={k: params[k] for k in ("w_t", "w_Op", "w_Or", "w_a", "w_c")})["box_A"]
    scene = dict(object_shape="box", circles=case.circles, object_size=case.object_size, dt=config.dt)
    planner = PlanarPush(num_samples, randomisation=DEFAULT_RANDOMISATION, **scene)
    real, differentiable = PlanarPush(1, **scene), PlanarPush(1, **scene)
    controller = make_controller(
        case,
        planner,
        1,
        num_samples,
        config.horizon,
        tuple(s * params["noise_scale"] for s in config.noise_sigma),
        (params["eta_fraction"], 2 * params["eta_fraction"]),
        0,
        "cpu",
    )
    goal = torch.tensor(case.goal)

    def loss(rollout):
        """Task loss of the plan: final object pose error (the success criterion's quantities), a small reach
        term (the object moves only once touched) and obstacle contact."""
        final = rollout.states[:, -1]
        position = (final["object_pos"] - goal[:2]).norm(dim=-1)
        orientation = wrap_angle(final["object_yaw"][..., 0] - goal[2], case.symmetry).abs()
        reach = (final["robot_pos"] - final["object_pos"]).norm(dim=-1)
        return (position + 0.5 * orientation + 0.1 * reach + 1e-3 * rollout.contact_forces.sum()).sum()

    tuner = GradientTuner(controller, differentiable, loss, learning_rate=learning_rate)
    for episode in range(episodes):
        real.reset(initial_state(case, 1, 0.0, torch.Generator().manual_seed(episode))[0])
        controller.reset()
        for _ in range(int(max_time_s / config.dt)):
            action, _ = tuner.step(real.state)
            state, _ = real.step(action)
            position, orientation = pose_errors(state, case)
            if position < 0.05 and orientation < 0.17:
                break
    tuned = dict(params)
    tuned.update(
        {
            name: float(w)
            for name, w in zip(
                ("w_t", "w_Op", "w_Or", "w_a", "w_c"),
                controller.model.cost.log_weights.detach().exp(),
                strict=True,
            )
        }
    )
    return tuned


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--generations", type=int, default=5)
    parser.add_argument("--population", type=int, default=8)
    parser.add_argument("--episodes", type=int, default=2, help="episodes per candidate per generation")
    parser.add_argument("--samples", type=int, default=100)
    parser.add_argument("--eval-episodes", type=int, default=8)
    parser.add_argument("--max-time", type=float, default=12.0)
    parser.add_argument("--gradient-episodes", type=int, default=2)
    parser.add_argument("--learning-rate", type=float, default=0.02)
    parser.add_argument("--storage", type=str, default=None)
    parser.add_argument("--study", type=str, default=None)
    parser.add_argument("--json", type=str, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    evaluation = dict(episodes=args.eval_episodes, num_samples=args.samples, max_time_s=args.max_time, seed=100)

    before = evaluate(POOR, **evaluation)
    parameters = [Parameter(name, POOR[name], *BOUNDS[name]) for name in omni_push.TUNED]
    objective = omni_push.tuning_objective("box_A", args.episodes, args.samples, args.max_time)
    began = time.perf_counter()
    result = tune_cmaes(
        objective,
        parameters,
        generations=args.generations,
        population=args.population,
        storage=args.storage,
        study_name=args.study,
    )
    cmaes_wall = time.perf_counter() - began
    after_cmaes = evaluate(result.best, **evaluation)

    began = time.perf_counter()
    tuned = gradient_tune(POOR, args.gradient_episodes, args.samples, args.max_time, args.learning_rate)
    gradient_wall = time.perf_counter() - began
    after_gradient = evaluate(tuned, **evaluation)

    rows = {
        "poor weights": (before, None, POOR),
        "CMA-ES": (after_cmaes, cmaes_wall, result.best),
        "gradient": (after_gradient, gradient_wall, tuned),
    }
    print(
        f"omni-push box_A, K={args.samples}, evaluation over {args.eval_episodes} episodes "
        f"(limit {args.max_time} s); CMA-ES {args.generations} x {args.population} candidates x "
        f"{args.episodes} episodes; gradient {args.gradient_episodes} episodes"
    )
    header = ("weights", "success", "time_s", "pos_err", "tuner wall s")
    print(" | ".join(f"{h:>{w}}" for h, w in zip(header, (14, 7, 6, 7, 12), strict=True)) + " | parameters")
    for name, (metrics, wall, params) in rows.items():
        wall_text = "-" if wall is None else f"{wall:.1f}"
        shown = ", ".join(f"{k}={v:.3g}" for k, v in params.items())
        print(
            f"{name:>14} | {metrics['success_rate']:>7.2f} | {metrics['time_s']:>6.2f} | "
            f"{metrics['final_pos_error']:>7.3f} | {wall_text:>12} | {shown}"
        )
    print(f"CMA-ES best objective per generation: {[round(v, 2) for v in result.history]}")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(
                {name: {"metrics": m, "wall_s": w, "parameters": p} for name, (m, w, p) in rows.items()},
                handle,
                indent=2,
            )


if __name__ == "__main__":
    main()
