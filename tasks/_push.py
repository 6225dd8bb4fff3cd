"""Closed-loop planar pushing with MPPI on a batched Warp simulator, shared by ``omni-push`` and ``diffdrive-push``.

B episodes run side by side: one MPPI problem per episode (``batch = B``), ``B * K`` randomised planner worlds
(one rollout call per control step for all episodes) and ``B`` nominal "real" worlds that are stepped with the
applied inputs. The episodes differ by their noise and, for a tuner, by their cost weights (``log_weights``
``(B, I)``), noise scale and eta bounds.

Success: object within 5 cm of the goal position and, where the orientation matters,
within 0.17 rad of the goal yaw, before the time limit and without obstacle contact of the counted contact groups.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDict

from aiflow.mppi import MPPI, push_cost, wrap_angle

POSITION_TOLERANCE = 0.05
ORIENTATION_TOLERANCE = 0.17
CONTACT_THRESHOLD = 1e-3  # N; smaller averaged contact forces are numerical grazes
COST_TERMS = ("robot_to_object", "object_to_goal", "object_orientation", "push_alignment", "collision")


@dataclass
class PushCase:
    """One scene: object, start poses ``[x, y, yaw]`` of robot and object, goal pose, obstacles, thesis weights.

    ``weights`` maps the :func:`aiflow.mppi.push_cost` terms (w_t, w_Op, w_Or, w_a, w_c) to values;
    ``symmetry`` is the object's rotational symmetry (4 for the square box); ``orientation_matters`` and
    ``contact_groups`` (0: obstacle force on the robot, 1: on the object) define success.
    """

    name: str
    object_shape: str
    object_size: tuple[float, float]
    robot_start: tuple[float, float, float]
    object_start: tuple[float, float, float]
    goal: tuple[float, float, float]
    weights: dict[str, float]
    circles: list = field(default_factory=list)
    boxes: list = field(default_factory=list)
    symmetry: int = 4
    orientation_matters: bool = True
    contact_groups: tuple[int, ...] = (0, 1)
    limits: tuple[float, float, float, float] = (-2.0, 2.0, -2.0, 2.0)


def initial_state(case: PushCase, batch: int, jitter: float, generator: torch.Generator) -> TensorDict:
    """Start states ``(B,)`` with ``jitter`` (m, rad) uniform noise on the object pose, nominal for episode 0."""
    noise = jitter * (2 * torch.rand(batch, 3, generator=generator) - 1)
    noise[0] = 0
    obj = torch.tensor(case.object_start).expand(batch, 3) + noise
    robot = torch.tensor(case.robot_start).expand(batch, 3)
    return TensorDict(
        {
            "robot_pos": robot[:, :2],
            "robot_yaw": robot[:, 2:],
            "object_pos": obj[:, :2],
            "object_yaw": obj[:, 2:],
        },
        batch_size=(batch,),
    )


def pose_errors(state: TensorDict, case: PushCase) -> tuple[torch.Tensor, torch.Tensor]:
    """Position error ``||p_O - p_G||`` and orientation error ``|wrap(psi_O - psi_G)|`` (symmetry-aware) ``(B,)``."""
    goal = torch.tensor(case.goal)
    position = (state["object_pos"] - goal[:2]).norm(dim=-1)
    orientation = wrap_angle(state["object_yaw"][..., 0] - goal[2], case.symmetry).abs()
    return position, orientation


def make_controller(
    case: PushCase,
    simulator,
    batch: int,
    num_samples: int,
    horizon: int,
    noise_sigma: tuple[float, ...],
    eta_fraction: tuple[float, float],
    seed: int,
    device: str,
    max_speed: float = 0.5,
    max_yaw_rate: float = 1.0,
    fused: bool = False,
):
    """MPPI over ``simulator`` (``B * K`` worlds) with the case's push cost (weights shared by all episodes);
    ``fused``: temperature, weights and plan update in one Warp launch (``MPPI(fused=True)``).

    Inputs are bounded by ``max_speed`` (m/s) and ``max_yaw_rate`` (rad/s): a box released at 1 m/s slides
    about 17 cm on the nominal ground friction, too far for a 5 cm tolerance.
    """
    cost = push_cost(
        case.goal[:2],
        case.goal[2],
        symmetry=case.symmetry,
        obstacle_groups=case.contact_groups,
        **case.weights,
    )
    control_dim = simulator.control_dim
    if control_dim == 3:
        limits = torch.tensor([max_speed, max_speed, max_yaw_rate])
    else:
        limits = torch.tensor([max_speed, max_yaw_rate])
    return MPPI(
        simulator,
        cost,
        control_dim=control_dim,
        num_samples=num_samples,
        horizon=horizon,
        noise_sigma=torch.tensor(noise_sigma),
        sampler="halton",
        num_knots=min(4, horizon),
        eta_bounds=(max(1.0, eta_fraction[0] * num_samples), max(1.0, eta_fraction[1] * num_samples)),
        adaptation="bisection",
        u_min=-limits,
        u_max=limits,
        batch=batch,
        device=device,
        seed=seed,
        record=True,
        fused=fused,
    )


class PushEpisodes:
    """The closed loop of :func:`run_episodes` one control step at a time, so that a caller (the live view of
    ``aiflow view``) can drive it, pause it and look at the controller between steps.

    ``step()`` applies one MPPI command to the B real worlds and updates the per-episode bookkeeping; it returns
    False (and does nothing) once every episode is done or the time is up. ``state`` is the real worlds' state
    ``(B,)`` after the last step, ``steps`` the number of steps taken; ``result()`` is :func:`run_episodes`'s
    return value for the steps taken so far.
    """

    def __init__(self, case: PushCase, controller: MPPI, real, start: TensorDict, max_time_s: float):
        self.case, self.controller, self.real, self.max_time_s = case, controller, real, max_time_s
        self.batch, self.dt = start.batch_size[0], real.dt
        real.reset(start if self.batch > 1 else start[0])
        self.max_steps = int(round(max_time_s / self.dt))
        batch = self.batch
        self.done = torch.zeros(batch, dtype=torch.bool)
        self.success = torch.zeros(batch, dtype=torch.bool)
        self.contact = torch.zeros(batch, dtype=torch.bool)
        self.time_s = torch.full((batch,), max_time_s)
        self.pos_error, self.ori_error = pose_errors(start, case)
        self.trajectory = [_pose_row(start[0])]
        self.state = start
        self.steps = 0

    @property
    def finished(self) -> bool:
        """Whether every episode is done or the time limit is reached."""
        return self.steps >= self.max_steps or bool(self.done.all())

    def step(self) -> bool:
        """One control step of all B episodes; False (nothing done) once :attr:`finished`."""
        if self.finished:
            return False
        case, batch, done = self.case, self.batch, self.done
        action = self.controller.command(self.real.state).reshape(batch, -1)
        new_state, forces = self.real.step(action if batch > 1 else action[0])
        new_state, forces = new_state.reshape(batch), forces.reshape(batch, -1)
        touching = (forces[:, list(case.contact_groups)] > CONTACT_THRESHOLD).any(-1)
        self.contact |= touching & ~done
        position, orientation = pose_errors(new_state, case)
        reached = (position < POSITION_TOLERANCE) & (
            (orientation < ORIENTATION_TOLERANCE) if case.orientation_matters else torch.ones_like(done)
        )
        running = ~done
        self.pos_error = torch.where(running, position, self.pos_error)
        self.ori_error = torch.where(running, orientation, self.ori_error)
        newly = reached & running
        self.time_s = torch.where(newly, torch.full_like(self.time_s, (self.steps + 1) * self.dt), self.time_s)
        self.success |= newly & ~self.contact
        done |= newly
        if not bool(done[0]):
            self.trajectory.append(_pose_row(new_state[0]))
        self.state = new_state
        self.steps += 1
        return True

    def result(self) -> dict:
        """The per-episode result of :func:`run_episodes` for the steps taken so far."""
        history = self.controller.history
        return {
            "success": self.success,
            "time_s": self.time_s,
            "final_pos_error": self.pos_error,
            "final_ori_error": self.ori_error,
            "contact": self.contact,
            "trajectory": np.stack(self.trajectory),
            "eta": np.array([h["eta"][0].item() for h in history]),
            "beta": np.array([h["beta"][0].item() for h in history]),
        }


def run_episodes(case: PushCase, controller: MPPI, real, start: TensorDict, max_time_s: float) -> dict:
    """Close the loop for all B episodes at once until each succeeds or the time runs out (:class:`PushEpisodes`
    stepped to the end).

    Returns per-episode tensors ``(B,)``: ``success``, ``time_s`` (time of success, or the limit),
    ``final_pos_error``, ``final_ori_error`` (at success, or at the end), ``contact`` (counted obstacle contact
    before the end of the episode), and the trajectory of episode 0 (``robot`` / ``object`` ``(N, 3)``) with the
    per-step eta and beta of its controller.
    """
    episodes = PushEpisodes(case, controller, real, start, max_time_s)
    while episodes.step():
        pass
    return episodes.result()


def _pose_row(state: TensorDict) -> np.ndarray:
    return np.concatenate(
        [
            state["robot_pos"].numpy(),
            state["robot_yaw"].numpy(),
            state["object_pos"].numpy(),
            state["object_yaw"].numpy(),
        ]
    )


def summarise(result: dict, case: PushCase) -> dict:
    """Metrics of one case: ``success_rate``, ``time_s`` (mean over successes), ``final_pos_error``,
    ``final_ori_error`` (means over episodes; NaN orientation for the sphere), ``contact_rate``."""
    success = result["success"]
    times = result["time_s"][success]
    return {
        "success_rate": float(success.float().mean()),
        "time_s": float(times.mean()) if len(times) else math.nan,
        "final_pos_error": float(result["final_pos_error"].mean()),
        "final_ori_error": float(result["final_ori_error"].mean()) if case.orientation_matters else math.nan,
        "contact_rate": float(result["contact"].float().mean()),
    }


def push_figures(out, case: PushCase, result: dict, title: str) -> None:
    """Trajectory PNG, eta/beta PNG and GIF of episode 0 of ``case`` into ``out``."""
    from matplotlib.figure import Figure

    from tasks._figures import trajectory_figure, trajectory_gif

    rows = result["trajectory"]
    circles = np.asarray(case.circles, dtype=float).reshape(-1, 3)
    boxes = np.asarray(case.boxes, dtype=float).reshape(-1, 5)
    size = case.object_size if case.object_shape == "box" else (case.object_size[0],)
    common = dict(
        robot_radius=0.25,
        circles=circles,
        boxes=boxes,
        limits=case.limits,
        goal=np.asarray(case.goal),
        obj=rows[:, 3:6],
        object_shape=case.object_shape,
        object_size=size,
    )
    trajectory_figure(out / f"trajectory_{case.name}.png", rows[:, :3], title=title, **common)
    trajectory_gif(out / f"run_{case.name}.gif", rows[:, :3], **common)
    fig = Figure(figsize=(5, 4))
    axes = fig.subplots(2, 1, sharex=True)
    axes[0].plot(result["eta"])
    axes[0].set_ylabel("eta")
    axes[1].semilogy(result["beta"])
    axes[1].set_ylabel("beta")
    axes[1].set_xlabel("control step")
    fig.tight_layout()
    fig.savefig(out / f"temperature_{case.name}.png", dpi=100)
