"""The five unweighted terms of the thesis push cost for every rollout step in one Warp launch.

For each problem b, sample k and step t of a rollout (positions ``p_R``, ``p_O``, object yaw ``psi_O``,
contact forces ``F`` ``(C,)`` per step) and the goal of problem b (``p_G``, ``psi_G``; an alignment goal
``p_A``, the same point in the push cost) the kernel writes ``phi[b, k, t]`` ``(5,)``::

    phi_0 = ||p_R - p_O||                                       robot to object
    phi_1 = ||p_G - p_O||                                       object to goal
    phi_2 = |wrap_n(psi_O - psi_G)|,  wrap_n(a) = ((a + pi/n) mod 2pi/n) - pi/n     (n-fold symmetry)
    phi_3 = cos(alpha) + 1,  cos(alpha) = (p_R - p_O).(p_A - p_O) / (||p_R - p_O|| ||p_A - p_O|| + 1e-9)
    phi_4 = sum_{c in groups} |F_c|                             obstacle contact

(the definitions of the torch terms in :mod:`aiflow.mppi.costs.push`; ``mod`` has the sign of the divisor, as
``torch.remainder``).
Non-finite rollout entries give non-finite terms, as in the torch terms: MPPI reads a non-finite cost as an
infeasible sample.

Data-oriented split: :class:`PushTermsModel` holds what is fixed while a batch of rollouts is scored (goals,
symmetry n, the counted contact groups); the rollout arrays are the state; :func:`push_terms` is the pure
evaluation. Inputs are read zero-copy from torch (``wp.from_torch`` of the possibly strided state views of a
rollout); each launch (the terms, or the weighted step costs) is recorded once per model and replayed with the
per-call arrays (rollout, goals, weights) swapped in.
"""

from __future__ import annotations

import math

import torch
import warp as wp

from physics.replay import RecordedLaunch, array_descriptor
from physics.simulator import _torch_device

NUM_PUSH_TERMS = 5
ALIGNMENT_EPS = 1.0e-9


@wp.func
def wrap_symmetric(angle: float, period: float) -> float:
    """``((angle + period / 2) mod period) - period / 2`` with a floored modulo (as ``torch.remainder``)."""
    shifted = angle + 0.5 * period
    return shifted - period * wp.floor(shifted / period) - 0.5 * period


@wp.func
def push_terms_of(
    robot_x: float,
    robot_y: float,
    object_x: float,
    object_y: float,
    object_yaw: float,
    force: float,
    goal: wp.vec2,
    alignment: wp.vec2,
    psi_goal: float,
    period: float,
):
    """The five terms (module docstring) of one step from its positions, object yaw and the summed counted contact
    force ``phi_4``."""
    rx = robot_x - object_x
    ry = robot_y - object_y
    to_robot = wp.sqrt(rx * rx + ry * ry)
    dx = goal[0] - object_x
    dy = goal[1] - object_y
    to_goal = wp.sqrt(dx * dx + dy * dy)
    orientation = wp.abs(wrap_symmetric(object_yaw - psi_goal, period))
    ux = alignment[0] - object_x
    uy = alignment[1] - object_y
    cosine = (rx * ux + ry * uy) / (to_robot * wp.sqrt(ux * ux + uy * uy) + ALIGNMENT_EPS)
    return to_robot, to_goal, orientation, cosine + 1.0, force


@wp.func
def weighted_push_terms(
    weights: wp.array2d(dtype=float), r: int, phi_0: float, phi_1: float, phi_2: float, phi_3: float, phi_4: float
) -> float:
    """``c = sum_i w_i phi_i`` with the weights of row r."""
    return (
        weights[r, 0] * phi_0 + weights[r, 1] * phi_1 + weights[r, 2] * phi_2 + weights[r, 3] * phi_3
        + weights[r, 4] * phi_4
    )  # fmt: skip


@wp.func
def _push_terms_at(
    robot_pos: wp.array4d(dtype=float),
    object_pos: wp.array4d(dtype=float),
    object_yaw: wp.array4d(dtype=float),
    contact_forces: wp.array4d(dtype=float),
    groups: wp.array(dtype=int),
    b: int,
    k: int,
    t: int,
    goal: wp.vec2,
    alignment: wp.vec2,
    psi_goal: float,
    period: float,
):
    """The five terms (module docstring) of step t of sample k of problem b."""
    force = float(0.0)  # noqa: UP018 (a Warp dynamic variable)
    for i in range(groups.shape[0]):
        force += wp.abs(contact_forces[b, k, t, groups[i]])
    return push_terms_of(
        robot_pos[b, k, t, 0], robot_pos[b, k, t, 1], object_pos[b, k, t, 0], object_pos[b, k, t, 1],
        object_yaw[b, k, t, 0], force, goal, alignment, psi_goal, period,
    )  # fmt: skip


@wp.kernel(enable_backward=False)
def push_terms_kernel(
    robot_pos: wp.array4d(dtype=float),
    object_pos: wp.array4d(dtype=float),
    object_yaw: wp.array4d(dtype=float),
    contact_forces: wp.array4d(dtype=float),
    goal_pos: wp.array2d(dtype=float),
    alignment_goal: wp.array2d(dtype=float),
    goal_yaw: wp.array(dtype=float),
    groups: wp.array(dtype=int),
    period: float,
    terms: wp.array4d(dtype=float),
):
    """Thread ``(b, k)``: the five terms (module docstring) of every step t of sample k of problem b."""
    b, k = wp.tid()
    g = wp.min(b, goal_pos.shape[0] - 1)  # one goal row shared by all problems, or one per problem
    a = wp.min(b, alignment_goal.shape[0] - 1)
    goal = wp.vec2(goal_pos[g, 0], goal_pos[g, 1])
    alignment = wp.vec2(alignment_goal[a, 0], alignment_goal[a, 1])
    psi_goal = goal_yaw[wp.min(b, goal_yaw.shape[0] - 1)]
    for t in range(robot_pos.shape[2]):
        phi_0, phi_1, phi_2, phi_3, phi_4 = _push_terms_at(
            robot_pos, object_pos, object_yaw, contact_forces, groups, b, k, t, goal, alignment, psi_goal, period
        )
        terms[b, k, t, 0] = phi_0
        terms[b, k, t, 1] = phi_1
        terms[b, k, t, 2] = phi_2
        terms[b, k, t, 3] = phi_3
        terms[b, k, t, 4] = phi_4


@wp.kernel(enable_backward=False)
def push_cost_kernel(
    robot_pos: wp.array4d(dtype=float),
    object_pos: wp.array4d(dtype=float),
    object_yaw: wp.array4d(dtype=float),
    contact_forces: wp.array4d(dtype=float),
    goal_pos: wp.array2d(dtype=float),
    alignment_goal: wp.array2d(dtype=float),
    goal_yaw: wp.array(dtype=float),
    groups: wp.array(dtype=int),
    period: float,
    weights: wp.array2d(dtype=float),
    costs: wp.array3d(dtype=float),
):
    """Thread ``(b, k)``: the step costs ``c = sum_i w_i phi_i`` of sample k of problem b, with the weights of row
    ``min(b, rows - 1)`` (one row shared, or one per problem)."""
    b, k = wp.tid()
    g = wp.min(b, goal_pos.shape[0] - 1)
    a = wp.min(b, alignment_goal.shape[0] - 1)
    r = wp.min(b, weights.shape[0] - 1)
    goal = wp.vec2(goal_pos[g, 0], goal_pos[g, 1])
    alignment = wp.vec2(alignment_goal[a, 0], alignment_goal[a, 1])
    psi_goal = goal_yaw[wp.min(b, goal_yaw.shape[0] - 1)]
    for t in range(robot_pos.shape[2]):
        phi_0, phi_1, phi_2, phi_3, phi_4 = _push_terms_at(
            robot_pos, object_pos, object_yaw, contact_forces, groups, b, k, t, goal, alignment, psi_goal, period
        )
        costs[b, k, t] = weighted_push_terms(weights, r, phi_0, phi_1, phi_2, phi_3, phi_4)


@wp.struct
class PushStepCostParameters:
    """What ``push_rollout_step_cost`` reads: the goal rows, the counted contact groups, the symmetry period and
    the weight rows of ``push_cost_kernel`` (1 row shared or one per problem), and K, the samples per problem
    (world w of a rollout of ``B K`` worlds is sample ``w mod K`` of problem ``w // K``)."""

    goal_pos: wp.array2d(dtype=float)
    alignment_goal: wp.array2d(dtype=float)
    goal_yaw: wp.array(dtype=float)
    groups: wp.array(dtype=int)
    period: float
    weights: wp.array2d(dtype=float)
    samples: int


@wp.func
def push_rollout_step_cost(
    p: PushStepCostParameters,
    world: int,
    t: int,
    robot: wp.vec3,
    robot_vel: wp.vec3,
    obj: wp.vec3,
    object_vel: wp.vec3,
    contact: wp.vec2,
    control: wp.vec3,
) -> float:
    """The step cost ``c = sum_i w_i phi_i`` of ``push_cost_kernel`` inside a planar-push rollout
    (:func:`physics.planar_push.costed_rollout_kernel`'s signature: poses ``(x, y, yaw)`` after step t of world
    ``world``, its contact forces ``(2,)``): the same terms and the same arithmetic, hence the same value."""
    b = world // p.samples
    g = wp.min(b, p.goal_pos.shape[0] - 1)
    a = wp.min(b, p.alignment_goal.shape[0] - 1)
    r = wp.min(b, p.weights.shape[0] - 1)
    goal = wp.vec2(p.goal_pos[g, 0], p.goal_pos[g, 1])
    alignment = wp.vec2(p.alignment_goal[a, 0], p.alignment_goal[a, 1])
    psi_goal = p.goal_yaw[wp.min(b, p.goal_yaw.shape[0] - 1)]
    force = float(0.0)  # noqa: UP018 (a Warp dynamic variable)
    for i in range(p.groups.shape[0]):
        force += wp.abs(contact[p.groups[i]])
    phi_0, phi_1, phi_2, phi_3, phi_4 = push_terms_of(
        robot[0], robot[1], obj[0], obj[1], obj[2], force, goal, alignment, psi_goal, p.period
    )
    return weighted_push_terms(p.weights, r, phi_0, phi_1, phi_2, phi_3, phi_4)


def _goal_rows(value, width: int, name: str, device: torch.device) -> torch.Tensor:
    """``(R, width)`` float32 rows (R = 1 shared, or one per problem) from ``(width,)`` or ``(R, width)``."""
    rows = torch.as_tensor(value, dtype=torch.float32, device=device)
    if width == 1 and rows.ndim <= 1:
        rows = rows.reshape(-1, 1)
    elif rows.ndim == 1:
        rows = rows[None]
    if rows.ndim != 2 or rows.shape[1] != width or rows.shape[0] < 1:
        shapes = "() or (B,)" if width == 1 else f"({width},) or (B, {width})"
        raise ValueError(f"{name}: expected shape {shapes}, got {tuple(torch.as_tensor(value).shape)}")
    if not bool(torch.isfinite(rows).all()):
        raise ValueError(f"{name}: contains NaN or inf")
    return rows.contiguous()


class PushTermsModel:
    """What stays fixed while rollouts are scored: goals, symmetry and the counted contact groups.

    Parameters
    ----------
    goal_pos : ``(2,)`` or ``(B, 2)`` goal position ``p_G`` (one row per problem, or shared).
    goal_yaw : ``()`` or ``(B,)`` goal yaw ``psi_G`` (rad).
    symmetry : n >= 1, the object's rotational symmetry (4 for a square box, 1: none).
    contact_groups : indices of the contact-force groups summed by ``phi_4`` (e.g. ``(0, 1)``).
    alignment_goal : ``(2,)`` or ``(B, 2)`` point ``p_A`` of the alignment term (default ``goal_pos``).
    device : Warp device of the rollouts.
    """

    def __init__(
        self,
        goal_pos,
        goal_yaw,
        symmetry: int = 1,
        contact_groups: tuple[int, ...] = (0, 1),
        alignment_goal=None,
        device: str = "cpu",
    ) -> None:
        if not isinstance(symmetry, int) or symmetry < 1:
            raise ValueError(f"symmetry: expected an int >= 1, got {symmetry!r}")
        groups = tuple(contact_groups)
        if any(not isinstance(g, int) or g < 0 for g in groups):
            raise ValueError(f"contact_groups: expected non-negative ints, got {contact_groups!r}")
        self.device = str(wp.get_device(device))
        self.torch_device = _torch_device(self.device)
        self.symmetry, self.contact_groups = symmetry, groups
        self.period = 2 * math.pi / symmetry
        self._groups = torch.tensor(groups, dtype=torch.int32, device=self.torch_device)
        self._groups_ctype = wp.from_torch(self._groups, dtype=wp.int32, return_ctype=True)
        self._recorded_launches: dict[bool, RecordedLaunch] = {}  # the terms' launch and the weighted one
        self.set_goal(goal_pos, goal_yaw, alignment_goal)

    def set_goal(self, goal_pos, goal_yaw, alignment_goal=None) -> None:
        """Replace the goals (shapes as in the constructor)."""
        self.goal_pos = _goal_rows(goal_pos, 2, "goal_pos", self.torch_device)
        self.goal_yaw = _goal_rows(goal_yaw, 1, "goal_yaw", self.torch_device)[:, 0].contiguous()
        self.alignment_goal = (
            self.goal_pos
            if alignment_goal is None
            else _goal_rows(alignment_goal, 2, "alignment_goal", self.torch_device)
        )
        self._goal_ctypes = tuple(
            wp.from_torch(x, return_ctype=True) for x in (self.goal_pos, self.alignment_goal, self.goal_yaw)
        )

    @property
    def num_problems(self) -> int:
        """Rows of the goals: 1 (shared) or B."""
        return max(self.goal_pos.shape[0], self.alignment_goal.shape[0], self.goal_yaw.shape[0])


#: the name the cost modules import (:func:`physics.replay.array_descriptor`)
float_array = array_descriptor


def _check(name: str, value: torch.Tensor, shape: tuple[int, ...], device: torch.device) -> None:
    if not isinstance(value, torch.Tensor) or value.dtype != torch.float32 or value.device != device:
        raise ValueError(f"{name}: expected a float32 tensor on {device}, got {getattr(value, 'dtype', type(value))}")
    if tuple(value.shape) != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {tuple(value.shape)}")


def _check_rollout(robot_pos, object_pos, object_yaw, contact_forces, device=None):
    """The rollout views of :func:`push_terms` checked (float32 on ``device``, default ``robot_pos``'s, shapes
    ``(B, K, T, .)``); returns ``(B, K, T)``, the groups ``C`` and ``object_yaw`` as ``(B, K, T, 1)``."""
    if not isinstance(robot_pos, torch.Tensor) or robot_pos.ndim != 4:
        raise ValueError(f"robot_pos: expected a (B, K, T, 2) tensor, got {getattr(robot_pos, 'shape', robot_pos)}")
    batch, samples, horizon, _ = robot_pos.shape
    device = robot_pos.device if device is None else device
    if isinstance(object_yaw, torch.Tensor) and object_yaw.ndim == 3:
        object_yaw = object_yaw[..., None]
    _check("robot_pos", robot_pos, (batch, samples, horizon, 2), device)
    _check("object_pos", object_pos, (batch, samples, horizon, 2), device)
    _check("object_yaw", object_yaw, (batch, samples, horizon, 1), device)
    if not isinstance(contact_forces, torch.Tensor) or contact_forces.ndim != 4:
        raise ValueError("contact_forces: expected a (B, K, T, C) tensor")
    groups = contact_forces.shape[-1]
    _check("contact_forces", contact_forces, (batch, samples, horizon, groups), device)
    return (batch, samples, horizon), groups, object_yaw


def _check_model(model: PushTermsModel, groups: int, batch: int) -> None:
    """``model``'s goals and contact groups fit a rollout of ``batch`` problems with ``groups`` contact groups."""
    if model.contact_groups and max(model.contact_groups) >= groups:
        raise ValueError(f"contact_forces: has {groups} groups, the model counts groups {model.contact_groups}")
    if model.num_problems not in (1, batch):
        raise ValueError(f"goals have {model.num_problems} rows, expected 1 or B={batch}")


def _launch_inputs(arrays: tuple, model: PushTermsModel, weights: torch.Tensor | None) -> list:
    """The push kernels' inputs for recording a launch: the rollout's arrays, ``model``'s goals, groups and
    period, and (the weighted kernel) the weights."""
    inputs = [wp.from_torch(x.detach()) for x in arrays]
    inputs += [wp.from_torch(x) for x in (model.goal_pos, model.alignment_goal, model.goal_yaw)]
    inputs += [wp.from_torch(model._groups, dtype=wp.int32), model.period]
    return inputs + ([] if weights is None else [wp.from_torch(weights)])


def push_terms(
    model: PushTermsModel,
    robot_pos: torch.Tensor,
    object_pos: torch.Tensor,
    object_yaw: torch.Tensor,
    contact_forces: torch.Tensor,
    weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """The five push terms ``phi`` ``(B, K, T, 5)`` (module docstring) in one launch, or with ``weights`` the step
    costs ``c = sum_i w_i phi_i`` ``(B, K, T)`` (the terms are then never stored).

    Parameters
    ----------
    model : goals (``(1, .)`` shared or ``(B, .)`` rows), symmetry, contact groups.
    robot_pos, object_pos : ``(B, K, T, 2)`` float32 (views with any strides, e.g. of a rollout's rows).
    object_yaw : ``(B, K, T, 1)`` or ``(B, K, T)``.
    contact_forces : ``(B, K, T, C)`` with every counted group ``< C``.
    weights : ``(5,)``, ``(1, 5)`` or ``(B, 5)`` float32 weights w, or None for the terms.
    """
    device = model.torch_device
    (batch, samples, horizon), groups, object_yaw = _check_rollout(
        robot_pos, object_pos, object_yaw, contact_forces, device
    )
    _check_model(model, groups, batch)
    if weights is not None:
        weights = weights.reshape(-1, NUM_PUSH_TERMS) if weights.ndim == 1 else weights
        _check("weights", weights, (weights.shape[0], NUM_PUSH_TERMS), device)
        if weights.shape[0] not in (1, batch):
            raise ValueError(f"weights: expected 1 or B={batch} rows, got {weights.shape[0]}")
        weights = weights.detach().contiguous()
        out = torch.empty(batch, samples, horizon, device=device)
    else:
        out = torch.empty(batch, samples, horizon, NUM_PUSH_TERMS, device=device)
    if batch * samples == 0:
        return out
    arrays = (robot_pos, object_pos, object_yaw, contact_forces)
    weighted = weights is not None
    launch = model._recorded_launches.get(weighted)
    if launch is None:
        kernel = push_cost_kernel if weighted else push_terms_kernel
        launch = model._recorded_launches[weighted] = RecordedLaunch(
            kernel, (batch, samples), _launch_inputs(arrays, model, weights), [wp.from_torch(out)], model.device
        )
    launch.set_dim((batch, samples))
    launch.set_arrays(0, [*(array_descriptor(x) for x in arrays), *model._goal_ctypes, model._groups_ctype])
    launch.set_scalars(8, (model.period,))
    launch.set_arrays(9, (array_descriptor(weights), array_descriptor(out)) if weighted else (array_descriptor(out),))
    launch.run(device)
    return out


class BoundPushCost:
    """The weighted launch of :func:`push_terms` bound to one rollout whose buffers persist between calls (the
    recorded evaluation's, :mod:`aiflow.mppi.recorded_evaluation`): the rollout's arrays are validated and bound
    once, so that a call sets only the goals (when the model replaced them), the weights and a fresh output. The
    same kernel and arguments as ``push_terms(model, ..., weights)``, hence the same step costs.

    Parameters
    ----------
    robot_pos, object_pos, object_yaw, contact_forces : the rollout's views, as for :func:`push_terms` (they must
        keep their storage: the launch reads them where they are at binding).
    """

    def __init__(
        self,
        robot_pos: torch.Tensor,
        object_pos: torch.Tensor,
        object_yaw: torch.Tensor,
        contact_forces: torch.Tensor,
    ) -> None:
        self.shape, self.groups, object_yaw = _check_rollout(robot_pos, object_pos, object_yaw, contact_forces)
        self.torch_device = robot_pos.device
        self._arrays = (robot_pos, object_pos, object_yaw, contact_forces)  # kept alive with the launch
        self._launch: RecordedLaunch | None = None
        self._model: PushTermsModel | None = None
        self._goals = None
        self._weights = None  # (address, shape, strides) of the weights the launch reads

    def __call__(self, model: PushTermsModel, weights: torch.Tensor) -> torch.Tensor:
        """The step costs ``c = sum_i w_i phi_i`` ``(B, K, T)`` of the bound rollout for the goals of ``model``
        and float32 ``weights`` ``(5,)``, ``(1, 5)`` or ``(B, 5)``."""
        batch, samples, horizon = self.shape
        device = self.torch_device
        if model is not self._model:
            if model.torch_device != device:
                raise ValueError(f"model: expected the rollout's device {device}, got {model.torch_device}")
            _check_model(model, self.groups, batch)
            self._model, self._goals = model, None
            if self._launch is None:
                out = torch.empty(batch, samples, horizon, device=device)
                inputs = _launch_inputs(self._arrays, model, torch.zeros(1, NUM_PUSH_TERMS, device=device))
                self._launch = RecordedLaunch(push_cost_kernel, (batch, samples), inputs, [wp.from_torch(out)],
                                              model.device)  # fmt: skip
                self._launch.set_arrays(0, [array_descriptor(x) for x in self._arrays])
            self._launch.set_arrays(7, (model._groups_ctype,))
            self._launch.set_scalars(8, (model.period,))
        if model._goal_ctypes is not self._goals:  # set_goal made new goal rows
            if model.num_problems not in (1, batch):
                raise ValueError(f"goals have {model.num_problems} rows, expected 1 or B={batch}")
            self._launch.set_arrays(4, model._goal_ctypes)
            self._goals = model._goal_ctypes
        if weights.ndim == 1:
            weights = weights.view(1, -1)
        if not (weights.ndim == 2 and weights.shape[1] == NUM_PUSH_TERMS and weights.shape[0] in (1, batch)
                and weights.dtype == torch.float32 and weights.device == device):  # fmt: skip
            raise ValueError(f"weights: expected float32 (5,), (1, 5) or (B={batch}, 5) on {device}, got "
                             f"{weights.dtype} {tuple(weights.shape)}")  # fmt: skip
        out = torch.empty(batch, samples, horizon, device=device)
        where = (weights.data_ptr(), weights.shape, weights.stride())
        if where != self._weights:  # the weights' descriptor only where their tensor moved (the caller keeps it)
            self._launch.set_arrays(9, (array_descriptor(weights),))
            self._weights = where
        self._launch.set_arrays(10, (array_descriptor(out),))
        self._launch.run(device)
        return out
