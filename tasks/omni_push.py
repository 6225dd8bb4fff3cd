"""Omnidirectional base pushing a box (start poses A and B) and rolling a sphere between two walls (Pezzato's
thesis, ch. 6: MPPI with a randomised physics simulator as its model).

MPPI's model is a batched Warp :class:`~physics.planar_push.PlanarPush` (K randomised worlds per episode,
``frame="world"`` velocity commands ``(v_x, v_y, omega)``), the real world a nominal instance. Cost
(:func:`aiflow.mppi.costs.push_cost`; sphere: the thesis tuning, box: the thesis tuning with a stronger goal
term, see ``BOX_WEIGHTS``): ``w_t ||p_R - p_O|| + w_Op ||p_G - p_O|| + w_Or |psi_O - psi_G| + w_a (cos alpha + 1)
+ w_c sum |F_obstacle|``. Box: obstacle contact of robot or box fails the episode; sphere: the ball may roll
along the walls (w_c = 0.001, as in the thesis) and only the robot must not touch them.

Metrics per case (``box_A``, ``box_B``, ``sphere_A``, ``sphere_B``): ``success_rate``, ``time_s``,
``final_pos_error``, ``final_ori_error`` (not defined for the sphere), ``contact_rate``. ``rollout_threads``
splits the K planning worlds over that many CPU threads (the same results, see
:meth:`physics.simulator.WarpSimulator.set_threads`). ``weights`` (five numbers ``w_t, w_Op, w_Or, w_a, w_c``,
e.g. saved by the live view ``aiflow view omni-push``) replaces the tuned weights of every case run; empty (the
default): each case's own tuning. ``fused=true`` runs the controller's temperature search, weights and plan
update in one Warp launch (``MPPI(fused=True)``: the same algorithm, equal to float32 rounding, faster; the numbers
of the docs were measured with the torch stages, the default).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from tasks import _bounds
from tasks._bounds import DEVICE, MAX_HORIZON, MAX_SAMPLES, MAX_TIME_S, MAX_WEIGHT, Rule, at_most, bounded
from tasks._push import PushCase, initial_state, make_controller, push_figures, run_episodes, summarise

NAME = "omni-push"
DESCRIPTION = "omni base pushes a box from poses A and B and rolls a sphere between walls (MPPI on Warp worlds)"

THESIS_BOX_WEIGHTS = {"w_t": 0.2, "w_Op": 2.0, "w_Or": 3.0, "w_a": 0.6, "w_c": 10.0}
# Thesis tuning with w_Op 2 -> 6 and w_Or 3 -> 2: with the thesis values the box from pose B stalls 6-7 cm from
# the goal (robot at a corner, where pushing would rotate the box), 0 / 4 episodes reached it in 20 s; with
# these 4 / 4 for A and B (measured while building this task, 4 episodes each, seed 0).
BOX_WEIGHTS = {"w_t": 0.2, "w_Op": 6.0, "w_Or": 2.0, "w_a": 0.6, "w_c": 10.0}
SPHERE_WEIGHTS = {"w_t": 0.2, "w_Op": 0.1, "w_Or": 0.0, "w_a": 0.1, "w_c": 0.001}
WEIGHT_NAMES = ("w_t", "w_Op", "w_Or", "w_a", "w_c")  # the order of Config.weights
BOX_OBSTACLES = [[0.3, -0.9, 0.25], [0.4, 1.35, 0.2]]
WALLS = [[0.0, 0.55, 0.0, 1.8, 0.05], [0.0, -0.55, 0.0, 1.8, 0.05]]


def cases(box_weights: dict | None = None, sphere_weights: dict | None = None) -> dict[str, PushCase]:
    """The four scenes (box weights / sphere weights default to the thesis tunings)."""
    box_weights, sphere_weights = box_weights or BOX_WEIGHTS, sphere_weights or SPHERE_WEIGHTS
    box = dict(
        object_shape="box",
        object_size=(0.2, 0.2),
        goal=(1.0, 0.0, 0.0),
        weights=box_weights,
        circles=BOX_OBSTACLES,
        symmetry=4,
    )
    sphere = dict(
        object_shape="sphere",
        object_size=(0.1, 0.1),
        weights=sphere_weights,
        boxes=WALLS,
        symmetry=1,
        orientation_matters=False,
        contact_groups=(0,),
        limits=(-2.0, 2.0, -1.0, 1.0),
    )
    return {
        "box_A": PushCase("box_A", robot_start=(-1.1, 0.0, 0.0), object_start=(-0.5, 0.0, 0.0), **box),
        "box_B": PushCase("box_B", robot_start=(-1.0, -0.9, 0.0), object_start=(-0.4, -0.5, 0.35), **box),
        "sphere_A": PushCase(
            "sphere_A",
            robot_start=(-1.2, 0.0, 0.0),
            object_start=(-0.6, 0.0, 0.0),
            goal=(0.9, 0.0, 0.0),
            **sphere,
        ),
        "sphere_B": PushCase(
            "sphere_B",
            robot_start=(-1.2, 0.2, 0.0),
            object_start=(-0.6, 0.1, 0.0),
            goal=(0.9, -0.25, 0.0),
            **sphere,
        ),
    }


CASE_NAMES = tuple(cases())
#: the planner's worlds are split between the rollout threads: at least one world each
ROLLOUT_THREADS = Rule(("rollout_threads", "trials", "num_samples"),
                       lambda threads, trials, samples: threads <= trials * samples,
                       "rollout_threads <= trials * num_samples (the planner's worlds)")  # fmt: skip


@dataclass
class Config:
    seed: int = 0
    trials: int = 10
    out: str | None = None
    cases: str = bounded("box_A,box_B,sphere_A,sphere_B", subset_of=CASE_NAMES)
    num_samples: int = bounded(300, ge=4, le=MAX_SAMPLES)
    horizon: int = bounded(8, ge=1, le=MAX_HORIZON)
    dt: float = bounded(0.04, gt=0, le=1)
    noise_sigma: tuple[float, ...] = bounded((0.4, 0.4, 0.8), length=3, ge=0, le=100)
    eta_min_fraction: float = bounded(0.05, gt=0, le=1)
    eta_max_fraction: float = bounded(0.10, gt=0, le=1)
    max_speed: float = bounded(0.5, gt=0, le=100)
    max_time_s: float = bounded(30.0, gt=0, le=MAX_TIME_S)
    jitter: float = bounded(0.02, ge=0, le=1)
    device: str = "cpu"
    rollout_threads: int = bounded(1, ge=1, le=1024)
    weights: tuple[float, ...] = bounded((), length=(0, len(WEIGHT_NAMES)), ge=0, le=MAX_WEIGHT)
    fused: bool = False

    rules = (at_most("dt", "max_time_s"), at_most("eta_min_fraction", "eta_max_fraction"), DEVICE, ROLLOUT_THREADS)


def simulators(case: PushCase, batch: int, config, drive: str = "omni"):
    """Planner worlds (``B * K``, randomised) and the nominal real worlds (``B``) for ``case``."""
    from physics.planar_push import DEFAULT_RANDOMISATION, PlanarPush

    if drive == "omni":
        cls, kwargs = PlanarPush, {"frame": "world"}
    else:
        from physics.diffdrive import DiffDrivePush

        cls, kwargs = DiffDrivePush, {}
    scene = dict(
        object_shape=case.object_shape,
        circles=case.circles or None,
        boxes=case.boxes or None,
        object_size=case.object_size,
        dt=config.dt,
        device=config.device,
        **kwargs,
    )
    planner = cls(batch * config.num_samples, randomisation=DEFAULT_RANDOMISATION, seed=config.seed, **scene)
    planner.set_threads(getattr(config, "rollout_threads", 1))
    real = planner.clone(batch)
    return planner, real


def run_case(case: PushCase, config, drive: str = "omni") -> dict:
    """All ``config.trials`` episodes of ``case`` in one batch; returns the raw per-episode result."""
    planner, real = simulators(case, config.trials, config, drive)
    controller = make_controller(
        case,
        planner,
        config.trials,
        config.num_samples,
        config.horizon,
        tuple(config.noise_sigma),
        (config.eta_min_fraction, config.eta_max_fraction),
        config.seed,
        config.device,
        max_speed=config.max_speed,
        fused=getattr(config, "fused", False),
    )
    generator = torch.Generator().manual_seed(config.seed)
    start = initial_state(case, config.trials, config.jitter, generator)
    return run_episodes(case, controller, real, start, config.max_time_s)


def configured_cases(config: Config) -> dict[str, PushCase]:
    """:func:`cases` with ``config.weights`` (if given) in place of every case's tuned weights."""
    if not config.weights:
        return cases()
    weights = dict(zip(WEIGHT_NAMES, (float(w) for w in config.weights), strict=True))
    return cases(box_weights=weights, sphere_weights=weights)


def run(config: Config) -> dict:
    _bounds.check(config)
    torch.set_num_threads(1)
    metrics, case_set = {}, configured_cases(config)
    for name in config.cases.split(","):
        case = case_set[name]
        result = run_case(case, config)
        metrics[name] = summarise(result, case)
        if config.out:
            out = Path(config.out)
            out.mkdir(parents=True, exist_ok=True)
            push_figures(out, case, result, f"omni push {name}")
    return metrics


# --------------------------------------------------------------------------------------------- tuning
# objective
TUNED = ("w_t", "w_Op", "w_Or", "w_a", "w_c", "noise_scale", "eta_fraction")


def episode_score(result: dict, max_time_s: float) -> torch.Tensor:
    """Per-episode score (lower is better) ``(B,)``: the time to success, or for a failure the time limit plus
    ``10 * final_pos_error + 2 * final_ori_error``; obstacle contact adds the time limit."""
    failed = max_time_s + 10 * result["final_pos_error"] + 2 * result["final_ori_error"]
    score = torch.where(result["success"], result["time_s"], failed)
    return score + max_time_s * result["contact"].float()


def run_with_parameters(
    theta: torch.Tensor,
    episodes: int = 2,
    case_name: str = "box_A",
    num_samples: int = 100,
    max_time_s: float = 12.0,
    seed: int = 0,
) -> dict:
    """Run ``episodes`` episodes for each of the C parameter rows ``theta (C, 7)`` (columns ``TUNED``: the
    five push weights, a noise scale times ``Config.noise_sigma``, the eta fraction f with eta bounds
    ``[f K, 2 f K]``) as **one** batch of ``C * episodes`` MPPI problems (``C * episodes * K`` planner worlds per
    rollout call). Returns the per-episode result of :func:`tasks._push.run_episodes` (candidate-major order).
    """
    config = Config(trials=1, num_samples=num_samples, max_time_s=max_time_s, seed=seed)
    candidates = theta.shape[0]
    batch = candidates * episodes
    case = cases()[case_name]
    planner, real = simulators(case, batch, config)
    controller = make_controller(
        case,
        planner,
        batch,
        num_samples,
        config.horizon,
        tuple(config.noise_sigma),
        (config.eta_min_fraction, config.eta_max_fraction),
        seed,
        config.device,
        max_speed=config.max_speed,
    )
    per_episode = theta.to(torch.float32).repeat_interleave(episodes, dim=0)  # (B, 7)
    controller.model.cost.set_weights(per_episode[:, :5].clamp_min(1e-6).log())
    fraction = per_episode[:, 6]
    controller.set_exploration(
        noise_scale=per_episode[:, 5],
        eta_bounds=((fraction * num_samples).clamp_min(1.0), (2 * fraction * num_samples).clamp_min(1.0)),
    )
    controller.record = False
    start = initial_state(case, batch, config.jitter, torch.Generator().manual_seed(seed))
    return run_episodes(case, controller, real, start, max_time_s)


def candidate_score(
    theta: torch.Tensor,
    generation: int,
    episodes: int = 2,
    case_name: str = "box_A",
    num_samples: int = 100,
    max_time_s: float = 12.0,
    seed: int = 0,
) -> float:
    """The mean :func:`episode_score` of one candidate ``theta (7,)`` (columns ``TUNED``) over ``episodes``
    episodes seeded with ``seed + generation``, run on their own (a batch of ``episodes``): the same value
    wherever it runs, the per-candidate objective of a sweep on Ray workers
    (:func:`aiflow.learn.autotune.ray_objective`). Every candidate of a generation meets the same episodes."""
    result = run_with_parameters(theta.reshape(1, -1), episodes, case_name, num_samples, max_time_s, seed + generation)
    return float(episode_score(result, max_time_s).mean())


def tuning_objective(
    case_name: str = "box_A",
    episodes: int = 2,
    num_samples: int = 100,
    max_time_s: float = 12.0,
    seed: int = 0,
):
    """Batched objective ``f(theta (C, 7)) -> (C,)`` for :func:`aiflow.learn.autotune.tune_cmaes`: the mean
    :func:`episode_score` of each candidate's episodes, all candidates in one batched run
    (:func:`run_with_parameters`). Each generation gets new episode noise (seed + generation)."""
    calls = [0]

    def objective(theta: torch.Tensor) -> torch.Tensor:
        result = run_with_parameters(theta, episodes, case_name, num_samples, max_time_s, seed + calls[0])
        calls[0] += 1
        return episode_score(result, max_time_s).view(theta.shape[0], episodes).mean(1).double()

    return objective
