"""pytorch_mppi's API on aiflow's MPPI engine: ``from aiflow.compat import pytorch_mppi as mppi``.

A script written for ``from pytorch_mppi import mppi`` (``mppi.MPPI(dynamics, running_cost, nx, noise_sigma,
...)``, ``ctrl.command(state)``, ``mppi.run_mppi``) runs unchanged with this module in its place. The constructor,
the attributes a user reads and the methods are pytorch_mppi's (0.9.x); one iteration is composed of aiflow's
pieces, so a batched physics simulator (``physics.protocol.Simulator``, e.g. a Warp kernel) can be the dynamics:

1. **sample**: :class:`aiflow.mppi.samplers.GaussianSampler` draws ``E ~ N(0, Sigma)`` ``(1, K, T, nu)`` from
   torch's global generator (as pytorch_mppi, so ``torch.manual_seed`` reproduces a run), and
   :func:`aiflow.mppi.stages.sample_controls` builds ``V = clip(U + mu + E, u_min, u_max)`` with the null input
   ``V = 0`` first where ``sample_null_action``;
2. **evaluate**: the rollout model (:class:`StateSpaceRollout` for callables, with pytorch_mppi's time index,
   ``u_scale``, per-sample start states and ``M`` rollouts per sample; :class:`aiflow.mppi.models.SimulatorModel`
   for a simulator) gives the step and terminal costs, summed by :func:`aiflow.mppi.stages.discounted_costs`
   (``gamma = 1``), plus pytorch_mppi's perturbation cost ``lambda sum_t U_t^T Sigma^-1 eps_t``
   (``eps = V - U``, ``|eps|`` with ``noise_abs_cost``);
3. **weigh** at the fixed temperature ``lambda_``: :func:`aiflow.mppi.temperature.importance_weights`,
   ``omega_k = exp(-(S_k - rho) / lambda) / eta``;
4. **update**: :func:`aiflow.mppi.stages.weighted_plan`, ``U <- sum_k omega_k V_k``, which is pytorch_mppi's
   ``U + sum_k omega_k eps_k`` (the omegas sum to one).

Before optimising, ``command`` shifts ``U`` by one step and sets the last step to ``u_init`` (pytorch_mppi's warm
start; aiflow's native :class:`aiflow.mppi.MPPI` repeats the last input after optimising). With the same seed the
commands equal pytorch_mppi's to float rounding (``tests/compat/test_pytorch_mppi.py`` compares them).

Where aiflow and pytorch_mppi differ on purpose: a NaN or infinite sample cost is an infeasible sample (weight 0)
and, if no sample is finite, ``U`` is kept (pytorch_mppi's update becomes NaN); ``noise_sigma`` must be
symmetric positive definite and bad input fails at the boundary with a ``ValueError`` naming the argument.

The variants are here too, on the same stages: :class:`SMPPI` (smooth MPPI: samples and updates the inputs' rates,
commands their integral, with a cost on input differences), :class:`KMPPI` (samples and updates support points,
the inputs their kernel interpolation, :class:`RBFKernel`) and :class:`MPPI_Batched` (N problems, one rollout call
per step for all of them), plus pytorch_mppi's ``handle_batch_input`` decorator. With the same seed their commands
equal pytorch_mppi's to float rounding, with one difference on purpose: :class:`SMPPI`'s ``u_min`` / ``u_max``
bound the sampled rates (pytorch_mppi 0.9.1 clips the rates but integrates the unclipped ones, so its rate bounds
have no effect on the inputs).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any

import torch
from tensordict import TensorDict
from torch import nn

from aiflow.mppi import stages
from aiflow.mppi.models import SimulatorModel
from aiflow.mppi.samplers import GaussianSampler
from aiflow.mppi.temperature import importance_weights
from aiflow.mppi.validation import finite_tensor, real_tensor, representable_positive, roll_out, torch_device
from physics.protocol import Simulator

__all__ = [
    "KMPPI",
    "MPPI",
    "MPPI_Batched",
    "RBFKernel",
    "SMPPI",
    "SpecificActionSampler",
    "StateSpaceRollout",
    "TimeKernel",
    "handle_batch_input",
    "run_mppi",
]


class SpecificActionSampler:
    """pytorch_mppi's hook for hand-made samples: ``sample_trajectories(state, info)`` returns ``(n, T, nu)``
    control sequences that replace the first samples (after the null input) every iteration, and
    ``specific_dynamics(next_state, state, action, t)`` may change their next states ``(M, K, nx)`` during the
    rollout (default: unchanged). ``register_sample_start_end`` records which samples they are (``slice``)."""

    def __init__(self) -> None:
        self.start_idx = 0
        self.end_idx = 0
        self.slice = slice(0, 0)

    def sample_trajectories(self, state: torch.Tensor, info: Any) -> torch.Tensor:
        """``(n, T, nu)`` control sequences (to be written by a subclass)."""
        raise NotImplementedError("SpecificActionSampler.sample_trajectories: a subclass returns (n, T, nu) controls")

    def specific_dynamics(
        self, next_state: torch.Tensor, state: torch.Tensor, action: torch.Tensor, t: int
    ) -> torch.Tensor:
        """The next states ``(M, K, nx)`` of all samples at step t; default: ``next_state`` unchanged."""
        return next_state

    def register_sample_start_end(self, start_idx: int, end_idx: int) -> None:
        """Record that samples ``[start_idx, end_idx)`` are this sampler's."""
        self.start_idx, self.end_idx = start_idx, end_idx
        self.slice = slice(start_idx, end_idx)


class StateSpaceRollout(nn.Module):
    """The rollout model of aiflow's evaluate stage for pytorch_mppi's callables.

    For each of the K samples and each of ``M = rollout_samples`` rollouts (stochastic dynamics),
    ``x_{t+1} = dynamics(x_t, s v_t[, t])`` and ``c_t = running_cost(x_{t+1}, s v_t[, t])`` (``s = u_scale``, the
    time index t only with ``step_dependent_dynamics``), every call batched over ``M K`` rows. The step cost is
    the mean over the M rollouts plus ``rollout_var_cost * rollout_var_discount^t * var_M(c_t)``; the terminal
    cost ``terminal_state_cost(states (M, K, T, nx), actions (M, K, T, nu))`` is averaged over M. The states and
    the scaled inputs of the last call are kept in ``states`` / ``actions`` ``(M, K, T, nx / nu)`` where a terminal
    cost or ``M > 1`` needs them (pytorch_mppi keeps them then only), else None.
    """

    def __init__(
        self,
        dynamics: Callable,
        running_cost: Callable,
        nx: int,
        terminal_state_cost: Callable | None = None,
        u_scale: float = 1.0,
        step_dependent_dynamics: bool = False,
        rollout_samples: int = 1,
        rollout_var_cost: float = 0.0,
        rollout_var_discount: float = 0.95,
        specific_action_sampler: SpecificActionSampler | None = None,
    ):
        super().__init__()
        if not callable(dynamics) or not callable(running_cost):
            raise ValueError("dynamics and running_cost: expected callables (x, u[, t]) -> x' and (x, u[, t]) -> cost")
        if terminal_state_cost is not None and not callable(terminal_state_cost):
            raise ValueError("terminal_state_cost: expected a callable (states, actions) -> cost or None")
        self.dynamics, self.running_cost, self.terminal_state_cost = dynamics, running_cost, terminal_state_cost
        self.nx, self.u_scale, self.step_dependent = nx, u_scale, step_dependent_dynamics
        self.rollout_samples, self.rollout_var_cost = rollout_samples, rollout_var_cost
        self.rollout_var_discount = rollout_var_discount
        self.specific_action_sampler = specific_action_sampler
        self.states: torch.Tensor | None = None
        self.actions: torch.Tensor | None = None

    def step(self, x: torch.Tensor, u: torch.Tensor, t: int) -> torch.Tensor:
        """``dynamics(x, u[, t])`` for ``x`` ``(N, nx)``, ``u`` ``(N, nu)`` (already scaled)."""
        return self.dynamics(x, u, t) if self.step_dependent else self.dynamics(x, u)

    def cost(self, x: torch.Tensor, u: torch.Tensor, t: int) -> torch.Tensor:
        """``running_cost(x, u[, t])`` ``(N,)``."""
        return self.running_cost(x, u, t) if self.step_dependent else self.running_cost(x, u)

    def forward(self, state: torch.Tensor, controls: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``state`` ``(K, nx)`` (one start state per sample) and ``controls`` ``(1, K, T, nu)`` -> step costs
        ``(1, K, T)`` and terminal costs ``(1, K)`` (None without a terminal cost)."""
        _, samples, horizon, control_dim = controls.shape
        rollouts = self.rollout_samples
        rows = rollouts * samples
        # with M = 1 (deterministic dynamics, the common case) the rows are the samples: no copies per step
        x = state if rollouts == 1 else state.expand(rollouts, samples, state.shape[-1]).reshape(rows, -1)
        inputs = controls[0] if self.u_scale == 1 else self.u_scale * controls[0]  # (K, T, nu)
        keep = self.terminal_state_cost is not None or rollouts > 1
        states, costs = [], []
        for t in range(horizon):
            u = inputs[:, t] if rollouts == 1 else inputs[:, t].expand(rollouts, samples, control_dim).reshape(rows, -1)
            previous, x = x, self.step(x, u, t)
            if not isinstance(x, torch.Tensor) or x.shape[0] != rows:
                raise ValueError(f"dynamics: expected next states ({rows}, nx), got {getattr(x, 'shape', x)}")
            if self.specific_action_sampler is not None:
                x = self.specific_action_sampler.specific_dynamics(
                    x.view(rollouts, samples, -1), previous.view(rollouts, samples, -1),
                    u.view(rollouts, samples, -1), t,
                ).reshape(rows, -1)  # fmt: skip
            cost = self.cost(x, u, t)
            if not isinstance(cost, torch.Tensor) or cost.numel() != rows:
                raise ValueError(f"running_cost: expected ({rows},) costs, got {getattr(cost, 'shape', cost)}")
            costs.append(cost.reshape(rollouts, samples))
            if keep:
                states.append(x[:, : self.nx].view(rollouts, samples, self.nx))
        step_costs = torch.stack(costs, dim=-1)  # (M, K, T)
        if keep:
            self.states = torch.stack(states, dim=2)
            self.actions = inputs.expand(rollouts, samples, horizon, control_dim)
        else:
            self.states = self.actions = None
        terminal = None
        if self.terminal_state_cost is not None:
            terminal = torch.as_tensor(self.terminal_state_cost(self.states, self.actions), dtype=step_costs.dtype)
            if terminal.numel() != rows:
                raise ValueError(f"terminal_state_cost: expected ({rollouts}, {samples}) or ({samples},) costs, got "
                                 f"{tuple(terminal.shape)}")  # fmt: skip
            terminal = terminal.reshape(rollouts, samples).mean(dim=0)[None]
        mean = step_costs.mean(dim=0)
        if rollouts > 1 and self.rollout_var_cost != 0:
            discount = self.rollout_var_discount ** torch.arange(horizon, dtype=mean.dtype, device=mean.device)
            mean = mean + self.rollout_var_cost * discount * step_costs.var(dim=0)
        return mean[None], terminal

    def trajectory(self, state: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        """The states ``(N, T, nx)`` visited from ``state`` ``(N, nx)`` under ``controls`` ``(T, nu)`` (no cost)."""
        x, visited = state, []
        for t in range(controls.shape[0]):
            x = self.step(x, self.u_scale * controls[t].expand(x.shape[0], -1), t)
            visited.append(x[:, : self.nx])
        return torch.stack(visited, dim=1)


def _as_bound(value, name: str, nu: int, dtype: torch.dtype, device) -> torch.Tensor:
    bound = real_tensor(value, name, dtype, device)
    if bound.ndim > 1 or bound.numel() not in (1, nu) or torch.isnan(bound).any():
        raise ValueError(f"{name}: expected a scalar or ({nu},) bound without NaN, got shape {tuple(bound.shape)}")
    return bound


class MPPI:
    """pytorch_mppi's ``MPPI`` (same constructor, attributes and methods) on aiflow's stages (module docstring).

    Parameters
    ----------
    dynamics : ``(x (K, nx), u (K, nu)[, t]) -> (K, nx)``, or a ``physics.protocol.Simulator`` with
        ``num_worlds == num_samples`` (then ``running_cost`` is aiflow's rollout cost, an ``nn.Module``
        ``(Rollout (1, K, T), controls (1, K, T, nu)) -> (1, K, T)`` with an optional ``terminal(rollout)``, and the
        state a TensorDict).
    running_cost : ``(x (K, nx), u (K, nu)[, t]) -> (K,)``, evaluated on the state after the step.
    nx : state dimension.
    noise_sigma : ``(nu, nu)`` noise **covariance** Sigma (a scalar or ``(1,)`` for one input); the controller's
        dtype is its dtype.
    num_samples, horizon : K, T.
    device : torch device of the controller.
    terminal_state_cost : ``(states (M, K, T, nx), actions (M, K, T, nu)) -> (M, K)`` (or ``(K,)``).
    lambda_ : the temperature (aiflow's beta), fixed: ``omega ~ exp(-S / lambda_)``.
    noise_mu : ``(nu,)`` noise mean (default zero).
    u_min, u_max : bounds (scalars or ``(nu,)``); one alone is mirrored (``u_min = -u_max``), as pytorch_mppi does.
    u_init : ``(nu,)`` the input appended at the end of the plan by every shift (default zero).
    U_init : ``(T, nu)`` first plan (default: a draw of the noise).
    u_scale : the inputs given to the dynamics and costs are ``u_scale * v``.
    u_per_command : how many inputs ``command`` returns (1: ``(nu,)``, else ``(u_per_command, nu)``).
    step_dependent_dynamics : the dynamics and costs take the step index t as a third argument.
    rollout_samples, rollout_var_cost, rollout_var_discount : M rollouts per sample (stochastic dynamics) and the
        cost on the variance of their step costs, discounted over the horizon.
    sample_null_action : keep the null input ``V = 0`` as the first sample.
    specific_action_sampler : a :class:`SpecificActionSampler` whose sequences replace the next samples.
    noise_abs_cost : the perturbation cost uses ``|eps|`` instead of ``eps``.
    """

    def __init__(
        self,
        dynamics: Callable | Simulator,
        running_cost: Callable | nn.Module,
        nx: int,
        noise_sigma: torch.Tensor,
        num_samples: int = 100,
        horizon: int = 15,
        device: str | torch.device = "cpu",
        terminal_state_cost: Callable | None = None,
        lambda_: float = 1.0,
        noise_mu: torch.Tensor | None = None,
        u_min: torch.Tensor | float | None = None,
        u_max: torch.Tensor | float | None = None,
        u_init: torch.Tensor | None = None,
        U_init: torch.Tensor | None = None,
        u_scale: float = 1,
        u_per_command: int = 1,
        step_dependent_dynamics: bool = False,
        rollout_samples: int = 1,
        rollout_var_cost: float = 0,
        rollout_var_discount: float = 0.95,
        sample_null_action: bool = False,
        specific_action_sampler: SpecificActionSampler | None = None,
        noise_abs_cost: bool = False,
    ):
        for name, value in (("nx", nx), ("num_samples", num_samples), ("horizon", horizon),
                            ("u_per_command", u_per_command), ("rollout_samples", rollout_samples)):  # fmt: skip
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected an int >= 1, got {value!r}")
        if u_per_command > horizon:
            raise ValueError(f"u_per_command: expected at most horizon={horizon}, got {u_per_command}")
        try:  # a Python, numpy or one-element torch number
            temperature = float(lambda_)
        except (TypeError, ValueError, RuntimeError):
            temperature = math.nan
        if not (math.isfinite(temperature) and temperature > 0):
            raise ValueError(f"lambda_: expected a finite temperature > 0, got {lambda_!r}")
        torch_device(device)
        noise_sigma = real_tensor(noise_sigma, "noise_sigma", None, None)
        if not torch.is_floating_point(noise_sigma):
            noise_sigma = noise_sigma.to(torch.get_default_dtype())
        nu = 1 if noise_sigma.ndim == 0 else noise_sigma.shape[0]
        if noise_sigma.numel() == 1:
            noise_sigma = noise_sigma.view(1, 1)
        if noise_sigma.shape != (nu, nu):
            raise ValueError(
                f"noise_sigma: expected a (nu, nu) covariance (or a scalar for one input), got shape "
                f"{tuple(noise_sigma.shape)}; for standard deviations s pass torch.diag(s ** 2)"
            )
        self.d, self.dtype = device, noise_sigma.dtype
        self.K, self.T, self.nx, self.nu = num_samples, horizon, nx, nu
        # a temperature that is 0 (1e-300) or inf (1e300) in the controller's dtype makes every weight NaN
        self.lambda_ = representable_positive(temperature, "lambda_", self.dtype)
        # aiflow's sampler validates Sigma (symmetric positive definite) and draws L z from the global generator
        self.sampler = GaussianSampler(nu, noise_sigma.to(device), dtype=self.dtype, device=device)
        self.noise_sigma = noise_sigma
        if noise_mu is None:
            noise_mu = torch.zeros(nu, dtype=self.dtype)
        self.noise_mu = finite_tensor(noise_mu, "noise_mu", self.dtype, device).reshape(-1)
        if self.noise_mu.shape != (nu,):
            raise ValueError(f"noise_mu: expected ({nu},), got {tuple(self.noise_mu.shape)}")
        self.u_init = torch.zeros(nu, dtype=self.dtype, device=device) if u_init is None else u_init
        self.u_init = real_tensor(self.u_init, "u_init", self.dtype, device).reshape(-1)
        if self.u_init.shape != (nu,) or not bool(torch.isfinite(self.u_init).all()):
            raise ValueError(f"u_init: expected finite values of shape ({nu},), got {tuple(self.u_init.shape)}")

        self.u_min, self.u_max = _box(u_min, u_max, ("u_min", "u_max"), nu, self.dtype, device)

        try:
            scale = float(u_scale)
        except (TypeError, ValueError, RuntimeError) as error:
            raise TypeError(f"u_scale: expected a finite number != 0, got {u_scale!r}") from error
        if isinstance(u_scale, bool) or not math.isfinite(scale) or scale == 0:  # 0: stored actions V / 0 are NaN
            raise ValueError(f"u_scale: expected a finite number != 0, got {u_scale!r}")
        rollout_var_cost = _number(rollout_var_cost, "rollout_var_cost", positive=False)
        rollout_var_discount = _number(rollout_var_discount, "rollout_var_discount", positive=False)
        self.u_scale, self.u_per_command = u_scale, u_per_command
        self.step_dependency = step_dependent_dynamics
        self.M, self.rollout_var_cost = rollout_samples, rollout_var_cost
        self.rollout_var_discount = rollout_var_discount
        self.sample_null_action, self.noise_abs_cost = sample_null_action, noise_abs_cost
        self.specific_action_sampler = specific_action_sampler
        self.F, self.running_cost, self.terminal_state_cost = dynamics, running_cost, terminal_state_cost
        self.simulator = dynamics if isinstance(dynamics, Simulator) else None
        if self.simulator is not None:
            self._check_simulator_options()
            self.model: nn.Module = SimulatorModel(self.simulator, running_cost)
        else:
            self.model = StateSpaceRollout(dynamics, running_cost, nx, terminal_state_cost, u_scale,
                                           step_dependent_dynamics, rollout_samples, rollout_var_cost,
                                           rollout_var_discount, specific_action_sampler)  # fmt: skip

        if U_init is None:
            self.U = self._sample_noise(horizon)
        else:
            self.U = finite_tensor(U_init, "U_init", self.dtype, device).clone()
            if self.U.shape != (horizon, nu):
                raise ValueError(f"U_init: expected ({horizon}, {nu}), got {tuple(self.U.shape)}")
        self.state: torch.Tensor | TensorDict | None = None
        self.info: Any = None
        # results of the last command
        self.cost_total: torch.Tensor | None = None
        self.cost_total_non_zero: torch.Tensor | None = None
        self.omega: torch.Tensor | None = None
        self.states: torch.Tensor | TensorDict | None = None
        self.actions: torch.Tensor | None = None
        self.noise: torch.Tensor | None = None
        self.perturbed_action: torch.Tensor | None = None
        self.feasible: bool = True

    @property
    def noise_sigma(self) -> torch.Tensor:
        """The noise covariance Sigma ``(nu, nu)``; assigning it (as pytorch_mppi's tuners do) updates the sampler
        and ``noise_sigma_inv``."""
        return self._noise_sigma

    @noise_sigma.setter
    def noise_sigma(self, value: torch.Tensor) -> None:
        sigma = torch.as_tensor(value).to(dtype=self.dtype, device=self.d).reshape(self.nu, self.nu)
        self.sampler.set_noise_sigma(sigma)  # validated there (symmetric positive definite)
        self._noise_sigma = sigma
        self._diagonal_sigma = bool(torch.equal(sigma, torch.diag(torch.diagonal(sigma))))
        self.noise_sigma_inv = (
            torch.diag(1.0 / torch.diagonal(sigma)) if self._diagonal_sigma else torch.linalg.inv(sigma)
        )

    def _check_simulator_options(self) -> None:
        """Options of the callable path that mean nothing for a simulator fail here, saying what to use."""
        simulator = self.simulator
        meaningless = {
            "step_dependent_dynamics": (self.step_dependency, "the simulator steps itself"),
            "u_scale": (self.u_scale != 1, "scale the inputs inside the simulator's control spec"),
            "rollout_samples": (self.M != 1, "randomise the simulator's K worlds instead (Randomisation)"),
            "terminal_state_cost": (
                self.terminal_state_cost is not None,
                "give running_cost a terminal(rollout) method",
            ),  # fmt: skip
            "specific_action_sampler": (self.specific_action_sampler is not None, "not supported with a simulator"),
        }
        for name, (given, instead) in meaningless.items():
            if given:
                raise ValueError(f"{name}: has no meaning when dynamics is a simulator; {instead}")
        if simulator.control_dim != self.nu:
            raise ValueError(f"noise_sigma: ({self.nu}, {self.nu}) differs from the simulator's "
                             f"{simulator.control_dim} inputs")  # fmt: skip
        if simulator.state_spec.dtype != self.dtype:
            raise ValueError(f"noise_sigma: {self.dtype}, but the simulator computes in {simulator.state_spec.dtype}; "
                             "the controller takes its dtype from noise_sigma")  # fmt: skip
        if simulator.num_worlds != self.K:
            raise ValueError(f"num_samples={self.K} must equal the simulator's num_worlds={simulator.num_worlds}")

    def _sample_noise(self, horizon: int) -> torch.Tensor:
        """One noise sequence ``(T, nu)`` with mean ``noise_mu`` (the default first plan and ``reset``)."""
        return self.sampler(1, 1, horizon)[0, 0] + self.noise_mu

    @property
    def _bounds(self) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """``(u_min, u_max)`` for aiflow's clip, None where unbounded."""
        lower = None if bool((self.u_min == -math.inf).all()) else self.u_min
        upper = None if bool((self.u_max == math.inf).all()) else self.u_max
        return lower, upper

    def get_params(self) -> str:
        """The settings as one line, as pytorch_mppi prints them."""
        return (f"K={self.K} T={self.T} M={self.M} lambda={self.lambda_} noise_mu={self.noise_mu.cpu().numpy()} "
                f"noise_sigma={self.noise_sigma.cpu().numpy()}").replace("\n", ",")  # fmt: skip

    def get_action_sequence(self) -> torch.Tensor:
        """The nominal plan ``U`` ``(T, nu)``."""
        return self.U

    def shift_nominal_trajectory(self) -> None:
        """``U <- [U_1, ..., U_{T-1}, u_init]``."""
        self.U = torch.roll(self.U, -1, dims=0)
        self.U[-1] = self.u_init

    def reset(self) -> None:
        """Forget the plan: ``U`` becomes a fresh draw of the noise (as pytorch_mppi)."""
        self.U = self._sample_noise(self.T)

    def change_horizon(self, horizon: int) -> None:
        """Truncate ``U`` to ``horizon`` steps or extend it with ``u_init``."""
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < max(1, self.u_per_command):
            raise ValueError(f"horizon: expected an int >= max(1, u_per_command={self.u_per_command}), got {horizon!r}")
        if horizon < self.U.shape[0]:
            self.U = self.U[:horizon]
        elif horizon > self.U.shape[0]:
            self.U = torch.cat((self.U, self.u_init.repeat(horizon - self.U.shape[0], 1)))
        self.T = horizon

    def compile(self, **kwargs) -> None:
        """``torch.compile`` the dynamics and the running cost (callables only; ``kwargs`` go to torch.compile)."""
        if self.simulator is not None:
            raise ValueError("compile: the dynamics is a simulator; there is no torch callable to compile")
        self.model.dynamics = torch.compile(self.model.dynamics, **kwargs)
        self.model.running_cost = torch.compile(self.model.running_cost, **kwargs)

    def _observe(self, state) -> torch.Tensor | TensorDict:
        """The state as the rollout model takes it: ``(K, nx)`` for callables (one row broadcast to all samples or
        one start state per sample), a TensorDict for a simulator."""
        if self.simulator is not None:
            if not isinstance(state, TensorDict):
                raise ValueError(f"state: expected a TensorDict of the simulator's state, got {type(state).__name__}")
            return state
        state = real_tensor(state, "state", self.dtype, self.d)
        if state.shape != (self.K, self.nx):
            if state.numel() != self.nx:
                raise ValueError(f"state: expected (nx,) = ({self.nx},) or (K, nx) = ({self.K}, {self.nx}), "
                                 f"got {tuple(state.shape)}")  # fmt: skip
            state = state.reshape(1, self.nx).expand(self.K, self.nx)
        if not bool(torch.isfinite(state).all()):
            raise ValueError("state: contains NaN or inf")
        return state

    def _sample(self, state) -> torch.Tensor:
        """Stage 1: ``V`` ``(1, K, T, nu)`` around ``U`` (+ the noise mean), hand-made samples after the null one."""
        plan = (self.U + self.noise_mu)[None]
        u_min, u_max = self._bounds
        controls = stages.sample_controls(self.sampler, plan, self.K, None, zero_noise_sample=False,
                                          null_sample=self.sample_null_action, u_min=u_min, u_max=u_max)  # fmt: skip
        if self.specific_action_sampler is not None:
            controls = self._specific_actions(state, controls)
            if u_min is not None or u_max is not None:
                controls.clamp_(u_min, u_max)
        return controls

    def _specific_actions(self, state, actions: torch.Tensor) -> torch.Tensor:
        """The specific action sampler's sequences in place of the first samples (after the null one)."""
        if self.specific_action_sampler is None:
            return actions
        first = int(self.sample_null_action)
        given = torch.as_tensor(self.specific_action_sampler.sample_trajectories(state, self.info))
        given = given.to(dtype=self.dtype, device=self.d).reshape(-1, self.T, self.nu)
        if first + given.shape[0] > self.K:
            raise ValueError(f"specific_action_sampler: {given.shape[0]} sequences do not fit in K={self.K}")
        actions[0, first : first + given.shape[0]] = given
        self.specific_action_sampler.register_sample_start_end(first, first + given.shape[0])
        return actions

    def _perturbation_cost(self, noise: torch.Tensor, plan: torch.Tensor | None = None) -> torch.Tensor:
        """pytorch_mppi's ``lambda sum_t U_t^T Sigma^-1 eps_t`` ``(B, K)`` of the noise ``eps`` ``(B, K, T, nu)``
        around ``plan`` U ``(T, nu)`` or ``(B, 1, T, nu)`` (default the plan ``U``)."""
        plan = self.U if plan is None else plan
        noise = noise.abs() if self.noise_abs_cost else noise
        if self._diagonal_sigma:
            action_cost = self.lambda_ * noise * torch.diagonal(self.noise_sigma_inv)
        else:
            action_cost = self.lambda_ * noise @ self.noise_sigma_inv
        return torch.sum(plan * action_cost, dim=(2, 3))

    def command(self, state, shift_nominal_trajectory: bool = True, info: Any = None) -> torch.Tensor:
        """Shift the plan (unless ``shift_nominal_trajectory`` is False: refine it in place), run one iteration
        from ``state`` (``(nx,)``, or ``(K, nx)`` start states, one per sample; a TensorDict for a simulator) and
        return the first input ``(nu,)`` (``(u_per_command, nu)`` if ``u_per_command > 1``). Runs without
        autograd: dynamics with learnable parameters (a network being trained) would otherwise chain every
        iteration's rollout into the plan's graph (8.8k nodes after 60 commands of K = 100, T = 15, growing)."""
        with torch.no_grad():
            return self._command(state, shift_nominal_trajectory, info)

    def _command(self, state, shift_nominal_trajectory: bool, info: Any) -> torch.Tensor:
        self.info = info
        if shift_nominal_trajectory:
            self.shift_nominal_trajectory()
        self.state = state = self._observe(state)
        self._iterate(state)
        action = self._bounded(self.get_action_sequence()[: self.u_per_command])
        return action[0] if self.u_per_command == 1 else action

    def _bounded(self, inputs: torch.Tensor) -> torch.Tensor:
        """``inputs`` ``(..., nu)`` clipped to ``[u_min, u_max]`` (a copy): the plan is a convex combination of
        clipped samples only where some sample was feasible; the first plan (a noise draw), a plan kept when none
        was, and a kernel interpolation (KMPPI) may lie outside the bounds."""
        return inputs.clamp(self.u_min, self.u_max)

    def _iterate(self, state) -> None:
        """One iteration on the plan ``U``: sample, evaluate, weigh, ``U <- sum_k omega_k V_k``."""
        controls = self._sample(state)
        noise = controls - self.U
        costs = self._rollout_costs(state, controls) + self._perturbation_cost(noise)
        weights, feasible = self._weigh(costs)
        self.U = stages.weighted_plan(controls, weights, feasible, self.U[None])[0]
        self.perturbed_action, self.noise = controls[0], noise[0]

    def _rollout_costs(self, state, controls: torch.Tensor) -> torch.Tensor:
        """Stage 2: the summed step and terminal costs ``(1, K)`` of ``controls`` ``(1, K, T, nu)`` from ``state``;
        keeps the rollout's ``states`` and ``actions``."""
        step_costs, terminal = roll_out(
            self.model, state, controls, self.dtype, "dynamics / running_cost",
            "the controller computes in noise_sigma's dtype: give noise_sigma the dtype the model computes in",
        )  # fmt: skip
        if self.simulator is None:
            self.states = self.model.states
            self.actions = None if self.model.actions is None else self.model.actions / self.u_scale
        else:
            self.states, self.actions = self.model.last_rollout.states, controls
        return stages.discounted_costs(step_costs, terminal, 1.0)

    def _weigh(self, costs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Stage 3: ``omega_k = exp(-(S_k - rho) / lambda) / eta`` of the costs ``(B, K)`` -> weights ``(B, K)`` and
        feasible ``(B,)`` (some cost finite); keeps ``cost_total``, ``omega``, ``cost_total_non_zero``,
        ``feasible`` (squeezed where ``B = 1``)."""
        lambda_ = torch.full((costs.shape[0],), float(self.lambda_), dtype=costs.dtype, device=costs.device)
        weights, eta, feasible = importance_weights(costs, lambda_)
        one = costs.shape[0] == 1
        self.feasible = bool(feasible.all())
        self.cost_total, self.omega = (costs[0], weights[0]) if one else (costs, weights)
        self.cost_total_non_zero = self.omega * (eta[0] if one else eta[:, None])
        return weights, feasible

    def get_rollouts(self, state, num_rollouts: int = 1, U: torch.Tensor | None = None):
        """The states ``(num_rollouts, T, nx)`` visited under ``U`` (default the plan) from ``state`` (``(nx,)``
        or ``(num_rollouts, nx)``); for a simulator, its states TensorDict ``(num_rollouts, T)``."""
        if isinstance(num_rollouts, bool) or not isinstance(num_rollouts, int) or num_rollouts < 1:
            raise ValueError(f"num_rollouts: expected an int >= 1, got {num_rollouts!r}")
        if U is None:
            controls = self.get_action_sequence()
        else:
            controls = finite_tensor(U, "U", self.dtype, self.d)
            if controls.ndim != 2 or controls.shape[1] != self.nu or controls.shape[0] < 1:
                raise ValueError(f"U: expected input sequences (T, nu) = (T, {self.nu}), got {tuple(controls.shape)}")
        if self.simulator is not None:
            if num_rollouts > self.simulator.num_worlds:
                raise ValueError(f"num_rollouts: at most the simulator's {self.simulator.num_worlds} worlds")
            self.simulator.reset(state)
            tiled = controls[None].expand(self.simulator.num_worlds, *controls.shape).contiguous()
            return self.simulator.rollout(tiled).states[:num_rollouts]
        state = finite_tensor(state, "state", self.dtype, self.d)
        if state.numel() % self.nx or state.numel() == 0:
            raise ValueError(f"state: expected (nx,) or (num_rollouts, nx) = ({num_rollouts}, {self.nx}), "
                             f"got {tuple(state.shape)}")  # fmt: skip
        state = state.reshape(-1, self.nx)
        if state.shape[0] == 1:
            state = state.expand(num_rollouts, -1)
        if state.shape[0] != num_rollouts:
            raise ValueError(f"state: expected (nx,) or (num_rollouts, nx) = ({num_rollouts}, {self.nx}), "
                             f"got {tuple(state.shape)}")  # fmt: skip
        return self.model.trajectory(state, controls)


def _number(value, name: str, *, positive: bool) -> float:
    """``value`` as a finite float (``> 0`` if ``positive``, else ``>= 0``), or a ``ValueError`` naming it."""
    try:
        number = float(value)
    except (TypeError, ValueError, RuntimeError):
        number = math.nan
    if not (math.isfinite(number) and (number > 0 if positive else number >= 0)):
        raise ValueError(f"{name}: expected a finite number {'> 0' if positive else '>= 0'}, got {value!r}")
    return number


def _box(lower, upper, names: tuple[str, str], nu: int, dtype: torch.dtype, device) -> tuple[torch.Tensor, ...]:
    """Bounds ``(lower, upper)``, one alone mirrored (``lower = -upper``), unbounded (``-inf, inf``) if neither."""
    if lower is None and upper is None:
        return (torch.tensor(-math.inf, dtype=dtype, device=device), torch.tensor(math.inf, dtype=dtype, device=device))
    if lower is None:
        upper = _as_bound(upper, names[1], nu, dtype, device)
        lower = -upper
    elif upper is None:
        lower = _as_bound(lower, names[0], nu, dtype, device)
        upper = -lower
    lower, upper = _as_bound(lower, names[0], nu, dtype, device), _as_bound(upper, names[1], nu, dtype, device)
    if bool((lower > upper).any()):
        raise ValueError(f"{names[0]}, {names[1]}: expected {names[0]} <= {names[1]}, got {lower} and {upper} "
                         f"(one bound alone is mirrored: {names[1]} = -{names[0]})")  # fmt: skip
    return lower, upper


class SMPPI(MPPI):
    """pytorch_mppi's ``SMPPI``: smooth MPPI in a lifted input space (Kim et al., "Smooth Model Predictive Path
    Integral Control without Smoothing", IEEE RA-L 2022).

    The sampled and updated plan ``U`` ``(T, nu)`` is the input's rate of change; the commanded inputs are its
    integral, the action sequence ``A`` ``(T, nu)``. One iteration draws ``E ~ N(mu, Sigma)`` ``(K, T, nu)`` and

    - rates ``D_k = clip(U + E_k, u_min, u_max)`` and actions ``A_k = clip(A + dt D_k, action_min, action_max)``
      (``dt = delta_t``), the noise after both clips ``eps_k = (A_k - A) / dt - U``;
    - cost ``S_k = sum_t c(x_t, A_k,t) [+ terminal] + lambda sum_t U_t^T Sigma^-1 eps_k,t
      + w sum_t ||s (A_k,t+1 - A_k,t)||^2`` (``w = w_action_seq_cost``, ``s = u_scale``);
    - ``U <- U + sum_k omega_k eps_k`` (``omega`` as :class:`MPPI`) and ``A <- A + dt U``; the command is ``A_0``.

    The shift moves both sequences one step (``U`` ends with ``u_init``, ``A`` repeats its last input). With no
    finite sample cost both are kept. ``u_min`` / ``u_max`` bound the rates, ``action_min`` / ``action_max`` the
    inputs (one alone is mirrored); ``U_init`` is the first action sequence (default zeros; ``U`` starts at zero).
    Other arguments as :class:`MPPI` (callable dynamics only: a simulator takes :class:`MPPI`).
    """

    def __init__(
        self,
        *args,
        w_action_seq_cost: float = 1.0,
        delta_t: float = 1.0,
        U_init: torch.Tensor | None = None,
        action_min: torch.Tensor | float | None = None,
        action_max: torch.Tensor | float | None = None,
        **kwargs,
    ):
        self.w_action_seq_cost = _number(w_action_seq_cost, "w_action_seq_cost", positive=False)
        self.delta_t = _number(delta_t, "delta_t", positive=True)
        super().__init__(*args, U_init=U_init, **kwargs)
        if self.simulator is not None:
            raise ValueError("dynamics: SMPPI takes callable dynamics; for a simulator use MPPI")
        self.action_min, self.action_max = _box(
            action_min, action_max, ("action_min", "action_max"), self.nu, self.dtype, self.d
        )
        self.action_sequence = torch.zeros_like(self.U) if U_init is None else self.U.clone()
        self.U = torch.zeros_like(self.U)

    def get_params(self) -> str:
        """:meth:`MPPI.get_params` with the smoothness weight ``w`` and the step ``t``."""
        return f"{super().get_params()} w={self.w_action_seq_cost} t={self.delta_t}"

    def get_action_sequence(self) -> torch.Tensor:
        """The action sequence ``A`` ``(T, nu)`` (the integral of the plan ``U``), the object itself."""
        return self.action_sequence

    def _bounded(self, inputs: torch.Tensor) -> torch.Tensor:
        """The commanded inputs are the action sequence's: clipped to ``[action_min, action_max]`` (a copy)."""
        return inputs.clamp(self.action_min, self.action_max)

    def shift_nominal_trajectory(self) -> None:
        """``U <- [U_1, .., U_{T-1}, u_init]`` and ``A <- [A_1, .., A_{T-1}, A_{T-1}]``."""
        super().shift_nominal_trajectory()
        self.action_sequence = torch.roll(self.action_sequence, -1, dims=0)
        if self.T > 1:
            self.action_sequence[-1] = self.action_sequence[-2]

    def reset(self) -> None:
        """``U`` and ``A`` back to zero."""
        self.U = torch.zeros_like(self.U)
        self.action_sequence = torch.zeros_like(self.U)

    def change_horizon(self, horizon: int) -> None:
        """Truncate ``U`` and ``A`` to ``horizon`` steps or extend them (``U`` with ``u_init``, ``A`` with its last
        input)."""
        previous = self.action_sequence
        super().change_horizon(horizon)
        if horizon <= previous.shape[0]:
            self.action_sequence = previous[:horizon]
        else:
            self.action_sequence = torch.cat((previous, previous[-1].repeat(horizon - previous.shape[0], 1)))

    def _iterate(self, state) -> None:
        plan, sequence, dt = self.U, self.action_sequence, self.delta_t
        rates = (self.sampler(1, self.K, self.T) + (plan + self.noise_mu)).clamp_(self.u_min, self.u_max)
        actions = sequence + dt * rates  # (1, K, T, nu)
        if self.sample_null_action:
            actions[0, 0] = 0
        actions = self._specific_actions(state, actions).clamp_(self.action_min, self.action_max)
        rates = (actions - sequence) / dt  # what the clipped inputs' rates are
        noise = rates - plan
        smoothness = (self.u_scale * torch.diff(actions, dim=-2)).square().sum(dim=(2, 3))
        costs = (
            self._rollout_costs(state, actions) + self._perturbation_cost(noise)
            + self.w_action_seq_cost * smoothness
        )  # fmt: skip
        weights, feasible = self._weigh(costs)
        if bool(feasible[0]):
            self.U = stages.weighted_plan(rates, weights, feasible, plan[None])[0]  # = U + sum_k omega_k eps_k
            self.action_sequence = sequence + dt * self.U
        self.perturbed_control, self.perturbed_action, self.noise = rates[0], actions[0], noise[0]


class TimeKernel:
    """A kernel ``k(t, t')`` on the time axis of input sequences (for :class:`KMPPI`'s interpolation): called with
    times ``t`` ``(n, d)`` and ``t'`` ``(m, d)`` it returns the Gram matrix ``(n, m)``."""

    def __call__(self, t: torch.Tensor, tk: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError("TimeKernel: a subclass returns the (n, m) Gram matrix of t (n, d) and tk (m, d)")


class RBFKernel(TimeKernel):
    """The squared-exponential kernel ``k(t, t') = exp(-||t - t'||^2 / (2 sigma^2 + 1e-8))``.

    ``t`` ``(n, d)`` (or ``(n,)``) and ``tk`` ``(m, d)`` (or ``(m,)``), any leading batch dimensions shared ->
    ``(.., n, m)``.
    """

    def __init__(self, sigma: float = 1.0):
        self.sigma = _number(sigma, "sigma", positive=True)

    def __repr__(self) -> str:
        return f"RBFKernel(sigma={self.sigma})"

    def __call__(self, t: torch.Tensor, tk: torch.Tensor) -> torch.Tensor:
        t, tk = torch.as_tensor(t), torch.as_tensor(tk)
        t = t[..., None] if t.ndim == 1 else t
        tk = tk[..., None] if tk.ndim == 1 else tk
        distance = (t[..., :, None, :] - tk[..., None, :, :]).square().sum(-1)
        return torch.exp(-distance / (1e-8 + 2 * self.sigma**2))


class KMPPI(MPPI):
    """pytorch_mppi's ``KMPPI``: MPPI over kernel-interpolated support points (Miura et al., "Kernel-Based
    Smoothing for MPPI", 2024).

    The plan is ``n = num_support_pts`` support points ``theta`` ``(n, nu)`` at the times ``t^k = linspace(0, T - 1,
    n)``; the input sequence is their interpolation ``U = K(t, t^k) K(t^k, t^k)^-1 theta`` ``(T, nu)`` at
    ``t = 0 .. T - 1`` with the kernel ``K`` (default :class:`RBFKernel`). One iteration draws
    ``E ~ N(mu, Sigma)`` ``(K, n, nu)`` and

    - points ``P_k = clip(theta + E_k, u_min, u_max)``, inputs ``V_k = clip(W P_k, u_min, u_max)`` (``W`` the
      ``(T, n)`` interpolation matrix), ``eps_k = V_k - U``;
    - cost ``S_k`` as :class:`MPPI` (rollout and ``lambda sum_t U_t^T Sigma^-1 eps_k,t``);
    - ``theta <- sum_k omega_k P_k`` and ``U <- W theta``.

    The shift moves ``U`` one step (ending with ``u_init``) and ``theta`` to its interpolant at ``t^k + 1``; a new
    horizon re-fits ``theta`` to the new support times. Other arguments as :class:`MPPI` (callable dynamics only).
    """

    def __init__(self, *args, num_support_pts: int | None = None, kernel: TimeKernel | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        if self.simulator is not None:
            raise ValueError("dynamics: KMPPI takes callable dynamics; for a simulator use MPPI")
        if num_support_pts is None:
            num_support_pts = max(1, self.T // 2)
        if isinstance(num_support_pts, bool) or not isinstance(num_support_pts, int) or num_support_pts < 1:
            raise ValueError(f"num_support_pts: expected an int >= 1, got {num_support_pts!r}")
        self.interpolation_kernel = RBFKernel() if kernel is None else kernel
        if not callable(self.interpolation_kernel):
            raise ValueError(f"kernel: expected a TimeKernel (t (n, d), tk (m, d)) -> (n, m), got {kernel!r}")
        self.num_support_pts = num_support_pts
        self.theta = torch.zeros((num_support_pts, self.nu), dtype=self.dtype, device=self.d)
        self.prepare_vmap_interpolation()

    def get_params(self) -> str:
        """:meth:`MPPI.get_params` with the number of support points and the kernel."""
        return f"{super().get_params()} num_support_pts={self.num_support_pts} kernel={self.interpolation_kernel!r}"

    def _interpolation(self, t: torch.Tensor, tk: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``W = K(t, t^k) K(t^k, t^k)^-1`` ``(len t, len t^k)`` and ``K(t, t^k)``."""
        gram = self.interpolation_kernel(t[:, None], tk[:, None])
        support = self.interpolation_kernel(tk[:, None], tk[:, None])
        weights = torch.linalg.solve(support, gram, left=False)
        if not bool(torch.isfinite(weights).all()):
            raise ValueError(f"kernel: its Gram matrix of the {tk.shape[0]} support points is singular")
        return weights, gram

    def prepare_vmap_interpolation(self) -> None:
        """Compute the support times ``Tk`` ``(K, n)``, the sequence times ``Hs`` ``(K, T)`` (one row per sample,
        as pytorch_mppi keeps them) and the interpolation matrix for the current horizon and kernel."""
        tk = torch.linspace(0, self.T - 1, self.num_support_pts, dtype=self.dtype, device=self.d)
        t = torch.linspace(0, self.T - 1, self.T, dtype=self.dtype, device=self.d)
        self.Tk, self.Hs = tk.expand(self.K, -1), t.expand(self.K, -1)
        self._weights, self._gram = self._interpolation(t, tk)
        self._shift, _ = self._interpolation(tk + 1, tk)

    def do_kernel_interpolation(
        self, t: torch.Tensor, tk: torch.Tensor, c: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The interpolant through values ``c`` ``(m, nu)`` at ``tk`` ``(m,)``, evaluated at ``t`` ``(n,)``:
        ``(K(t, tk) K(tk, tk)^-1 c`` ``(n, nu)``, ``K(t, tk)`` ``(n, m))``."""
        weights, gram = self._interpolation(torch.as_tensor(t, dtype=self.dtype), torch.as_tensor(tk, dtype=self.dtype))
        return weights @ c, gram

    def deparameterize_to_trajectory_single(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The input sequence ``(T, nu)`` of support points ``theta`` ``(n, nu)``, and ``K(t, t^k)`` ``(T, n)``."""
        if theta.shape != (self.num_support_pts, self.nu):
            raise ValueError(f"theta: expected ({self.num_support_pts}, {self.nu}), got {tuple(theta.shape)}")
        return self._weights @ theta, self._gram

    def deparameterize_to_trajectory_batch(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The input sequences ``(K, T, nu)`` of ``K`` sets of support points ``(K, n, nu)``, and ``K(t, t^k)``
        ``(K, T, n)``."""
        if theta.shape != (self.K, self.num_support_pts, self.nu):
            raise ValueError(f"theta: expected ({self.K}, {self.num_support_pts}, {self.nu}), got {tuple(theta.shape)}")
        return self._weights @ theta, self._gram.expand(self.K, -1, -1)

    def reset(self) -> None:
        """:meth:`MPPI.reset` and the support points back to zero."""
        super().reset()
        self.theta = torch.zeros_like(self.theta)

    def shift_nominal_trajectory(self) -> None:
        """``U`` one step on (ending with ``u_init``) and ``theta`` to its interpolant at ``t^k + 1``."""
        super().shift_nominal_trajectory()
        self.theta = self._shift @ self.theta

    def change_horizon(self, horizon: int) -> None:
        """:meth:`MPPI.change_horizon`, the support times spread over the new horizon, ``theta`` re-fitted to
        them (the old interpolant at the new times) and ``U`` its interpolation."""
        old_tk = self.Tk[0]
        super().change_horizon(horizon)
        tk = torch.linspace(0, self.T - 1, self.num_support_pts, dtype=self.dtype, device=self.d)
        refit, _ = self._interpolation(tk, old_tk)
        self.theta = refit @ self.theta
        self.prepare_vmap_interpolation()
        self.U = self._weights @ self.theta

    def _iterate(self, state) -> None:
        theta = self.theta
        noise = self.sampler(1, self.K, self.num_support_pts) + self.noise_mu  # (1, K, n, nu)
        points = (theta + noise).clamp_(self.u_min, self.u_max)
        actions = self._weights @ points  # (1, K, T, nu)
        if self.sample_null_action:
            actions[0, 0] = 0
        actions = self._specific_actions(state, actions).clamp_(self.u_min, self.u_max)
        noise = actions - self.U
        costs = self._rollout_costs(state, actions) + self._perturbation_cost(noise)
        weights, feasible = self._weigh(costs)
        self.theta = stages.weighted_plan(points, weights, feasible, theta[None])[0]  # theta + sum omega (P - theta)
        self.U = self._weights @ self.theta
        self.noise_theta, self.perturbed_action, self.noise = points[0] - theta, actions[0], noise[0]


class MPPI_Batched(MPPI):  # noqa: N801 (pytorch_mppi's name)
    """pytorch_mppi's ``MPPI_Batched``: N independent problems (environments) solved at once, every step of all
    ``N K`` samples in one dynamics and one cost call ``(N K, nx)``.

    The plans ``U`` ``(N, T, nu)``; one draw ``E ~ N(mu, Sigma)`` ``(K, T, nu)`` is shared by the N problems (as
    pytorch_mppi), ``V_n,k = clip(U_n + E_k, u_min, u_max)``; costs ``S_n,k`` (rollout from state ``x_n`` plus
    ``lambda sum_t U_n,t^T Sigma^-1 eps_n,k,t``), weights ``omega_n,k`` per problem at the temperature ``lambda_``,
    ``U_n <- sum_k omega_n,k V_n,k`` (a problem without a finite cost keeps its plan). ``command(states (N, nx))``
    returns ``(N, nu)`` (``(N, u_per_command, nu)``). For independent noise per problem, time-varying
    temperatures and simulators use the native ``aiflow.mppi.MPPI(..., batch=N)``.
    """

    def __init__(
        self,
        dynamics: Callable,
        running_cost: Callable,
        nx: int,
        noise_sigma: torch.Tensor,
        num_envs: int,
        num_samples: int = 100,
        horizon: int = 15,
        device: str | torch.device = "cpu",
        lambda_: float = 1.0,
        noise_mu: torch.Tensor | None = None,
        u_min: torch.Tensor | float | None = None,
        u_max: torch.Tensor | float | None = None,
        u_init: torch.Tensor | None = None,
        u_scale: float = 1,
        u_per_command: int = 1,
        step_dependent_dynamics: bool = False,
        noise_abs_cost: bool = False,
    ):
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs: expected an int >= 1, got {num_envs!r}")
        if isinstance(dynamics, Simulator):
            raise ValueError("dynamics: MPPI_Batched takes callable dynamics; for simulators use aiflow.mppi.MPPI")
        sigma = torch.as_tensor(noise_sigma)
        nu = 1 if sigma.ndim == 0 else sigma.shape[0]
        zeros = torch.zeros(horizon if isinstance(horizon, int) else 1, nu, dtype=sigma.dtype)
        super().__init__(dynamics, running_cost, nx, noise_sigma, num_samples, horizon, device, lambda_=lambda_,
                         noise_mu=noise_mu, u_min=u_min, u_max=u_max, u_init=u_init, U_init=zeros, u_scale=u_scale,
                         u_per_command=u_per_command, step_dependent_dynamics=step_dependent_dynamics,
                         noise_abs_cost=noise_abs_cost)  # fmt: skip
        self.N = num_envs
        self.reset()

    def get_params(self) -> str:
        """:meth:`MPPI.get_params` with the number of problems."""
        return f"N={self.N} {super().get_params()}"

    def reset(self) -> None:
        """Every plan a fresh draw of the noise ``(N, T, nu)``."""
        self.U = self.sampler(1, self.N, self.T)[0] + self.noise_mu

    def shift_nominal_trajectory(self) -> None:
        """Every plan one step on, ending with ``u_init``."""
        self.U = torch.roll(self.U, -1, dims=1)
        self.U[:, -1] = self.u_init

    def change_horizon(self, horizon: int) -> None:
        """Truncate the plans to ``horizon`` steps or extend them with ``u_init``."""
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < max(1, self.u_per_command):
            raise ValueError(f"horizon: expected an int >= max(1, u_per_command={self.u_per_command}), got {horizon!r}")
        if horizon < self.U.shape[1]:
            self.U = self.U[:, :horizon]
        elif horizon > self.U.shape[1]:
            extension = self.u_init.expand(self.N, horizon - self.U.shape[1], self.nu)
            self.U = torch.cat((self.U, extension), dim=1)
        self.T = horizon

    def command(self, states, shift_nominal_trajectory: bool = True, info: Any = None) -> torch.Tensor:
        """One iteration for every problem from ``states`` ``(N, nx)``; the first inputs ``(N, nu)``
        (``(N, u_per_command, nu)``); without autograd, as :meth:`MPPI.command`."""
        with torch.no_grad():
            return self._command(states, shift_nominal_trajectory, info)

    def _command(self, states, shift_nominal_trajectory: bool, info: Any) -> torch.Tensor:
        self.info = info
        states = torch.as_tensor(states).to(dtype=self.dtype, device=self.d)
        if states.shape != (self.N, self.nx):
            raise ValueError(f"states: expected (num_envs, nx) = ({self.N}, {self.nx}), got {tuple(states.shape)}")
        if not bool(torch.isfinite(states).all()):
            raise ValueError("states: contains NaN or inf")
        if shift_nominal_trajectory:
            self.shift_nominal_trajectory()
        self.state = states
        N, K, T, nu = self.N, self.K, self.T, self.nu
        noise = self.sampler(1, K, T) + self.noise_mu  # (1, K, T, nu): one draw for all problems
        controls = (self.U[:, None] + noise).clamp_(self.u_min, self.u_max)  # (N, K, T, nu)
        eps = controls - self.U[:, None]
        starts = states[:, None].expand(N, K, self.nx).reshape(N * K, self.nx)
        step_costs, _ = self.model(starts, controls.reshape(1, N * K, T, nu))
        costs = step_costs.reshape(N, K, T).sum(-1) + self._perturbation_cost(eps, self.U[:, None])
        weights, feasible = self._weigh(costs)
        self.U = stages.weighted_plan(controls, weights, feasible, self.U)
        self.perturbed_action, self.noise = controls, eps
        action = self._bounded(self.U[:, : self.u_per_command])
        return action[:, 0] if self.u_per_command == 1 else action

    def get_rollouts(self, state, num_rollouts: int = 1, U: torch.Tensor | None = None):
        """Not part of pytorch_mppi's ``MPPI_Batched``: roll one problem's plan out with :class:`MPPI`."""
        raise NotImplementedError("get_rollouts: MPPI_Batched has none (pytorch_mppi's neither); use MPPI")

    def _weigh(self, costs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        weights, feasible = super()._weigh(costs)
        if self.N == 1:  # keep the (N, K) layout for one problem too
            self.cost_total, self.omega = costs, weights
            self.cost_total_non_zero = self.cost_total_non_zero[None]
        return weights, feasible


def handle_batch_input(n: int = 2) -> Callable:
    """pytorch_mppi's decorator for a function of ``n``-dimensional tensors (e.g. ``n = 2``: ``(B, x)`` rows).

    Tensor arguments with more than ``n`` dimensions ``(b_1, .., b_j, d_1, .., d_{n-1})`` are flattened to
    ``(b_1 .. b_j, d_1, .., d_{n-1})`` for the call, and every tensor result ``(b_1 .. b_j, ...)`` is given back the
    batch dimensions (``(b_1, .., b_j, ...)``: a result of ``n`` dimensions keeps its last ``n - 1``, a smaller one
    becomes ``(b_1, .., b_j)``); arguments with fewer than ``n`` dimensions get leading ones for the call, removed
    from the results. The first tensor argument decides.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n: expected an int >= 1, got {n!r}")

    def decorate(function: Callable) -> Callable:
        @functools.wraps(function)
        def wrapper(*args, **kwargs):
            first = next((a for a in args if isinstance(a, torch.Tensor)), None)
            if first is None or first.ndim == n:
                return function(*args, **kwargs)
            if first.ndim < n:
                missing = n - first.ndim
                args = [a.reshape(*([1] * missing), *a.shape) if isinstance(a, torch.Tensor) else a for a in args]

                def restore(value):
                    if isinstance(value, torch.Tensor) and value.ndim >= missing:
                        return value.reshape(value.shape[missing:])
                    return value
            else:
                batch = first.shape[: first.ndim - n + 1]
                args = [a.reshape(-1, *a.shape[a.ndim - n + 1 :]) if isinstance(a, torch.Tensor) and a.ndim > n else a
                        for a in args]  # fmt: skip

                def restore(value):
                    if not isinstance(value, torch.Tensor) or value.ndim == 0:
                        return value
                    return value.reshape(*batch, *value.shape[1:])

            result = function(*args, **kwargs)
            if isinstance(result, tuple):
                return tuple(restore(v) for v in result)
            return restore(result)

        return wrapper

    return decorate


def run_mppi(mppi, env, retrain_dynamics: Callable, retrain_after_iter: int = 50, iter: int = 1000,
             render: bool = True) -> tuple[float, torch.Tensor]:  # fmt: skip
    """pytorch_mppi's closed loop on a gym-style ``env``: ``iter`` times, command from ``env.unwrapped.state``,
    ``env.step(action.cpu().numpy())`` and sum the rewards; every ``retrain_after_iter`` steps call
    ``retrain_dynamics(dataset)`` with the last ``(state, action)`` pairs ``(retrain_after_iter, nx + nu)``.
    Returns ``(total_reward, dataset)``."""
    dataset = torch.zeros((retrain_after_iter, mppi.nx + mppi.nu), dtype=mppi.U.dtype, device=mppi.d)
    total_reward = 0.0
    for i in range(iter):
        state = env.unwrapped.state.copy()
        action = mppi.command(state)
        result = env.step(action.cpu().numpy())
        total_reward += float(result[1])
        if render:
            env.render()
        row = i % retrain_after_iter
        if row == 0 and i > 0:
            retrain_dynamics(dataset)
            dataset.zero_()
        dataset[row, : mppi.nx] = torch.as_tensor(state, dtype=mppi.U.dtype)
        dataset[row, mppi.nx :] = action
    return total_reward, dataset
