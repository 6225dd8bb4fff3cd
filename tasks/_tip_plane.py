"""The arm-push's tip-plane control law: a joint-velocity command is replaced by the joint velocities that give
the stick's tip the command's own x-y velocity and yaw rate, no vertical velocity and no roll or pitch rate, with a
feedback back onto the push plane. The tip's height and the stick's tilt become constraints of the action space
instead of costs: a soft tip-height cost let MPPI raise the tip 4-9 cm while it pushed, which met the box above
its centre and tipped it (docs/experiments/arm-push.md); a four times stronger weight pushed worse.

For joints ``q`` (n of them), the tip's point ``p(q)``, the tool axis ``a(q)`` (the end link's z axis) and the
geometric Jacobian ``J = [J_v; J_w]`` ``(6, n)`` of the tip's point, the command ``u`` gives the twist::

    w = [(J u)_vx, (J u)_vy, k (h - p_z), k (a x (-e_z))_x, k (a x (-e_z))_y, (J u)_wz]

(``a x (-e_z)`` is the angular velocity direction that turns the axis back to pointing down, ``k`` a gain), and
the joint velocities are its damped least-squares solution, scaled uniformly into the joint speed limit (not
clipped joint by joint, which would turn the tip's velocity out of the plane)::

    u' = J^T (J J^T + lambda^2 I)^-1 w,   u'' = u' min(1, qd_max / max_i |u'_i|)

The minimum-norm solution also drops the arm's self-motion, which moves the tip not at all: a command's only
effect is its tip's planar twist, so no part of an MPPI plan is free of cost and left to drift (the plan is passed
through the law as well, :class:`tasks.arm_push.Pushes`).

The arm is kinematic (the command is tracked exactly, the Warp kernel ``physics.newton.kernels.integrate_joints``),
so its joints over a rollout depend on the commands alone, not on the object: a whole rollout's commands
``(N, T, n)`` are mapped from the start joints at once, ``q_{t+1} = clip(q_t + dt u''_t, q_min, q_max)``,
batched over the ``N`` worlds with a loop over the ``T`` steps only. The same law runs in the planning worlds
and the real ones (:meth:`physics.newton.worlds.NewtonWorlds.set_control_law`), so the planner predicts what the
arm does.

Forward kinematics here is the serial chain of :class:`physics.newton.kinematics.ArmKinematics` written out in
float32 torch (a Rodrigues rotation per revolute joint, the constant 3 x 3 products as their few non-zero terms),
several times cheaper than the general chain's Jacobian for the planner's 10 000 worlds; a test compares both.
"""

from __future__ import annotations

import math

import torch


def _skew(axis: torch.Tensor) -> torch.Tensor:
    """The cross-product matrix ``K`` ``(3, 3)`` of ``axis`` ``(3,)``: ``K v = axis x v``."""
    x, y, z = axis.tolist()
    return torch.tensor([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _sparse(matrix: torch.Tensor) -> list[list[tuple[int, float]]]:
    """The non-zero entries ``(i, M_ij)`` of each column ``j`` of a constant ``M`` ``(3, 3)``."""
    return [[(i, float(matrix[i, j])) for i in range(3) if float(matrix[i, j]) != 0.0] for j in range(3)]


def _combine(columns: list[torch.Tensor], entries: list[tuple[int, float]]) -> torch.Tensor:
    """``sum_i M_ij c_i`` ``(N, 3)`` over the non-zero ``entries`` of one column of ``M``."""
    if not entries:
        return torch.zeros_like(columns[0])
    total = None
    for i, value in entries:
        term = columns[i] if value == 1.0 else (-columns[i] if value == -1.0 else value * columns[i])
        total = term if total is None else total + term
    return total


def _times(columns: list[torch.Tensor], sparse: list[list[tuple[int, float]]]) -> list[torch.Tensor]:
    """The columns ``(N, 3)`` each of ``R M`` for the columns of ``R`` and a constant ``M`` given by
    :func:`_sparse` (the chain's offsets are signed permutations, a joint's ``K`` has two entries a column): a
    batched 3 x 3 product is a GEMM of inner size 3, several times slower than these few axpys."""
    return [_combine(columns, entries) for entries in sparse]


class TipPlaneLaw:
    """The law of the module docstring for the arm of ``kinematics`` (an
    :class:`physics.newton.kinematics.ArmKinematics`): the plane at ``height`` [m], the control period ``dt``
    [s], the joint speed limit ``max_joint_speed`` [rad/s], the feedback gain ``gain`` [1/s] (default half the
    error per control period) and the damping ``damping`` of the projection; its tensors live on ``device`` (the
    worlds' joints and commands must be there too)."""

    def __init__(self, kinematics, height: float, dt: float, max_joint_speed: float, gain: float | None = None,
                 damping: float = 1e-3, device: str | torch.device = "cpu"):  # fmt: skip
        for name, value in (("height", height), ("dt", dt), ("max_joint_speed", max_joint_speed)):
            if not math.isfinite(value):
                raise ValueError(f"{name}: expected a finite number, got {value}")
        if dt <= 0 or max_joint_speed <= 0:
            raise ValueError(f"dt, max_joint_speed: expected positive, got {dt}, {max_joint_speed}")
        gain = 0.5 / dt if gain is None else gain
        if not (math.isfinite(gain) and gain >= 0) or not (math.isfinite(damping) and damping >= 0):
            raise ValueError(f"gain, damping: expected finite and >= 0, got {gain}, {damping}")
        joints, links = kinematics.chain.get_joints(), kinematics.chain.get_links()
        if len(links) != len(joints) + 1 or any(joint.joint_type != "revolute" for joint in joints):
            raise ValueError("kinematics: expected a serial chain of revolute joints")

        def matrix(transform) -> tuple[torch.Tensor, torch.Tensor]:
            m = torch.eye(4) if transform is None else transform.get_matrix()[0].float()
            return m[:3, :3].contiguous(), m[:3, 3].contiguous()

        # the chain T = T_0 prod_i (J_i R(a_i, q_i) L_i) as (rotation, translation) pairs, T_0 the root link's
        # offset, J_i the joint's and L_i the child link's; R(a, q) = I + sin q K + (1 - cos q) K^2 (Rodrigues)
        self.root = matrix(links[0].offset)
        self.joint_offsets = [matrix(joint.offset) for joint in joints]
        self.link_offsets = [matrix(link.offset) for link in links[1:]]
        self.axes = [joint.axis.float() / joint.axis.float().norm() for joint in joints]
        # as the sparse products of _times: offsets' rotations, translations (a column each), axes, skews
        self._joint = [(_sparse(r), _sparse(t[:, None].expand(3, 3))[0]) for r, t in self.joint_offsets]
        self._link = [(_sparse(r), _sparse(t[:, None].expand(3, 3))[0]) for r, t in self.link_offsets]
        self._axes = [_sparse(axis[:, None].expand(3, 3))[0] for axis in self.axes]
        self._skews = [_sparse(_skew(axis)) for axis in self.axes]
        self._tip = _sparse(kinematics.offset.float()[:, None].expand(3, 3))[0]
        self.device = torch.device(device)
        moved = lambda pair: tuple(t.to(self.device) for t in pair)  # noqa: E731
        self.root = moved(self.root)
        self.joint_offsets = [moved(pair) for pair in self.joint_offsets]
        self.link_offsets = [moved(pair) for pair in self.link_offsets]
        self.axes = [axis.to(self.device) for axis in self.axes]
        self.base, self.offset = kinematics.base.float().to(self.device), kinematics.offset.float().to(self.device)
        self.lower, self.upper = kinematics.lower.float().to(self.device), kinematics.upper.float().to(self.device)
        self.height, self.dt, self.max_joint_speed = float(height), float(dt), float(max_joint_speed)
        self.gain, self.damping = float(gain), float(damping)

    @property
    def dof(self) -> int:
        """The arm's joint count ``n``."""
        return len(self.axes)

    def frames(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The tip's point ``(N, 3)``, the tool axis ``(N, 3)``, the joints' axes ``(N, 3, n)`` and origins
        ``(N, 3, n)``, all in the world frame, at joints ``q`` ``(N, n)``, float32."""
        q = q.float()
        n = q.shape[0]
        columns = [self.root[0][:, j].expand(n, 3) for j in range(3)]
        position = self.root[1].expand(n, 3)
        sines, cosines = q.sin()[..., None], 1 - q.cos()[..., None]
        origins, axes = [], []
        for i, ((joint_r, joint_t), (link_r, link_t), axis, skew) in enumerate(
            zip(self._joint, self._link, self._axes, self._skews, strict=True)
        ):
            position = position + _combine(columns, joint_t) if joint_t else position
            columns = _times(columns, joint_r)
            origins.append(position)
            axes.append(_combine(columns, axis))
            turned = _times(columns, skew)  # R R(a, q) = R + sin q (R K) + (1 - cos q) (R K) K
            twice = _times(turned, skew)
            columns = [
                c + sines[:, i] * k1 + cosines[:, i] * k2 for c, k1, k2 in zip(columns, turned, twice, strict=True)
            ]
            position = position + _combine(columns, link_t) if link_t else position
            columns = _times(columns, link_r)
        tip = position + _combine(columns, self._tip)
        return self.base + tip, columns[2], torch.stack(axes, -1), torch.stack(origins, -1) + self.base[:, None]

    def jacobian(self, q: torch.Tensor) -> torch.Tensor:
        """The geometric Jacobian of the tip's point ``(N, 6, n)`` (linear rows first) at joints ``q`` ``(N, n)``."""
        return self._jacobian(*self.frames(q))

    @staticmethod
    def _jacobian(tip, axis, axes, origins) -> torch.Tensor:
        lever = tip[..., None] - origins  # (N, 3, n); the columns a_i x (p - o_i), then a_i
        linear = [
            axes[:, 1] * lever[:, 2] - axes[:, 2] * lever[:, 1],
            axes[:, 2] * lever[:, 0] - axes[:, 0] * lever[:, 2],
            axes[:, 0] * lever[:, 1] - axes[:, 1] * lever[:, 0],
        ]
        return torch.cat([torch.stack(linear, dim=1), axes], dim=1)

    def project(self, q: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The command ``u''`` ``(N, n)`` of the module docstring for commands ``u`` ``(N, n)`` at joints ``q``
        ``(N, n)``."""
        tip, axis, _, _ = frames = self.frames(q)
        jacobian = self._jacobian(*frames)  # (N, 6, n)
        twist = (jacobian @ u.float()[..., None])[..., 0]
        # a x (-e_z) = (-a_y, a_x, 0)
        plane = self.gain * torch.stack([self.height - tip[:, 2], -axis[:, 1], axis[:, 0]], dim=-1)
        wanted = torch.cat([twist[:, :2], plane, twist[:, 5:]], dim=-1)
        gram = jacobian @ jacobian.transpose(1, 2) + self.damping**2 * torch.eye(6, device=jacobian.device)
        projected = (jacobian.transpose(1, 2) @ torch.linalg.solve(gram, wanted[..., None]))[..., 0]
        peak = projected.abs().amax(-1, keepdim=True)
        return projected * (self.max_joint_speed / peak.clamp_min(self.max_joint_speed))

    def __call__(self, q: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        """A rollout's commands ``(N, T, n)`` mapped by the law from the start joints ``q`` ``(N, n)`` (the
        joints integrated as the kinematic arm does); float32."""
        if q.dim() != 2 or controls.dim() != 3 or controls.shape[0] != q.shape[0] or q.shape[1] != self.dof \
                or controls.shape[2] != self.dof:  # fmt: skip
            raise ValueError(f"q, controls: expected (N, {self.dof}) and (N, T, {self.dof}), "
                             f"got {tuple(q.shape)} and {tuple(controls.shape)}")  # fmt: skip
        q = q.float()
        out = torch.empty(controls.shape, dtype=torch.float32, device=controls.device)
        for t in range(controls.shape[1]):
            out[:, t] = command = self.project(q, controls[:, t])
            q = torch.minimum(torch.maximum(q + self.dt * command, self.lower), self.upper)
        return out
