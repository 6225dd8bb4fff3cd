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
``SMPPI``, ``KMPPI`` and ``MPPI_Batched`` have no matching aiflow sampler or update: constructing one raises
``NotImplementedError`` saying what to use instead.
"""

from __future__ import annotations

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
from physics.protocol import Simulator

__all__ = ["KMPPI", "MPPI", "MPPI_Batched", "SMPPI", "SpecificActionSampler", "StateSpaceRollout", "run_mppi"]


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
    bound = torch.as_tensor(value).to(dtype=dtype, device=device)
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
        noise_sigma = torch.as_tensor(noise_sigma)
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
        self.lambda_ = temperature
        # aiflow's sampler validates Sigma (symmetric positive definite) and draws L z from the global generator
        self.sampler = GaussianSampler(nu, noise_sigma.to(device), dtype=self.dtype, device=device)
        self.noise_sigma = noise_sigma
        if noise_mu is None:
            noise_mu = torch.zeros(nu, dtype=self.dtype)
        self.noise_mu = torch.as_tensor(noise_mu).to(dtype=self.dtype, device=device).reshape(-1)
        if self.noise_mu.shape != (nu,):
            raise ValueError(f"noise_mu: expected ({nu},), got {tuple(self.noise_mu.shape)}")
        self.u_init = torch.zeros(nu, dtype=self.dtype, device=device) if u_init is None else u_init
        self.u_init = torch.as_tensor(self.u_init).to(dtype=self.dtype, device=device).reshape(-1)
        if self.u_init.shape != (nu,) or not bool(torch.isfinite(self.u_init).all()):
            raise ValueError(f"u_init: expected finite values of shape ({nu},), got {tuple(self.u_init.shape)}")

        if u_max is not None and u_min is None:
            u_max = _as_bound(u_max, "u_max", nu, self.dtype, device)
            u_min = -u_max
        elif u_min is not None and u_max is None:
            u_min = _as_bound(u_min, "u_min", nu, self.dtype, device)
            u_max = -u_min
        if u_min is None:
            self.u_min = torch.tensor(-math.inf, dtype=self.dtype, device=device)
            self.u_max = torch.tensor(math.inf, dtype=self.dtype, device=device)
        else:
            self.u_min = _as_bound(u_min, "u_min", nu, self.dtype, device)
            self.u_max = _as_bound(u_max, "u_max", nu, self.dtype, device)
            if bool((self.u_min > self.u_max).any()):
                raise ValueError(f"u_min, u_max: expected u_min <= u_max, got {self.u_min} and {self.u_max} "
                                 "(one bound alone is mirrored: u_max = -u_min)")  # fmt: skip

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
            self.U = torch.as_tensor(U_init).to(dtype=self.dtype, device=device).clone()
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
        state = torch.as_tensor(state).to(dtype=self.dtype, device=self.d)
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
            first = int(self.sample_null_action)
            actions = torch.as_tensor(self.specific_action_sampler.sample_trajectories(state, self.info))
            actions = actions.to(dtype=self.dtype, device=self.d).reshape(-1, self.T, self.nu)
            if first + actions.shape[0] > self.K:
                raise ValueError(f"specific_action_sampler: {actions.shape[0]} sequences do not fit in K={self.K}")
            controls[0, first : first + actions.shape[0]] = actions
            self.specific_action_sampler.register_sample_start_end(first, first + actions.shape[0])
            if u_min is not None or u_max is not None:
                controls.clamp_(u_min, u_max)
        return controls

    def _perturbation_cost(self, noise: torch.Tensor) -> torch.Tensor:
        """pytorch_mppi's ``lambda sum_t U_t^T Sigma^-1 eps_t`` ``(1, K)`` of the noise ``eps`` ``(1, K, T, nu)``."""
        noise = noise.abs() if self.noise_abs_cost else noise
        if self._diagonal_sigma:
            action_cost = self.lambda_ * noise * torch.diagonal(self.noise_sigma_inv)
        else:
            action_cost = self.lambda_ * noise @ self.noise_sigma_inv
        return torch.sum(self.U * action_cost, dim=(2, 3))

    def command(self, state, shift_nominal_trajectory: bool = True, info: Any = None) -> torch.Tensor:
        """Shift the plan (unless ``shift_nominal_trajectory`` is False: refine it in place), run one iteration
        from ``state`` (``(nx,)``, or ``(K, nx)`` start states, one per sample; a TensorDict for a simulator) and
        return the first input ``(nu,)`` (``(u_per_command, nu)`` if ``u_per_command > 1``)."""
        self.info = info
        if shift_nominal_trajectory:
            self.shift_nominal_trajectory()
        self.state = state = self._observe(state)
        controls = self._sample(state)
        step_costs, terminal = self.model(state, controls)
        noise = controls - self.U
        costs = stages.discounted_costs(step_costs, terminal, 1.0) + self._perturbation_cost(noise)
        lambda_ = torch.full((1,), float(self.lambda_), dtype=costs.dtype, device=costs.device)
        weights, eta, feasible = importance_weights(costs, lambda_)
        self.U = stages.weighted_plan(controls, weights, feasible, self.U[None])[0]
        self.feasible = bool(feasible[0])
        self.cost_total, self.omega = costs[0], weights[0]
        self.cost_total_non_zero = weights[0] * eta[0]
        self.perturbed_action, self.noise = controls[0], noise[0]
        if self.simulator is None:
            self.states = self.model.states
            self.actions = None if self.model.actions is None else self.model.actions / self.u_scale
        else:
            self.states, self.actions = self.model.last_rollout.states, controls
        action = self.U[: self.u_per_command].clone()
        return action[0] if self.u_per_command == 1 else action

    def get_rollouts(self, state, num_rollouts: int = 1, U: torch.Tensor | None = None):
        """The states ``(num_rollouts, T, nx)`` visited under ``U`` (default the plan) from ``state`` (``(nx,)``
        or ``(num_rollouts, nx)``); for a simulator, its states TensorDict ``(num_rollouts, T)``."""
        controls = self.get_action_sequence() if U is None else torch.as_tensor(U).to(dtype=self.dtype, device=self.d)
        if self.simulator is not None:
            if num_rollouts > self.simulator.num_worlds:
                raise ValueError(f"num_rollouts: at most the simulator's {self.simulator.num_worlds} worlds")
            self.simulator.reset(state)
            tiled = controls[None].expand(self.simulator.num_worlds, *controls.shape).contiguous()
            return self.simulator.rollout(tiled).states[:num_rollouts]
        state = torch.as_tensor(state).to(dtype=self.dtype, device=self.d).reshape(-1, self.nx)
        if state.shape[0] == 1:
            state = state.expand(num_rollouts, -1)
        if state.shape[0] != num_rollouts:
            raise ValueError(f"state: expected (nx,) or (num_rollouts, nx) = ({num_rollouts}, {self.nx}), "
                             f"got {tuple(state.shape)}")  # fmt: skip
        return self.model.trajectory(state, controls)


def _not_here(name: str, instead: str):
    def __init__(self, *args, **kwargs):
        raise NotImplementedError(f"{name}: aiflow has no matching sampler or update; {instead}")

    doc = f"pytorch_mppi's ``{name}``: not available on aiflow's engine (constructing it raises); {instead}."
    return type(name, (), {"__init__": __init__, "__doc__": doc, "__module__": __name__})


SMPPI = _not_here(
    "SMPPI",
    "for smooth inputs use aiflow.mppi.MPPI(sampler='halton', num_knots=...) (Halton-spline noise) or put a cost "
    "on input differences in running_cost",
)
KMPPI = _not_here(
    "KMPPI",
    "aiflow.mppi.MPPI(sampler='halton', num_knots=...) draws smooth noise through knots (natural cubic splines), "
    "but it updates the plan itself, not kernel support points",
)
MPPI_Batched = _not_here(
    "MPPI_Batched",
    "aiflow.mppi.MPPI(batch=N) solves N problems in one batched rollout (with independent noise per problem)",
)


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
