"""How coarse may the XPBD step of the Newton arm worlds be? The object pose after scripted pushes, for each
(sub-steps, iterations, contact gap), against a fine-step reference, beside the time of a K = 500, T = 8 rollout.

Scripted pushes (the push-stick Panda of ``arm-push``, a 10 cm cube of 0.5 kg on the table): the stick tip starts
behind the cube and moves along +x by the Jacobian pseudo-inverse of its start pose for 1.2 s (30 control periods
of 40 ms), at 0.15 m/s centred, 0.15 m/s 3 cm off centre (the cube turns) and 0.3 m/s centred from 4 cm behind
(a fast approach). The reference steps 16 sub-steps of 16 iterations per period with Newton's default
contact gap (0.1 m). Errors are the final cube position (mm, x-y) and yaw (mrad) against the reference's, the worst
of the three pushes; ``ms`` is one rollout of the arm-push planner (K = 500, T = 8, thread CPU time, captured
graph) with the same settings. The reference's table is the whole box; the rows collide with its top face (a finite
plane, :attr:`physics.newton.Scene.table_as_plane`) unless they say ``box``.

    python benchmarks/newton_accuracy.py [--grid 2x6x0.1+box,2x4x0.02,2x4x0.02+step,...]

(``SxIxG``: S sub-steps of I iterations, contact gap G; a trailing ``+step`` detects contacts once per period,
``+box`` makes the whole table box collide instead of its top face.)
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict

#: (tip speed m/s, y offset of the tip from the cube centre m, start gap between stick surface and cube face m)
PUSHES = ((0.15, 0.0, 0.01), (0.15, 0.03, 0.01), (0.3, 0.0, 0.04))
BEHIND = [0.0, -0.2232, 0.0, -2.8813, 0.0, 2.6578, 0.7854]  # stick tip at (0.35, 0, 0.05), pointing down
STEPS = 30
GRID = (
    "2x6x0.1+box,2x6x0.02+box,2x4x0.02+box,32x32x0.1,2x6x0.02,2x4x0.02,2x3x0.02,2x2x0.02,3x2x0.02,4x2x0.02,"
    "1x6x0.02,2x6x0.02+step,2x4x0.02+step,3x2x0.02+step,8x8x0.02"
)


def _scene(substeps: int, iterations: int, gap: float, each: bool = True, plane: bool = True):
    from physics.newton import FreeObject, Scene
    from tasks.arm_push import TABLE

    return Scene(
        table=TABLE,
        obj=FreeObject(),
        substeps=substeps,
        iterations=iterations,
        contact_gap=gap,
        contact_pairs=("object-table", "object-robot"),
        collide_each_substep=each,
        table_as_plane=plane,
    )


def final_poses(substeps: int, iterations: int, gap: float, each: bool = True, plane: bool = True) -> torch.Tensor:
    """The cube's final ``[x, y, yaw]`` ``(len(PUSHES), 3)`` after each scripted push."""
    from physics.newton import NewtonWorlds
    from physics.newton.kinematics import ArmKinematics
    from tasks._newton_arm import quaternion_yaw

    sim = NewtonWorlds(len(PUSHES), _scene(substeps, iterations, gap, each, plane))
    jacobian = ArmKinematics().jacobian(torch.tensor([BEHIND], dtype=torch.float64))[0]
    controls, starts = [], []
    for speed, offset, start_gap in PUSHES:
        twist = torch.tensor([speed, 0.0, 0.0, 0.0, 0.0, 0.0], dtype=torch.float64)
        controls.append((torch.linalg.pinv(jacobian) @ twist).float().expand(STEPS, 7))
        # stick radius 1.5 cm, cube half edge 5 cm: the face start_gap ahead of the stick surface
        starts.append([0.35 + 0.015 + 0.05 + start_gap, -offset, 0.05])
    state = TensorDict(
        {
            "q": torch.tensor(BEHIND).expand(len(PUSHES), 7),
            "object_pos": torch.tensor(starts),
            "object_quat": torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(len(PUSHES), 4),
        },
        (len(PUSHES),),
    )
    sim.reset(state)
    out = sim.rollout(torch.stack(controls))
    final = out.states[:, -1]
    return torch.cat([final["object_pos"][:, :2], quaternion_yaw(final["object_quat"])[:, None]], dim=-1)


def rollout_ms(substeps: int, iterations: int, gap: float, each=True, plane=True, samples=500, repeats=5) -> float:
    """Thread CPU time of one captured K = ``samples``, T = 8 rollout of the arm-push planner (ms)."""
    from physics.newton import NewtonWorlds
    from physics.newton.kinematics import ArmKinematics
    from tasks.arm_push import OBJECTS, PLANNER_RANDOMISATION, TIP_START, start_state

    obj, _ = OBJECTS["cube"]
    scene = _scene(substeps, iterations, gap, each, plane)
    scene = type(scene)(**{**scene.__dict__, "obj": obj})
    sim = NewtonWorlds(samples, scene, randomisation=PLANNER_RANDOMISATION)
    q = ArmKinematics().solve(torch.tensor([TIP_START]))[0]
    state = start_state(obj, 1, q)[0]
    sim.reset(state)
    controls = 0.5 * torch.randn(samples, 8, 7, generator=torch.Generator().manual_seed(0))
    sim.rollout(controls)
    times = []
    for _ in range(repeats):
        clock = time.thread_time()
        sim.rollout(controls)
        times.append(time.thread_time() - clock)
    return 1e3 * sorted(times)[len(times) // 2]


def main() -> None:
    import warp as wp

    from aiflow.mppi.costs import wrap_angle

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--grid", default=GRID, help="sub-steps x iterations x gap, comma-separated")
    parser.add_argument("--no-timing", action="store_true", help="accuracy only")
    args = parser.parse_args()
    wp.config.quiet = True
    torch.set_num_threads(1)
    reference = final_poses(32, 32, 0.1, plane=False)
    print("reference final cube [x, y, yaw] per push:", [[round(v, 4) for v in row] for row in reference.tolist()])
    names = ("slow centred", "slow off-centre", "fast centred")
    print(
        "\n| sub-steps | iterations | gap [m] | collision detection | table | "
        + " | ".join(f"{name} [mm / mrad]" for name in names)
        + " | rollout K=500 [ms] |"
    )
    print("|---" * (6 + len(names)) + "|")
    for item in args.grid.split(","):
        settings, *flags = item.split("+")
        substeps, iterations, gap = settings.split("x")
        substeps, iterations, gap = int(substeps), int(iterations), float(gap)
        each, plane = "step" not in flags, "box" not in flags
        poses = final_poses(substeps, iterations, gap, each, plane)
        position = 1e3 * (poses[:, :2] - reference[:, :2]).norm(dim=-1)
        yaw = 1e3 * wrap_angle(poses[:, 2] - reference[:, 2], 4).abs()
        errors = " | ".join(f"{p:.1f} / {y:.0f}" for p, y in zip(position.tolist(), yaw.tolist(), strict=True))
        ms = float("nan") if args.no_timing else rollout_ms(substeps, iterations, gap, each, plane)
        detection = "every sub-step" if each else "once per period"
        table = "top face" if plane else "box"
        print(f"| {substeps} | {iterations} | {gap:g} | {detection} | {table} | {errors} | {ms:.1f} |", flush=True)


if __name__ == "__main__":
    main()
