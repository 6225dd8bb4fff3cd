"""Batched torque-controlled Franka Emika Panda (7 DOF), simulated with Newton on any Warp device (CPU by default).

Dynamics of every world (fixed base, the joint-space manipulator equation of the URDF ``physics/assets/panda.urdf``:
Franka's DH kinematics, the inertial parameters and viscous friction identified by Gaz et al., RA-L 2019)

    M(q) qdd + C(q, qd) qd + D qd + g(q) = tau + tau_ext,      tau = clip(u + [g(q) if gravity_compensation], tau_max)

with ``D = diag(F_v)`` the joint damping. Newton's :class:`newton.solvers.SolverFeatherstone` integrates it:
it forms the exact joint-space mass matrix ``M(q)`` (composite rigid bodies), the bias forces by RNEA, and solves
``M qdd = ...`` by Cholesky every sub-step, then advances ``qd``, ``q`` by semi-implicit Euler. It is chosen
because it runs on the CPU with no extra dependency (SolverMuJoCo needs the ``mujoco`` / ``mujoco_warp``
packages, not installed), its reduced coordinates keep the chain exactly jointed (no drift) and it takes the torque
input ``Control.joint_f`` directly. ``tests/physics/test_panda.py`` checks it: link frames equal Franka's DH product,
Newton's ``g(q)`` equals the gradient of the potential computed independently with pytorch-kinematics, zero torque
falls under gravity, ``g(q)`` holds the arm still, a batch equals its worlds run one by one. Featherstone does not
apply ``joint_effort_limit``, so the torque limits of the URDF are applied here (clamp) before the torque enters;
joint position limits act as Newton's penalty springs (``joint_limit_ke``/``joint_limit_kd``).
Sub-steps: with the default 2 per 1 ms control period, a 2 s closed-loop sinusoid (PD at 20 rad/s on every joint)
ends within 8e-6 rad of the same run with 16 sub-steps (1 sub-step: 2e-5 rad), i.e. at float32 resolution.

Gravity compensation (option, on by default as on the real robot, where the Franka Control Interface adds it to
every commanded torque): ``g(q)`` from Newton's inverse dynamics :func:`newton.eval_inverse_dynamics_passive`
(``g = dU/dq``, ``U`` the gravitational potential of the model's own links). Forward kinematics and Jacobians
for controllers come from pytorch-kinematics (:meth:`PandaArm.forward_kinematics`, :meth:`PandaArm.jacobian`).

Interaction: :meth:`PandaArm.step` takes an external joint torque ``tau_ext`` ``(B, 7)`` (a push) and a ``hold``
mask ``(B,)`` with ``hold_position`` ``(B, 7)``: held worlds are moved along / held at ``hold_position``, as the
2-DOF plant's blocking collision. The hand is kinematic (it overrides ``q``, ``qd`` after the step, a hand much
stiffer than the controller), so it needs no contact stiffness that could destabilise the explicit integration.

Data-oriented split (as in Newton / Warp): :class:`PandaModel` holds the parameters, the Newton ``Model`` is built
once per simulator (``num_worlds`` replicated worlds), the Newton ``State`` pair holds ``joint_q``/``joint_qd``
(read as zero-copy torch views; :attr:`PandaArm.state` is a float64 snapshot) and the Newton ``Control`` holds
``joint_f``. Warp compiles its kernels once per process (and caches them on disk); a simulator is reused across
episodes with :meth:`PandaArm.reset`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict

from physics.protocol import ControlSpec, Randomisation, Rollout, Simulator, StateSpec, Step, check_finite

#: the state of the contract: joint positions and velocities, reported in float64, kept by Newton in float32
PANDA_STATE_SPEC = StateSpec(
    (("q", (7,)), ("qd", (7,))), optional=frozenset({"qd"}), dtype=torch.float64, storage_dtype=torch.float32
)

PANDA_URDF = Path(__file__).parent / "assets" / "panda.urdf"
#: joint names of the URDF, in chain order
JOINT_NAMES = tuple(f"panda_joint{i}" for i in range(1, 8))
#: a comfortable configuration inside the joint limits (Franka's "ready" pose)
READY = (0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398)


@dataclass
class PandaModel:
    """Parameters of the simulated Panda: the URDF, gravity [m/s^2], the control period ``dt`` [s] and
    ``substeps`` Featherstone steps per period, gravity compensation, sensor noise standard deviations
    ``noise_position`` [rad], ``noise_velocity`` [rad/s]."""

    urdf: str | Path = PANDA_URDF
    gravity: float = 9.81
    dt: float = 1e-3
    substeps: int = 2
    gravity_compensation: bool = True
    noise_position: float = 0.0
    noise_velocity: float = 0.0

    def __post_init__(self) -> None:
        if not Path(self.urdf).is_file():
            raise ValueError(f"urdf: expected an existing URDF file, got {self.urdf!r}")
        if not self.dt > 0:
            raise ValueError(f"dt: expected a positive control period, got {self.dt}")
        if not isinstance(self.substeps, int) or self.substeps < 1:
            raise ValueError(f"substeps: expected an int >= 1, got {self.substeps!r}")
        for name in ("noise_position", "noise_velocity", "gravity"):
            value = getattr(self, name)
            if not (value >= 0 and value < float("inf")):
                raise ValueError(f"{name}: expected a finite non-negative value, got {value}")


def _check_batch(value: torch.Tensor, shape: tuple[int, ...], name: str, boolean: bool = False) -> torch.Tensor:
    """``value`` as a tensor of ``shape``: real numbers (``boolean``: a bool mask), finite; raises ValueError."""
    try:
        value = torch.as_tensor(value)
    except (TypeError, ValueError, RuntimeError) as error:
        raise ValueError(f"{name}: expected a tensor of shape {shape}, got {type(value).__name__}") from error
    if tuple(value.shape) != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {tuple(value.shape)}")
    if boolean != (value.dtype == torch.bool) or value.is_complex():
        raise ValueError(f"{name}: expected {'a bool mask' if boolean else 'real numbers'}, got dtype {value.dtype}")
    if value.is_floating_point() and not torch.isfinite(value).all():
        raise ValueError(f"{name}: expected finite values")
    return value


def _joint_batch(q: torch.Tensor) -> torch.Tensor:
    q = torch.as_tensor(q)
    if q.ndim != 2 or q.shape[1] != 7 or not torch.isfinite(q).all():
        raise ValueError(f"q: expected finite joint positions (B, 7), got {tuple(q.shape)}")
    return q.double()


class PandaArm(Simulator):
    """``num_worlds`` torque-controlled Panda arms in one Newton model (one articulation per world), behind the
    simulator contract of :mod:`physics.protocol` (state ``q``, ``qd`` ``(7,)`` float64; controls: the commanded
    joint torques ``u`` ``(7,)``, bounded by the URDF's effort limits; no contact groups).

    Parameters
    ----------
    num_worlds : B.
    model : :class:`PandaModel`.
    device : Warp device (``"cpu"``, ``"cuda:0"``).
    generator : torch generator for the sensor noise.

    Attributes
    ----------
    lower, upper, velocity_limit, torque_limit : ``(7,)`` float64 joint limits from the URDF.
    """

    num_joints = 7
    state_spec = PANDA_STATE_SPEC
    contact_groups = ()

    def __init__(
        self,
        num_worlds: int = 1,
        model: PandaModel | None = None,
        device: str = "cpu",
        generator: torch.Generator | None = None,
    ) -> None:
        import newton
        import warp as wp

        from physics.newton.compile import compile_forward_only

        compile_forward_only()  # Featherstone's kernels without adjoints: this simulator records no tape
        if not isinstance(num_worlds, int) or num_worlds < 1:
            raise ValueError(f"num_worlds: expected a positive int, got {num_worlds!r}")
        self._wp, self._newton = wp, newton
        self.num_worlds, self.device = num_worlds, device
        self.model = model or PandaModel()
        self.dt = self.model.dt
        self.generator = generator

        arm = newton.ModelBuilder(gravity=(0.0, 0.0, -self.model.gravity))
        # fixed joints collapse: the base joins the world, the massless flange joins link 7
        arm.add_urdf(str(self.model.urdf), floating=False, collapse_fixed_joints=True, enable_self_collisions=False)
        if arm.joint_dof_count != 7:
            raise ValueError(f"urdf: expected 7 joint DOFs, got {arm.joint_dof_count}")
        builder = newton.ModelBuilder(gravity=(0.0, 0.0, -self.model.gravity))
        builder.replicate(arm, num_worlds)
        self.sim_model = builder.finalize(device=device)
        self.solver = newton.solvers.SolverFeatherstone(self.sim_model, angular_damping=0.0)
        self.states = (self.sim_model.state(), self.sim_model.state())
        self.control = self.sim_model.control()
        self._gravity_force = wp.zeros(self.sim_model.joint_dof_count, dtype=wp.float32, device=device)

        to_torch = wp.to_torch
        b = num_worlds
        self._joint_f = to_torch(self.control.joint_f).view(b, 7)
        self._gravity_view = to_torch(self._gravity_force).view(b, 7)
        first = slice(0, 7)
        self.lower = to_torch(self.sim_model.joint_limit_lower)[first].double().cpu()
        self.upper = to_torch(self.sim_model.joint_limit_upper)[first].double().cpu()
        self.velocity_limit = to_torch(self.sim_model.joint_velocity_limit)[first].double().cpu()
        self.torque_limit = to_torch(self.sim_model.joint_effort_limit)[first].double().cpu()
        limit = tuple(self.torque_limit.tolist())
        self.control_spec = ControlSpec(tuple(f"tau_{i}" for i in range(1, 8)), tuple(-v for v in limit), limit)
        self.reset(torch.tensor(READY, dtype=torch.float64))
        self._chain = None

    # ------------------------------------------------------------------ state access
    def _views(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Zero-copy ``(B, 7)`` float32 views of the current Newton state's ``joint_q``, ``joint_qd``."""
        state = self.states[0]
        to_torch = self._wp.to_torch
        return to_torch(state.joint_q).view(self.num_worlds, 7), to_torch(state.joint_qd).view(self.num_worlds, 7)

    @property
    def state(self) -> TensorDict:
        """The current joints ``q``, ``qd`` (float64 copies on the CPU; batch ``()`` for one world, ``(B,)``
        otherwise)."""
        q, qd = self._views()
        state = TensorDict({"q": q.double().cpu(), "qd": qd.double().cpu()}, batch_size=(self.num_worlds,))
        return state[0] if self.num_worlds == 1 else state

    def clone(self, num_worlds: int = 1, randomisation: Randomisation | None = None, seed: int = 0) -> PandaArm:
        """A new Panda simulator with the same :class:`PandaModel` (the arm has no randomised parameters)."""
        if randomisation is not None:
            raise ValueError("randomisation: the Panda arm has no randomisable parameters; expected None")
        return PandaArm(num_worlds, self.model, self.device, self.generator)

    def reset(self, position: torch.Tensor | TensorDict, velocity: torch.Tensor | None = None) -> None:
        """Set every world to the state ``{'q', 'qd'}`` (TensorDict or mapping, entries ``(7,)`` or ``(B, 7)``;
        ``qd`` defaults to 0), or to ``position`` ``(7,)`` / ``(B, 7)`` [rad] and ``velocity`` (default 0)."""
        if not isinstance(position, TensorDict | Mapping):
            position = {"q": position} if velocity is None else {"q": position, "qd": velocity}
        entries = self.state_spec.validate(position, self.num_worlds)
        for name, value in entries.items():
            check_finite(f"state[{name!r}]", value)
        b, position, velocity = self.num_worlds, entries["q"], entries["qd"]
        for state in self.states:
            q = self._wp.to_torch(state.joint_q).view(b, 7)
            qd = self._wp.to_torch(state.joint_qd).view(b, 7)
            q.copy_(position.expand(b, 7))
            qd.copy_(velocity.expand(b, 7))
            self._newton.eval_fk(self.sim_model, state.joint_q, state.joint_qd, state)
        self._joint_f.zero_()

    # ------------------------------------------------------------------ model terms
    def gravity_torque(self) -> torch.Tensor:
        """``g(q) = dU/dq`` ``(B, 7)`` float64 at the current state (Newton inverse dynamics): the torque that
        holds the arm still under gravity."""
        self._newton.eval_inverse_dynamics_passive(self.sim_model, self.states[0], gravity_force=self._gravity_force)
        return self._gravity_view.double().cpu()

    def _kinematic_chain(self):
        if self._chain is None:
            import pytorch_kinematics as pk

            self._chain = pk.build_serial_chain_from_urdf(Path(self.model.urdf).read_bytes(), "panda_link8").to(
                dtype=torch.float64
            )
        return self._chain

    def forward_kinematics(self, q: torch.Tensor) -> torch.Tensor:
        """Flange pose ``T_0,8(q)`` ``(B, 4, 4)`` for joint positions ``q`` ``(B, 7)`` (pytorch-kinematics)."""
        return self._kinematic_chain().forward_kinematics(_joint_batch(q)).get_matrix()

    def jacobian(self, q: torch.Tensor) -> torch.Tensor:
        """Geometric Jacobian of the flange ``(B, 6, 7)`` (linear rows first) at ``q`` ``(B, 7)``."""
        return self._kinematic_chain().jacobian(_joint_batch(q))

    # ------------------------------------------------------------------ sensors
    def read(self) -> dict[str, torch.Tensor]:
        """Encoder and velocity readings ``{'q', 'qd'}`` ``(B, 7)`` float64: ``y = x + N(0, sigma^2)``."""
        q, qd = (view.double().cpu() for view in self._views())
        readings = {}
        for name, value, sigma in (("q", q, self.model.noise_position), ("qd", qd, self.model.noise_velocity)):
            if sigma > 0:
                noise = torch.randn(value.shape, dtype=value.dtype, generator=self.generator)
                value = value + sigma * noise
            readings[name] = value
        return readings

    # ------------------------------------------------------------------ stepping
    def applied_torque(self, torque: torch.Tensor) -> torch.Tensor:
        """The joint torque that enters the dynamics, ``clip(u + g(q), -tau_max, tau_max)`` ``(B, 7)`` float64
        (``g`` only with gravity compensation), for the commanded ``u`` ``(B, 7)`` at the current state (any
        finite ``u``: the clip keeps the applied torque within the URDF's effort limits)."""
        torque = _check_batch(torque, (self.num_worlds, 7), "torque").double()
        if self.model.gravity_compensation:
            torque = torque + self.gravity_torque()
        limit = self.torque_limit
        return torch.maximum(torch.minimum(torque, limit), -limit)

    def step(
        self,
        torque: torch.Tensor,
        external_torque: torch.Tensor | None = None,
        hold: torch.Tensor | None = None,
        hold_position: torch.Tensor | None = None,
        hold_velocity: torch.Tensor | None = None,
    ) -> Step:
        """Advance one control period ``dt`` with the commanded torque ``u`` ``(B, 7)`` held constant.

        ``external_torque`` ``(B, 7)``: a joint torque from the environment (a push) added to the motors'.
        ``hold`` ``(B,)`` bool with ``hold_position`` ``(B, 7)``: those worlds end the period at
        ``hold_position`` with velocity ``hold_velocity`` ``(B, 7)`` (default 0): moved and held by a hand.
        Returns the new state and the (empty: ``(B, 0)``) contact forces as a :class:`physics.protocol.Step`.

        Bad input raises ``ValueError`` before the step: a torque that is not ``(7,)`` / ``(B, 7)`` real and finite
        (any finite value is clipped to the effort limits), a non-finite ``external_torque``, a ``hold`` that is not
        a ``(B,)`` bool mask, a ``hold_position`` outside the URDF's joint limits or a ``hold_velocity`` beyond its
        velocity limits.
        """
        b = self.num_worlds
        try:
            torque = torch.as_tensor(torque)
        except (TypeError, ValueError, RuntimeError) as error:
            raise ValueError(f"control: expected a torch.Tensor of shape (7,) or ({b}, 7)") from error
        if torque.dtype == torch.bool or torque.is_complex():
            raise ValueError(f"control: expected real torques, got dtype {torque.dtype}")
        applied = self.applied_torque(self.check_control(torque))
        if external_torque is not None:
            applied = applied + _check_batch(external_torque, (b, 7), "external_torque").double()
        if hold is not None:
            hold = _check_batch(hold, (b,), "hold", boolean=True)
            if hold_position is None:
                raise ValueError("hold_position: expected a (B, 7) tensor when hold is given")
            hold_position = _check_batch(hold_position, (b, 7), "hold_position").double()
            if bool(((hold_position < self.lower) | (hold_position > self.upper)).any()):
                raise ValueError("hold_position: expected joint positions within the URDF's joint limits")
            hold_velocity = (
                torch.zeros_like(hold_position)
                if hold_velocity is None
                else _check_batch(hold_velocity, (b, 7), "hold_velocity").double()
            )
            if bool((hold_velocity.abs() > self.velocity_limit).any()):
                raise ValueError("hold_velocity: expected joint velocities within the URDF's velocity limits")
        self._joint_f.copy_(applied.to(self._joint_f))
        h = self.dt / self.model.substeps
        for _ in range(self.model.substeps):
            state_in, state_out = self.states
            self.solver.step(state_in, state_out, self.control, None, h)
            self.states = (state_out, state_in)
        if hold is not None and bool(hold.any()):
            q, qd = self._views()
            where = hold.to(q.device)[:, None]
            q.copy_(torch.where(where, hold_position.to(q), q))
            qd.copy_(torch.where(where, hold_velocity.to(qd), qd))
            state = self.states[0]
            self._newton.eval_fk(self.sim_model, state.joint_q, state.joint_qd, state)
        forces = torch.zeros(b, 0, dtype=torch.float64)
        return Step(self.state, forces[0] if b == 1 else forces)

    def rollout(self, controls: torch.Tensor) -> Rollout:
        """Apply commanded torques ``controls`` ``(B, T, 7)`` from the current state, then restore that state
        (pure, as the contract asks). States ``q``, ``qd`` ``(B, T, 7)`` and the flange position ``flange``
        ``(B, T, 3)`` after each step; contact forces ``(B, T, 0)`` (contacts are not simulated: the collision
        shapes are for planners)."""
        b = self.num_worlds
        controls = self.check_controls(controls)
        q0, qd0 = (view.clone() for view in self._views())
        states = [self.step(controls[:, t]).state.reshape(b) for t in range(controls.shape[1])]
        self.reset({"q": q0, "qd": qd0})
        q = torch.stack([state["q"] for state in states], 1)
        flange = self.forward_kinematics(q.reshape(-1, 7))[:, :3, 3].reshape(b, -1, 3)
        log = TensorDict(
            {"q": q, "qd": torch.stack([s["qd"] for s in states], 1), "flange": flange}, batch_size=q.shape[:2]
        )
        return Rollout(log, torch.zeros(b, q.shape[1], 0, dtype=q.dtype))
