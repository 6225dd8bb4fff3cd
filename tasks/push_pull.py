"""Reactive push-pull: the Active Inference planner proposes push and pull, M3P2I samples both in parallel and
blends them (Pezzato's thesis, ch. 7, Table 7.1; Zhang et al., RA-L 2024).

An omnidirectional robot moves a box to a goal in a walled arena with static and a dynamic obstacle, in two
configurations: ``middle-corner`` (box in the middle, goal near a corner) and ``corner-corner`` (box tucked into
one corner, goal near the opposite one, where no robot fits behind the box to push it). Skill sets: ``push``
only, ``pull`` only (suction; the planner chains a placing push near the goal), ``multimodal`` (the planner's
alternatives as M3P2I modes: push and pull far from the goal, push and the placing push near it). Single-skill
sets use one mode with the multimodal set's total number of samples.

The goal is a pose: an episode succeeds when the box is within ``tolerance`` (m) of the goal position and its
yaw within ``ori_tolerance`` (rad) of the goal yaw, symmetric for the square box (the planner's ``isAt(goal)``
observes the same rule).

Metrics per configuration and skill set (``<configuration>/<skill set>``): ``success_rate``, ``pos_error`` (m),
``ori_error`` (the 4-fold symmetric yaw error, rad, at most pi / 4), ``phi`` (the cost's orientation error ``2 -
2 max(|cos d|, |sin d|)``, thesis eq. 7.17), ``time_s``, ``timeouts``, ``dynamic_obstacle_hits``, and for
``multimodal`` ``mode_share`` (fraction of time each mode held the largest share of the global weight),
``switched`` (trials whose dominant mode changed before success) and ``switches`` (changes per trial). With
``disturbance=true`` only the multimodal set runs and the box is moved after it first reaches the goal pose;
``recovery_s`` is the time from the disturbance to the goal pose again.

``push_weights`` / ``pull_weights`` (one number per term of ``aiflow.mppi.costs.push_pull.TERMS``, 0 switches
a term off; e.g. saved by the live view ``aiflow view push-pull``) replace the skills' default weights
(``PUSH_WEIGHTS``, ``PULL_WEIGHTS``); empty (the default): those.
``near_distance`` / ``near_leave_distance``: the box enters ``isNear(goal)`` (place's precondition) within the
first and leaves it beyond the second (hysteresis: without it the pull set's hand-over went back and forth across
0.5 m). ``global_eta_factor``: M3P2I's global blend averages this many times one mode's eta bounds of samples (1:
as many as one mode's update; M3P2I's default, the number of modes, made the multimodal command smoother and slower
than push-only's where push alone carried the weight).
``fused=true`` runs M3P2I's temperature searches, weights and blend as one Warp launch each (``M3P2I(fused=True)``;
equal to float32 rounding; the numbers of the docs were measured with the torch stages, the default).
``rollout_threads`` splits the planner's worlds over that many CPU threads
(:meth:`physics.simulator.WarpSimulator.set_threads`; identical results).

Cost-to-go (``aiflow.mppi.costs.push_pull.CostToGo``; ``cost_to_go_weight=0 reach_weight=0 pull_reach_weight=0
pull_speed_weight=0`` switches it off): ``cost_to_go_weight`` ``w_time`` (cost per second of estimated remaining
time, both skills), ``turn_rate`` ``omega_s`` (rad/s; the yaw error over it is the time still needed to turn the box
home, counted within ``turn_distance`` of the goal and fully at the tolerance; ``turn_rate=0`` switches it off),
``concurrent_turn`` (the turn is made while the box is carried: the two times combine as ``sqrt(tau_c^2 +
tau_turn^2)``; false: in series, their sum),
``push_speed`` / ``pull_speed`` (the skills' transport speeds ``v_s`` in that estimate), ``cost_to_go_fade`` ``d_f``
(the approach term fades out over the last ``d_f`` before the goal tolerance), ``reach_weight`` ``w_reach`` with
``reach_clearance`` (the push contact point must lie in the robot's free space shrunk by the clearance),
``pull_reach_weight`` (the same term for pull, on the contact point of the placing push it hands the box over to:
the box must be left where place can push it), ``wall_arc`` (the drive round the box takes the side the walls leave
open; false: always the shorter arc), ``pull_speed_weight`` ``w_speed`` (soft limit ``pull_speed`` on the commanded
speed while pulling, within ``pull_speed_distance`` of the box). With equal time weights the global blend compares
the skills on the time they still need beyond the horizon: multimodal pulls the box out of the corner and then
pushes it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from aiflow.mppi.costs.push_pull import TERMS
from tasks import _bounds
from tasks._bounds import MAX_HORIZON, MAX_SAMPLES, MAX_TIME_S, MAX_WEIGHT, at_most, bounded, less
from tasks._push_pull import CONFIGURATIONS, SKILL_SETS, run_episodes, summarise

NAME = "push-pull"
DESCRIPTION = "reactive TAMP: Active Inference planner + multi-modal MPPI push or pull a box (thesis Table 7.1)"


@dataclass
class Config:
    seed: int = 0
    trials: int = 20
    out: str | None = None
    configurations: str = bounded("middle-corner,corner-corner", subset_of=tuple(CONFIGURATIONS))
    skills: str = bounded("push,pull,multimodal", subset_of=tuple(SKILL_SETS))
    disturbance: bool = False
    samples_per_mode: int = bounded(200, ge=4, le=MAX_SAMPLES)
    single_mode_factor: int = bounded(2, ge=1, le=100)
    horizon: int = bounded(8, ge=1, le=MAX_HORIZON)
    dt: float = bounded(0.04, gt=0, le=1)
    planner_hz: float = bounded(1.0, gt=0, le=1000)
    noise_sigma: tuple[float, ...] = bounded((0.4, 0.4, 0.8), length=3, ge=0, le=100)
    eta_min_fraction: float = bounded(0.05, gt=0, le=1)
    eta_max_fraction: float = bounded(0.10, gt=0, le=1)
    global_eta_factor: float = bounded(1.0, gt=0, le=100)
    alpha_u: float = bounded(0.98, gt=0, le=1)
    max_speed: float = bounded(0.5, gt=0, le=100)
    max_yaw_rate: float = bounded(1.0, gt=0, le=100)
    tolerance: float = bounded(0.15, gt=0, le=10)
    ori_tolerance: float = bounded(0.03, gt=0, le=math.pi / 4)
    near_distance: float = bounded(0.5, gt=0, le=10)
    near_leave_distance: float = bounded(0.7, gt=0, le=10)
    alignment_margin: float = bounded(1.0, ge=0, le=2)
    cost_to_go_weight: float = bounded(30.0, ge=0, le=MAX_WEIGHT)
    reach_weight: float = bounded(1000.0, ge=0, le=MAX_WEIGHT)
    reach_clearance: float = bounded(0.2, ge=0, le=1)
    pull_reach_weight: float = bounded(1000.0, ge=0, le=MAX_WEIGHT)
    wall_arc: bool = True
    cost_to_go_fade: float = bounded(0.6, ge=0, le=10)
    push_speed: float = bounded(0.5, gt=0, le=100)
    pull_speed: float = bounded(0.3, gt=0, le=100)
    pull_speed_weight: float = bounded(20.0, ge=0, le=MAX_WEIGHT)
    pull_speed_distance: float = bounded(0.5, gt=0, le=100)
    turn_rate: float = bounded(0.3, ge=0, le=100)
    turn_distance: float = bounded(1.2, gt=0, le=100)
    concurrent_turn: bool = True
    settle_s: float = bounded(1.0, ge=0, le=MAX_TIME_S)
    max_time_s: float = bounded(40.0, gt=0, le=MAX_TIME_S)
    disturb_after_s: float = bounded(1.5, ge=0, le=MAX_TIME_S)
    gif: bool = True
    push_weights: tuple[float, ...] = bounded((), length=(0, len(TERMS)), ge=0, le=MAX_WEIGHT)
    pull_weights: tuple[float, ...] = bounded((), length=(0, len(TERMS)), ge=0, le=MAX_WEIGHT)
    place_weights: tuple[float, ...] = bounded((), length=(0, len(TERMS)), ge=0, le=MAX_WEIGHT)
    fused: bool = False
    rollout_threads: int = bounded(1, ge=1, le=1024)

    rules = (
        at_most("dt", "max_time_s"),
        at_most("eta_min_fraction", "eta_max_fraction"),
        less("tolerance", "near_distance"),
        at_most("near_distance", "near_leave_distance"),
        less("tolerance", "turn_distance"),
    )


def run(config: Config) -> dict:
    _bounds.check(config)
    torch.set_num_threads(1)
    metrics, results = {}, {}
    skill_sets = ["multimodal"] if config.disturbance else config.skills.split(",")
    for configuration_name in config.configurations.split(","):
        configuration = CONFIGURATIONS[configuration_name]
        for skill_set in skill_sets:
            if skill_set not in SKILL_SETS:
                raise ValueError(f"skills: unknown skill set {skill_set!r}; known {sorted(SKILL_SETS)}")
            result = run_episodes(config, configuration, skill_set, config.trials, config.disturbance)
            metrics[f"{configuration_name}/{skill_set}"] = summarise(result, config.disturbance)
            results[(configuration_name, skill_set)] = result
    if config.out:
        out = Path(config.out)
        out.mkdir(parents=True, exist_ok=True)
        figures(out, results, config)
    return metrics


def figures(out: Path, results: dict, config: Config) -> None:
    """Trajectories per skill set (trial 0 of each), mode shares over time (multimodal) and a GIF of the first
    multimodal corner-corner run (else the first multimodal run)."""
    from matplotlib.figure import Figure

    from tasks._figures import draw_scene, trajectory_gif
    from tasks._push_pull import CIRCLES, HALF, ROBOT_RADIUS, WALLS

    limits = (-HALF - 0.1, HALF + 0.1, -HALF - 0.1, HALF + 0.1)
    configurations = sorted({c for c, _ in results})
    for configuration_name in configurations:
        goal = CONFIGURATIONS[configuration_name].goal
        sets = [s for c, s in results if c == configuration_name]
        fig = Figure(figsize=(4 * len(sets), 4))
        axes = fig.subplots(1, len(sets), squeeze=False)
        for ax, skill_set in zip(axes[0], sets, strict=True):
            result = results[(configuration_name, skill_set)]
            rows = result["trajectory"][:, 0]
            draw_scene(ax, np.array(CIRCLES), np.array(WALLS), limits)
            ax.plot(rows[:, 0], rows[:, 1], "b-", lw=1, label="robot")
            ax.plot(rows[:, 3], rows[:, 4], "r-", lw=1.5, label="box")
            ax.plot(*result["obstacles"][:, 0].T, ":", color="orange", lw=1, label="dynamic obstacle")
            ax.plot(goal[0], goal[1], "g*", ms=12)
            ok = bool(result["success"][0])
            ax.set_title(f"{skill_set}: {'success' if ok else 'time-out'} ({float(result['time_s'][0]):.1f} s)")
        axes[0][0].legend(loc="lower right", fontsize=7)
        fig.suptitle(configuration_name)
        fig.tight_layout()
        fig.savefig(out / f"trajectories_{configuration_name}.png", dpi=90)
        if (configuration_name, "multimodal") in results:
            result = results[(configuration_name, "multimodal")]
            dominant = result["dominant"].float()
            pull = result["names"].index("pull") if "pull" in result["names"] else 1
            share = ((dominant == pull).float() * (dominant >= 0)).sum(1) / (dominant >= 0).sum(1).clamp_min(1)
            time = np.arange(len(share)) * config.dt
            fig = Figure(figsize=(6, 2.5))
            ax = fig.subplots()
            ax.plot(time, share.numpy(), label="fraction of running trials where pull dominates")
            ax.plot(time, (dominant[:, 0] == pull).numpy(), "k:", lw=1, label="trial 0: pull dominates")
            ax.set_xlabel("time (s)")
            ax.set_ylim(-0.05, 1.05)
            ax.legend(fontsize=7)
            ax.set_title(f"{configuration_name}: mode dominance over time")
            fig.tight_layout()
            fig.savefig(out / f"mode_share_{configuration_name}.png", dpi=90)
    if config.gif:
        key = ("corner-corner", "multimodal")
        if key not in results:
            key = next((k for k in results if k[1] == "multimodal"), next(iter(results)))
        result = results[key]
        rows = result["trajectory"][:, 0]
        end = int(np.argmax(result["dominant"][:, 0].numpy() < 0)) or len(rows)
        trajectory_gif(
            out / f"push_pull_{key[0]}_{key[1]}.gif", rows[:end, :3], ROBOT_RADIUS, np.array(CIRCLES),
            np.array(WALLS), limits, np.array(CONFIGURATIONS[key[0]].goal), obj=rows[:end, 3:6],
            object_shape="box", object_size=(0.2, 0.2), max_frames=50,
        )  # fmt: skip
