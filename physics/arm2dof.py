"""Batched 2-DOF planar arm in torch (differentiable), with encoders, velocity sensors, a distorted camera,
injectable sensor faults and blocking collisions.

Dynamics (angles from the horizontal, joint 2 relative to link 1):

    u = M(q) qdd + C(q, qd) qd + D qd + G(q),
    M11 = I1 + I2 + m1 lg1^2 + m2 (l1^2 + lg2^2 + 2 l1 lg2 cos q2),  M12 = I2 + m2 (lg2^2 + l1 lg2 cos q2),
    M22 = I2 + m2 lg2^2,  h = m2 l1 lg2 sin q2,
    C qd = (-h (2 qd1 qd2 + qd2^2), h qd1^2),
    G = ((m1 lg1 + m2 l1) g cos q1 + m2 lg2 g cos(q1 + q2), m2 lg2 g cos(q1 + q2)).

Integrated with semi-implicit Euler on ``substeps`` sub-steps of each control period. Defaults are the authors'
parameters (Pezzato et al.'s 2-DOF arm). Follows the Newton/Warp split: :class:`ArmModel` (parameters),
:class:`ArmState` (what changes), :meth:`TwoLinkArm.integrate` is a pure function of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict

from physics.protocol import ControlSpec, Randomisation, Rollout, Simulator, StateSpec, Step, check_finite


@dataclass
class ArmModel:
    """Parameters of the two-link arm; each a float or a ``(B,)`` tensor (randomised per world)."""

    inertia1: float | torch.Tensor = 1.0209
    inertia2: float | torch.Tensor = 1.0218
    mass1: float | torch.Tensor = 2.1368
    mass2: float | torch.Tensor = 2.2418
    length1: float | torch.Tensor = 1.0446
    length2: float | torch.Tensor = 1.0111
    com1: float | torch.Tensor = 0.5451
    com2: float | torch.Tensor = 0.5075
    friction1: float | torch.Tensor = 101.519
    friction2: float | torch.Tensor = 103.8566
    gravity: float = 9.81

    def __post_init__(self) -> None:
        for name in ("inertia1", "inertia2", "mass1", "mass2", "length1", "length2", "com1", "com2"):
            value = torch.as_tensor(getattr(self, name))
            if not torch.isfinite(value).all() or (value <= 0).any():
                raise ValueError(f"{name}: expected finite positive values")
        for name in ("friction1", "friction2"):
            value = torch.as_tensor(getattr(self, name))
            if not torch.isfinite(value).all() or (value < 0).any():
                raise ValueError(f"{name}: expected finite non-negative values")


def _describe(value) -> str:
    """``dtype shape`` of a tensor, else its type name (for error messages)."""
    if isinstance(value, torch.Tensor):
        return f"{value.dtype} {tuple(value.shape)}"
    return type(value).__name__


@dataclass
class ArmState:
    """Joint positions ``q`` and velocities ``qd``, each ``(B, 2)``."""

    q: torch.Tensor
    qd: torch.Tensor


class TwoLinkArm(Simulator):
    """Batched simulator of ``num_worlds`` two-link arms, behind the contract of :mod:`physics.protocol` (state
    ``q``, ``qd`` ``(2,)``; controls: joint torques ``(2,)``, unbounded; contact group ``blocking``, the holding
    torque of a blocking collision). :meth:`integrate` is the functional step used by the closed loops of the
    continuous controllers (state in, state out, with an optional blocking mask).

    Parameters
    ----------
    num_worlds : B.
    dt : control period [s].
    substeps : plant steps per control period.
    model : :class:`ArmModel` (authors' parameters by default).
    """

    contact_groups = ("blocking",)
    control_spec = ControlSpec(("tau_1", "tau_2"), (-math.inf,) * 2, (math.inf,) * 2)

    def __init__(
        self,
        num_worlds: int = 1,
        dt: float = 1e-3,
        substeps: int = 1,
        model: ArmModel | None = None,
        device: str = "cpu",
        dtype: torch.dtype = torch.float64,
    ) -> None:
        if not isinstance(num_worlds, int) or num_worlds < 1:
            raise ValueError(f"num_worlds: expected a positive int, got {num_worlds!r}")
        if not dt > 0:
            raise ValueError(f"dt: expected a positive control period, got {dt}")
        if not isinstance(substeps, int) or substeps < 1:
            raise ValueError(f"substeps: expected an int >= 1, got {substeps!r}")
        self.num_worlds, self.dt, self.substeps, self.device, self.dtype = (
            num_worlds,
            float(dt),
            substeps,
            device,
            dtype,
        )
        self.model = model or ArmModel()
        self.state_spec = StateSpec((("q", (2,)), ("qd", (2,))), optional=frozenset({"qd"}), dtype=dtype)
        p = {
            name: torch.as_tensor(getattr(self.model, name), dtype=dtype, device=device).expand(num_worlds)
            for name in (
                "inertia1",
                "inertia2",
                "mass1",
                "mass2",
                "length1",
                "length2",
                "com1",
                "com2",
                "friction1",
                "friction2",
            )
        }
        self._p = p
        self.gravity = float(self.model.gravity)
        self.initial = ArmState(
            torch.zeros(num_worlds, 2, dtype=dtype, device=device),
            torch.zeros(num_worlds, 2, dtype=dtype, device=device),
        )

    # ------------------------------------------------------------------ model terms
    def mass_matrix(self, q: torch.Tensor) -> torch.Tensor:
        """``M(q)`` ``(B, 2, 2)``."""
        p = self._p
        c2 = torch.cos(q[:, 1])
        m22 = p["inertia2"] + p["mass2"] * p["com2"] ** 2
        m12 = m22 + p["mass2"] * p["length1"] * p["com2"] * c2
        m11 = p["inertia1"] + p["mass1"] * p["com1"] ** 2 + p["mass2"] * p["length1"] ** 2 + m22 + 2 * (m12 - m22)
        return torch.stack((torch.stack((m11, m12), -1), torch.stack((m12, m22), -1)), -2)

    def gravity_torque(self, q: torch.Tensor) -> torch.Tensor:
        """``G(q)`` ``(B, 2)``."""
        p, g = self._p, self.gravity
        c12 = torch.cos(q[:, 0] + q[:, 1])
        g2 = p["mass2"] * p["com2"] * g * c12
        g1 = (p["mass1"] * p["com1"] + p["mass2"] * p["length1"]) * g * torch.cos(q[:, 0]) + g2
        return torch.stack((g1, g2), -1)

    def bias_torque(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        """``C(q, qd) qd + D qd + G(q)`` ``(B, 2)``."""
        p = self._p
        h = p["mass2"] * p["length1"] * p["com2"] * torch.sin(q[:, 1])
        coriolis = torch.stack((-h * (2 * qd[:, 0] * qd[:, 1] + qd[:, 1] ** 2), h * qd[:, 0] ** 2), -1)
        friction = torch.stack((p["friction1"], p["friction2"]), -1) * qd
        return coriolis + friction + self.gravity_torque(q)

    def forward_dynamics(self, q: torch.Tensor, qd: torch.Tensor, torque: torch.Tensor) -> torch.Tensor:
        """``qdd = M(q)^-1 (u - C qd - D qd - G)`` ``(B, 2)`` (2x2 inverse in closed form)."""
        mass = self.mass_matrix(q)
        rhs = torque - self.bias_torque(q, qd)
        a, b, d = mass[:, 0, 0], mass[:, 0, 1], mass[:, 1, 1]
        det = a * d - b * b
        return torch.stack(((d * rhs[:, 0] - b * rhs[:, 1]) / det, (a * rhs[:, 1] - b * rhs[:, 0]) / det), -1)

    def end_effector(self, q: torch.Tensor) -> torch.Tensor:
        """Planar end-effector position ``(x, z)`` ``(B, 2)``."""
        p = self._p
        q12 = q[:, 0] + q[:, 1]
        x = p["length1"] * torch.cos(q[:, 0]) + p["length2"] * torch.cos(q12)
        z = p["length1"] * torch.sin(q[:, 0]) + p["length2"] * torch.sin(q12)
        return torch.stack((x, z), -1)

    # ------------------------------------------------------------------ stepping
    def integrate(self, state: ArmState, torque: torch.Tensor, blocked: torch.Tensor | None = None) -> ArmState:
        """Advance ``state`` one control period with ``torque`` ``(B, 2)`` held constant (semi-implicit Euler
        sub-steps ``qd' = qd + h qdd(q, qd, u)``, ``q' = q + h qd'``). Worlds with ``blocked`` ``(B,)`` True are
        held in place by a collision (``q`` unchanged, ``qd = 0``).

        Bad input raises ``ValueError`` before any simulation: a torque that is not a ``(B, 2)`` tensor or has a
        NaN or infinite entry, a state whose ``q`` / ``qd`` are not ``(B, 2)``, a ``blocked`` that is not ``(B,)``
        bool, a non-finite state. A torque of another floating dtype is converted to the state's. A finite torque so
        large that the state leaves the float range raises ``ValueError`` too (the result is never a NaN state)."""
        b = self.num_worlds
        if not isinstance(state, ArmState):
            raise ValueError(f"state: expected an ArmState with q, qd (B={b}, 2), got {type(state).__name__}")
        for name, value in (("state.q", state.q), ("state.qd", state.qd)):
            if not isinstance(value, torch.Tensor) or tuple(value.shape) != (b, 2) or not value.is_floating_point():
                raise ValueError(f"{name}: expected a floating ({b}, 2) tensor, got {_describe(value)}")
            check_finite(name, value)
        if not isinstance(torque, torch.Tensor) or tuple(torque.shape) != (b, 2) or not torque.is_floating_point():
            raise ValueError(f"torque: expected a floating ({b}, 2) tensor, got {_describe(torque)}")
        check_finite("torque", torque)
        if torque.dtype != state.q.dtype:
            torque = torque.to(state.q.dtype)
        if blocked is not None and (
            not isinstance(blocked, torch.Tensor) or blocked.dtype != torch.bool or tuple(blocked.shape) != (b,)
        ):
            raise ValueError(f"blocked: expected a ({b},) bool tensor, got {_describe(blocked)}")
        q, qd = state.q, state.qd
        h = self.dt / self.substeps
        for _ in range(self.substeps):
            qd = qd + h * self.forward_dynamics(q, qd, torque)
            q = q + h * qd
        if blocked is not None:
            held = blocked[:, None]
            q = torch.where(held, state.q, q)
            qd = torch.where(held, torch.zeros_like(qd), qd)
        if not math.isfinite(float(q.detach().sum() + qd.detach().sum())):
            raise ValueError(
                f"torque: the step diverged (non-finite state) with |torque| up to {float(torque.abs().max()):.3g} "
                "N m; expected torques the arm can integrate at this control period"
            )
        return ArmState(q, qd)

    def holding_torque(self, state: ArmState, torque: torch.Tensor) -> torch.Tensor:
        """Generalised force the obstacle exerts to hold a blocked arm still: ``|u - G(q)|`` ``(B,)``."""
        return (torque - self.gravity_torque(state.q)).norm(dim=-1)

    # ------------------------------------------------------------------ contract
    def reset(self, state: TensorDict) -> None:
        """Set every world to ``state['q']`` / ``state['qd']`` (``(2,)`` broadcast or ``(B, 2)``; ``qd``
        defaults to 0)."""
        entries = self.state_spec.validate(state, self.num_worlds, self.device)
        for name, value in entries.items():
            check_finite(f"state[{name!r}]", value)
        self.initial = ArmState(entries["q"].clone(), entries["qd"].clone())

    @property
    def state(self) -> TensorDict:
        """The current state ``{'q', 'qd'}`` (batch ``()`` for one world, ``(B,)`` otherwise)."""
        state = TensorDict({"q": self.initial.q.clone(), "qd": self.initial.qd.clone()}, batch_size=(self.num_worlds,))
        return state[0] if self.num_worlds == 1 else state

    def clone(self, num_worlds: int = 1, randomisation: Randomisation | None = None, seed: int = 0) -> TwoLinkArm:
        """A new simulator with the same :class:`ArmModel` (the arm has no randomised parameters)."""
        if randomisation is not None:
            raise ValueError("randomisation: the two-link arm has no randomisable parameters; expected None")
        return TwoLinkArm(num_worlds, self.dt, self.substeps, self.model, self.device, self.dtype)

    def step(self, control: torch.Tensor) -> Step:
        """Advance every world one control period with the torques ``control`` ``(2,)`` / ``(B, 2)`` and keep the
        result (no blocking: the contact force is zero)."""
        torque = self.check_control(control).to(device=self.device, dtype=self.dtype)
        self.initial = self.integrate(self.initial, torque)
        forces = torch.zeros(self.num_worlds, 1, dtype=self.dtype, device=self.device)
        return Step(self.state, forces[0] if self.num_worlds == 1 else forces)

    def rollout(self, controls: torch.Tensor, blocked: torch.Tensor | None = None) -> Rollout:
        """Apply ``controls`` ``(K, T, 2)`` from the current state without changing it; ``blocked`` ``(K, T)``
        optional. States ``q``, ``qd``, ``end_effector`` ``(K, T, 2)``; contact forces ``(K, T, 1)`` (the
        holding torque when blocked)."""
        controls = self.check_controls(controls).to(device=self.device, dtype=self.dtype)
        if blocked is not None and (
            not isinstance(blocked, torch.Tensor) or blocked.dtype != torch.bool or blocked.shape != controls.shape[:2]
        ):
            raise ValueError(f"blocked: expected a {tuple(controls.shape[:2])} bool tensor, got {_describe(blocked)}")
        state, qs, qds, effectors, forces = self.initial, [], [], [], []
        for t in range(controls.shape[1]):
            held = None if blocked is None else blocked[:, t]
            new = self.integrate(state, controls[:, t], held)
            force = torch.zeros_like(new.q[:, 0])
            if held is not None:
                force = torch.where(held, self.holding_torque(state, controls[:, t]), force)
            qs.append(new.q), qds.append(new.qd), effectors.append(self.end_effector(new.q)), forces.append(force)
            state = new
        q = torch.stack(qs, 1)
        states = TensorDict(
            {"q": q, "qd": torch.stack(qds, 1), "end_effector": torch.stack(effectors, 1)}, batch_size=q.shape[:2]
        )
        return Rollout(states, torch.stack(forces, 1)[..., None])


@dataclass
class SensorFault:
    """A sensor fault: ``kind`` in ``freeze`` (reading held at its value at ``start``), ``bias`` (``+value``),
    ``dropout`` (reading 0) or ``nan``; on ``sensor`` ``'q'``, ``'qd'`` or ``'camera'``, on ``channels`` (None =
    all), from ``start`` to ``stop`` [s], in ``worlds`` ``(B,)`` bool (None = all)."""

    sensor: str
    kind: str
    start: float
    stop: float = math.inf
    value: float = 0.0
    channels: tuple[int, ...] | None = None
    worlds: torch.Tensor | None = None
    _held: torch.Tensor | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.sensor not in ("q", "qd", "camera"):
            raise ValueError(f"sensor: expected 'q', 'qd' or 'camera', got {self.sensor!r}")
        if self.kind not in ("freeze", "bias", "dropout", "nan"):
            raise ValueError(f"kind: expected 'freeze', 'bias', 'dropout' or 'nan', got {self.kind!r}")
        if not self.stop > self.start:
            raise ValueError(f"stop: expected > start ({self.start}), got {self.stop}")


class ArmSensors:
    """Encoders, velocity sensors and a camera with barrel distortion, all with Gaussian noise.

    Camera: ``y_v = c + (p - c)(1 + k1 |p - c|^2 / r0^2) + N(0, sigma_v^2)`` with ``p`` the end effector ``(x, z)``
    (``k1 < 0``: barrel distortion). Noise: ``sigma_q = sigma_qd = 0.001``, ``sigma_v = 0.01`` by default.
    """

    def __init__(
        self,
        noise_position: float = 1e-3,
        noise_velocity: float = 1e-3,
        noise_camera: float = 1e-2,
        distortion: float = -0.05,
        camera_center: tuple[float, float] = (0.0, 0.0),
        camera_radius: float = 2.0,
        faults: list[SensorFault] | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        for name, value in (
            ("noise_position", noise_position),
            ("noise_velocity", noise_velocity),
            ("noise_camera", noise_camera),
        ):
            if not value >= 0:
                raise ValueError(f"{name}: expected a non-negative standard deviation, got {value}")
        if not camera_radius > 0:
            raise ValueError(f"camera_radius: expected > 0, got {camera_radius}")
        self.noise = {"q": noise_position, "qd": noise_velocity, "camera": noise_camera}
        self.distortion, self.camera_center, self.camera_radius = distortion, camera_center, camera_radius
        self.faults = list(faults or [])
        self.generator = generator

    def camera(self, arm: TwoLinkArm, q: torch.Tensor) -> torch.Tensor:
        """Noise-free distorted camera reading ``(B, 2)`` of joint positions ``q`` ``(B, 2)``."""
        center = torch.as_tensor(self.camera_center, dtype=q.dtype, device=q.device)
        offset = arm.end_effector(q) - center
        radius2 = offset.square().sum(-1, keepdim=True) / self.camera_radius**2
        return center + offset * (1 + self.distortion * radius2)

    def read(self, arm: TwoLinkArm, state: ArmState, time: float) -> TensorDict:
        """Noisy readings ``{'q', 'qd', 'camera'}`` ``(B, 2)`` each at ``time`` [s], with the active faults."""
        clean = {"q": state.q, "qd": state.qd, "camera": self.camera(arm, state.q)}
        readings = {}
        for name, value in clean.items():
            sigma = self.noise[name]
            noise = torch.randn(value.shape, dtype=value.dtype, device=value.device, generator=self.generator)
            readings[name] = value + sigma * noise
        for fault in self.faults:
            if not fault.start <= time < fault.stop:
                continue
            value = readings[fault.sensor]
            channels = torch.zeros(value.shape[1], dtype=torch.bool, device=value.device)
            channels[list(fault.channels) if fault.channels is not None else slice(None)] = True
            worlds = (
                torch.ones(value.shape[0], dtype=torch.bool, device=value.device)
                if fault.worlds is None
                else fault.worlds
            )
            where = worlds[:, None] & channels[None, :]
            if fault.kind == "freeze":
                if fault._held is None:
                    fault._held = value.detach().clone()
                faulty = fault._held
            elif fault.kind == "bias":
                faulty = value + fault.value
            elif fault.kind == "dropout":
                faulty = torch.zeros_like(value)
            else:
                faulty = torch.full_like(value, math.nan)
            readings[fault.sensor] = torch.where(where, faulty, value)
        return TensorDict(readings, batch_size=[state.q.shape[0]])


@dataclass
class BlockingCollision:
    """An obstacle that holds the arm still from ``start`` for ``duration`` [s]; each ``(B,)`` tensors."""

    start: torch.Tensor
    duration: torch.Tensor

    def blocked(self, time: float) -> torch.Tensor:
        """``(B,)`` bool: whether each world is blocked at ``time``."""
        return (self.start <= time) & (time < self.start + self.duration)
