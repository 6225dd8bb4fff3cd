"""ms per MPPI iteration of ``arm-push`` on batched Newton worlds (CPU), the reference pipeline beside the new one,
on 1 and 2 threads, with the captured CPU graph; ``--phases`` adds the uncaptured split into phases.

Pipelines: ``reference`` is the configuration the arm tasks ran with before the collision and solver work was sized
(every shape pair of the scene in collision detection, the robot links against the table too, the whole table box
as a collision shape, Newton's default contact gap of 0.1 m, a free joint on every body, 2 sub-steps of 6 XPBD
iterations);
``new`` is what ``arm-push`` runs now (:data:`tasks.arm_push.PLANNER_SCENE`: only the object-table and
object-robot pairs, the table's top face as a plane, gap and XPBD settings from ``benchmarks/newton_accuracy.py``).
With 2 threads the K worlds are two models of K / 2 stepped on two threads
(:meth:`physics.newton.NewtonWorlds.threaded`).

Phases: ``reset`` (observed state copied into the planner), ``rollout`` (the K * T * substeps physics steps:
joint integration + forward kinematics, collision detection, the XPBD step, contact sensing; split further in
the uncaptured run, where every launch returns after its kernel ran), ``cost`` (the thesis arm-push cost on the
rollout), ``mppi`` (sampling, temperature search, weighted update). The thesis ran this loop at 25 Hz with
K = 500, T = 8 on a laptop GPU (IsaacGym).

    python benchmarks/newton_rate.py [--samples 50,100,300,500] [--threads 1,2] [--iterations 10] [--reference]
    [--phases]
"""

from __future__ import annotations

import argparse
import time

import torch


def reference_scene(obj):
    """The arm-push planner's scene as the tasks ran it before the pipeline was sized."""
    from physics.newton import Scene
    from physics.newton.worlds import CONTACT_PAIRS
    from tasks.arm_push import TABLE

    return Scene(table=TABLE, obj=obj, substeps=2, iterations=6, contact_pairs=CONTACT_PAIRS, contact_gap=0.1,
                 collide_each_substep=True, table_as_plane=False, body_joints=True)  # fmt: skip


def measure(samples: int, capture: bool, iterations: int, threads: int = 1, reference: bool = False,
            horizon: int = 8) -> dict[str, float]:  # fmt: skip
    from dataclasses import replace

    from aiflow.mppi import MPPI
    from physics.newton import NewtonWorlds
    from physics.newton.kinematics import ArmKinematics
    from tasks._newton_arm import arm_push_cost
    from tasks.arm_push import OBJECTS, PLANNER_RANDOMISATION, PLANNER_SCENE, TIP_START, start_state

    obj, _ = OBJECTS["cube"]
    scene = reference_scene(obj) if reference else replace(PLANNER_SCENE, obj=obj)
    planner = NewtonWorlds.threaded(samples, scene, PLANNER_RANDOMISATION, capture=capture, threads=threads)
    goal = torch.tensor([[0.6, 0.12, 0.0]])
    cost = arm_push_cost(goal, 0.04)
    controller = MPPI(
        planner,
        cost,
        control_dim=7,
        num_samples=samples,
        horizon=horizon,
        noise_sigma=torch.full((7,), 0.5),
        sampler="halton",
        num_knots=4,
        eta_bounds=(0.05 * samples, 0.1 * samples),
        adaptation="bisection",
        u_min=-1.0,
        u_max=1.0,
        record=False,
        seed=0,
    )
    q = ArmKinematics().solve(torch.tensor([TIP_START]))[0]
    state = start_state(obj, 1, q)[0]
    state.update({"qd": torch.zeros(7), "object_vel": torch.zeros(6)})
    totals: dict[str, float] = {}

    def tick(name: str, since: float) -> float:
        now = time.perf_counter()
        totals[name] = totals.get(name, 0.0) + now - since
        return now

    with torch.no_grad():
        for repeat in range(iterations + 2):
            if repeat == 2:  # the first iterations load modules and capture the graph
                totals.clear()
                for part in getattr(planner, "parts", [planner]):
                    part.profile = {} if not capture else None
            clock = time.perf_counter()
            controls = controller.sample_controls()
            clock = tick("mppi", clock)
            planner.reset(state)
            clock = tick("reset", clock)
            flat = planner.rollout(controls.reshape(samples, horizon, 7))
            clock = tick("rollout", clock)
            rollout = type(flat)(
                flat.states.reshape(1, samples, horizon), flat.contact_forces.reshape(1, samples, horizon, -1)
            )
            costs = cost(rollout, controls).sum(-1)
            clock = tick("cost", clock)
            controller.update(controls, costs, *controller.weigh(costs))
            tick("mppi", clock)
    result = {name: 1e3 * value / iterations for name, value in totals.items()}
    for part in getattr(planner, "parts", [planner]):
        for name, value in (part.profile or {}).items():
            result[f"rollout: {name}"] = result.get(f"rollout: {name}", 0.0) + 1e3 * value / iterations
    result["total"] = sum(result[name] for name in ("mppi", "reset", "rollout", "cost"))
    return result


def main() -> None:
    import newton
    import warp as wp

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--samples", default="50,100,300,500")
    parser.add_argument("--threads", default="1,2")
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--reference", action="store_true", help="the reference pipeline only")
    parser.add_argument("--phases", action="store_true", help="add the uncaptured one-thread phase split")
    args = parser.parse_args()
    wp.config.quiet = True
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, warp-lang {wp.__version__}, newton {newton.__version__}; "
          f"arm-push, T = 8, captured CPU graph; ms per MPPI iteration (Hz)")  # fmt: skip
    pipelines = ("reference",) if args.reference else ("reference", "new")
    rows = []
    for samples in (int(value) for value in args.samples.split(",")):
        for threads in (int(value) for value in args.threads.split(",")):
            results = {name: measure(samples, True, args.iterations, threads, name == "reference")
                       for name in pipelines}  # fmt: skip
            rows.append((samples, threads, results))
            line = ", ".join(f"{name} {r['total']:6.1f} ms ({1e3 / r['total']:5.1f} Hz, rollout {r['rollout']:.1f})"
                             for name, r in results.items())  # fmt: skip
            print(f"K={samples:4d} threads={threads}: {line}", flush=True)
    reference_one = {samples: results["reference"]["total"] for samples, threads, results in rows if threads == 1}
    if not args.reference:
        print(
            "\n| K | threads | reference ms (Hz) | new ms (Hz) | new vs reference, same threads | "
            "new vs reference on 1 thread |"
        )
        print("|---|---|---|---|---|---|")
        for samples, threads, r in rows:
            ref, new = r["reference"]["total"], r["new"]["total"]
            one = reference_one.get(samples, float("nan"))
            print(
                f"| {samples} | {threads} | {ref:.1f} ({1e3 / ref:.1f}) | {new:.1f} ({1e3 / new:.1f}) | "
                f"{ref / new:.2f}x | {one / new:.2f}x |"
            )
    if args.phases:
        print("\nuncaptured, one thread (ms per iteration):")
        for samples in (int(value) for value in args.samples.split(",")):
            for name in pipelines:
                r = measure(samples, False, args.iterations, 1, name == "reference")
                phases = ", ".join(f"{key} {value:.1f}" for key, value in r.items() if key.startswith("rollout:"))
                print(f"K={samples:4d} {name:9s} rollout {r['rollout']:.1f} | {phases}", flush=True)


if __name__ == "__main__":
    main()
