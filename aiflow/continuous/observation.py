"""Observation models ``g(mu_x)``: what each sensor should read given a belief about the joint state.

All models map a belief ``(B, 2, n)`` = ``[mu, mu']`` to a predicted reading ``(B, m)`` and provide ``vjp``, the
closed-form product ``J^T v`` with their Jacobian ``J = dg/dmu_x``; this is the fast path of the belief update,
checked against autograd in the tests.
"""

from __future__ import annotations

import torch
from torch import nn

from aiflow.continuous._validation import positive_int


def check_belief(belief: torch.Tensor, joints: int) -> None:
    """Raise ValueError unless ``belief`` is a floating ``(B, 2, joints)`` tensor (a shape check, no reduction)."""
    if not isinstance(belief, torch.Tensor) or belief.ndim != 3 or belief.shape[1:] != (2, joints):
        got = tuple(belief.shape) if isinstance(belief, torch.Tensor) else type(belief).__name__
        raise ValueError(f"belief: expected a (B, 2, {joints}) tensor [mu, mu'], got {got}")
    if not belief.is_floating_point():
        raise ValueError(f"belief: expected a floating tensor, got dtype {belief.dtype}")


class ObservationModel(nn.Module):
    """Base class: ``forward(belief (B, 2, n)) -> (B, m)``; ``vjp(belief, v (B, m)) -> J^T v (B, 2, n)``."""

    reading_dim: int

    def vjp(self, belief: torch.Tensor, cotangent: torch.Tensor) -> torch.Tensor:
        """``J^T v`` by autograd (subclasses override with a closed form)."""
        with torch.enable_grad():
            belief = belief.detach().requires_grad_(True)
            (grad,) = torch.autograd.grad(self(belief), belief, cotangent)
        return grad


class JointObservation(ObservationModel):
    """Identity encoder of one order of the belief: ``g(mu_x) = mu^(order)`` (0 = position, 1 = velocity)."""

    def __init__(self, num_joints: int, order: int = 0) -> None:
        super().__init__()
        if isinstance(order, bool) or order not in (0, 1):
            raise ValueError(f"order: expected 0 (position) or 1 (velocity), got {order!r}")
        self.order = int(order)
        self.reading_dim = positive_int(num_joints, "num_joints")

    def forward(self, belief: torch.Tensor) -> torch.Tensor:
        """``g(mu_x) = mu^(order)`` ``(B, n)`` from the belief ``(B, 2, n)``."""
        check_belief(belief, self.reading_dim)
        return belief[:, self.order]

    def vjp(self, belief: torch.Tensor, cotangent: torch.Tensor) -> torch.Tensor:
        """``v^T dg/dmu_x`` ``(B, 2, n)``: the cotangent ``v`` ``(B, n)`` placed on the observed order."""
        out = torch.zeros_like(belief)
        out[:, self.order] = cotangent
        return out


class GPCameraModel(ObservationModel):
    """Predictive mean of an exact GP per camera coordinate, as a function of the believed joint position.

        g_v(q)_c = m_c + sum_i k_c(q, q_i) alpha_{i,c},   k_c(q, q') = s_c^2 exp(-1/2 sum_j (q_j - q'_j)^2 / l_{c,j}^2),
        alpha_c = (K_c + sigma_c^2 I)^-1 (y_c - m_c),

    i.e. the squared-exponential kernel with ARD length scales ``l_c`` ``(n,)``, signal variance ``s_c^2`` and
    noise variance ``sigma_c^2`` per output ``c``. Build it with :func:`fit_gp_camera` (gpytorch, marginal
    likelihood); the mean is plain torch, differentiable in q, with a closed-form Jacobian.

    Buffers: ``inputs`` ``(N, n)``, ``weights`` (alpha) ``(N, m)``, ``mean`` ``(m,)``, ``lengthscale`` ``(m, n)``,
    ``outputscale`` ``(m,)``.
    """

    def __init__(
        self,
        inputs: torch.Tensor,
        weights: torch.Tensor,
        mean: torch.Tensor,
        lengthscale: torch.Tensor,
        outputscale: torch.Tensor,
    ) -> None:
        super().__init__()
        for name, value in (
            ("inputs", inputs),
            ("weights", weights),
            ("mean", mean),
            ("lengthscale", lengthscale),
            ("outputscale", outputscale),
        ):
            if not isinstance(value, torch.Tensor) or not value.is_floating_point() or not torch.isfinite(value).all():
                raise ValueError(f"{name}: expected a finite floating tensor, got {value!r:.80}")
        ranks = (inputs.ndim, weights.ndim, mean.ndim, lengthscale.ndim, outputscale.ndim)
        if ranks != (2, 2, 1, 2, 1):
            shapes = "/".join(str(tuple(t.shape)) for t in (inputs, weights, mean, lengthscale, outputscale))
            raise ValueError(
                f"inputs/weights/mean/lengthscale/outputscale: expected (N, n)/(N, m)/(m,)/(m, n)/(m,), got {shapes}"
            )
        n_points, n_joints = inputs.shape
        m = weights.shape[-1]
        shapes_ok = weights.shape == (n_points, m) and mean.shape == (m,) and lengthscale.shape == (m, n_joints)
        if not shapes_ok or outputscale.shape != (m,) or min(n_points, n_joints, m) < 1:
            raise ValueError(
                "weights/mean/lengthscale/outputscale: expected (N, m)/(m,)/(m, n)/(m,) with N, n, m >= 1, got "
                f"{tuple(weights.shape)}/{tuple(mean.shape)}/{tuple(lengthscale.shape)}/{tuple(outputscale.shape)}"
            )
        if (lengthscale <= 0).any() or (outputscale <= 0).any():
            raise ValueError("lengthscale and outputscale: expected positive values")
        self.register_buffer("inputs", inputs)
        self.register_buffer("weights", weights)
        self.register_buffer("mean", mean)
        self.register_buffer("lengthscale", lengthscale)
        self.register_buffer("outputscale", outputscale)
        self.reading_dim = m

    def _evaluate(self, belief: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean ``(B, m)`` and Jacobian ``(B, m, n)`` from one kernel evaluation, cached for the same belief
        tensor (the estimator asks for ``g``, ``J^T v`` and ``diag(J^T P J)`` at one belief in one step)."""
        key = (id(belief), belief._version, belief.requires_grad)
        cache = self.__dict__.setdefault("_cache", [])
        for entry in cache:
            if entry[0] == key and entry[1] is belief:
                return entry[2], entry[3]
        position = belief[:, 0]
        # difference (B, m, N, n) scaled by the length scales of each output
        difference = (position[:, None, None, :] - self.inputs[None, None]) / self.lengthscale[None, :, None, :]
        kernel = self.outputscale[None, :, None] * torch.exp(-0.5 * difference.square().sum(-1))  # (B, m, N)
        weighted = kernel * self.weights.T[None]  # (B, m, N)
        mean = self.mean + weighted.sum(-1)
        jacobian = -(weighted[..., None] * difference).sum(-2) / self.lengthscale[None]
        if not torch.is_grad_enabled() or not belief.requires_grad:
            cache.insert(0, (key, belief, mean, jacobian))
            del cache[4:]  # several estimators may share one camera model
        return mean, jacobian

    def predict_position(self, position: torch.Tensor) -> torch.Tensor:
        """Predictive mean ``(B, m)`` at joint positions ``(B, n)``."""
        if not isinstance(position, torch.Tensor) or position.ndim != 2 or position.shape[1] != self.inputs.shape[1]:
            raise ValueError(f"position: expected a (B, {self.inputs.shape[1]}) tensor, got {position!r:.80}")
        return self._evaluate(torch.stack((position, torch.zeros_like(position)), 1).to(self.inputs))[0]

    def forward(self, belief: torch.Tensor) -> torch.Tensor:
        """GP predictive mean ``g_v(mu) = k(mu, Q) alpha`` ``(B, m)`` at the belief's position ``mu`` ``(B, 2, n)``."""
        check_belief(belief, self.inputs.shape[1])
        return self._evaluate(belief)[0]

    def jacobian(self, position: torch.Tensor, belief: torch.Tensor | None = None) -> torch.Tensor:
        """``d g_v / d q`` ``(B, m, n)``: ``-sum_i alpha_i k(q, q_i) (q - q_i) / l^2`` (pass ``belief`` to reuse
        the cached evaluation)."""
        if belief is None:
            belief = torch.stack((position, torch.zeros_like(position)), 1)
        return self._evaluate(belief)[1]

    def vjp(self, belief: torch.Tensor, cotangent: torch.Tensor) -> torch.Tensor:
        """``v^T dg_v/dmu_x`` ``(B, 2, n)``: ``v`` ``(B, m)`` times the GP Jacobian, on the position order only."""
        out = torch.zeros_like(belief)
        out[:, 0] = (cotangent[..., None] * self._evaluate(belief)[1]).sum(1)
        return out


class CameraGPRegression(nn.Module):
    """Exact GP regression of the camera readings on the joint positions, one independent GP per coordinate ``c``
    (a gpytorch batch of ``m`` GPs): constant mean ``m_c``, ARD squared-exponential kernel ``s_c^2, l_c`` ``(n,)``
    and Gaussian noise ``sigma_c^2``. Hyper-parameters ``theta`` are fitted by maximising

        log p(Y | Q, theta) = sum_c log N(y_c; m_c 1, K_c + sigma_c^2 I)

    (:meth:`negative_log_likelihood` is the objective, :func:`fit_gp_camera` a plain Adam fit and
    :class:`aiflow.learn.GPCameraFit` the same fit under a Lightning Trainer); :meth:`freeze` returns the
    predictive mean as a :class:`GPCameraModel`.

    Parameters
    ----------
    positions : ``(N, n)`` joint configurations ``q_i``
    readings : ``(N, m)`` camera readings ``y_v,i``.
    Initialisation: ``m_c`` = mean of ``y_c``, ``s_c^2`` = variance of ``y_c``, gpytorch defaults otherwise.
    """

    def __init__(self, positions: torch.Tensor, readings: torch.Tensor) -> None:
        super().__init__()
        import gpytorch

        if not isinstance(positions, torch.Tensor) or not isinstance(readings, torch.Tensor):
            raise ValueError("positions/readings: expected torch tensors (N, n) and (N, m)")
        if positions.ndim != 2 or readings.ndim != 2 or positions.shape[0] != readings.shape[0]:
            raise ValueError(
                f"positions/readings: expected (N, n) and (N, m), got {tuple(positions.shape)}/{tuple(readings.shape)}"
            )
        if positions.shape[0] < 2:
            raise ValueError(f"positions/readings: expected at least 2 points, got {positions.shape[0]}")
        if not (torch.isfinite(positions).all() and torch.isfinite(readings).all()):
            raise ValueError("positions/readings: expected finite values")
        n_joints, m = positions.shape[1], readings.shape[1]
        batch = torch.Size([m])
        x = positions.detach().clone()
        y = readings.detach().to(x.dtype).T.contiguous()  # (m, N)

        class _ExactGP(gpytorch.models.ExactGP):
            def __init__(self, likelihood):
                super().__init__(x, y, likelihood)
                self.mean_module = gpytorch.means.ConstantMean(batch_shape=batch)
                self.covar_module = gpytorch.kernels.ScaleKernel(
                    gpytorch.kernels.RBFKernel(ard_num_dims=n_joints, batch_shape=batch), batch_shape=batch
                )

            def forward(self, inputs):
                return gpytorch.distributions.MultivariateNormal(self.mean_module(inputs), self.covar_module(inputs))

        self.likelihood = gpytorch.likelihoods.GaussianLikelihood(batch_shape=batch).to(x.dtype)
        self.model = _ExactGP(self.likelihood).to(x.dtype)
        with torch.no_grad():
            self.model.mean_module.constant.copy_(y.mean(-1))
            self.model.covar_module.outputscale = y.var(-1).clamp_min(1e-6)
        self.marginal = gpytorch.mlls.ExactMarginalLogLikelihood(self.likelihood, self.model)
        self.register_buffer("positions", x)
        self.register_buffer("targets", y)
        # gpytorch shares constraint transforms between models: a frozen (eval) model elsewhere must not leave
        # this one half in eval mode
        self.train()

    def negative_log_likelihood(self) -> torch.Tensor:
        """The fitting objective, 0-d: ``-(1/N) log p(Y | Q, theta)`` (gpytorch's exact marginal log likelihood
        per data point, summed over the ``m`` coordinates)."""
        self.model.train()
        self.likelihood.train()
        return -self.marginal(self.model(self.positions), self.targets).sum()

    def log_marginal_likelihood(self) -> float:
        """``log p(Y | Q, theta)`` at the current hyper-parameters (total over points and coordinates)."""
        with torch.no_grad():
            return -float(self.negative_log_likelihood()) * self.positions.shape[0]

    def freeze(self) -> GPCameraModel:
        """The predictive mean at the current hyper-parameters as a :class:`GPCameraModel` (weights
        ``alpha_c = (K_c + sigma_c^2 I)^-1 (y_c - m_c)`` by Cholesky); the gpytorch model is kept on it as
        ``gpytorch_model`` (eval mode), with ``noise_variance`` ``(m,)`` and ``log_marginal_likelihood``."""
        log_marginal_likelihood = self.log_marginal_likelihood()
        model, x, y = self.model, self.positions, self.targets
        n_points, n_joints = x.shape
        m = y.shape[0]
        model.eval()
        self.likelihood.eval()
        with torch.no_grad():
            lengthscale = model.covar_module.base_kernel.lengthscale.reshape(m, n_joints).clone()
            outputscale = model.covar_module.outputscale.reshape(m).clone()
            noise = self.likelihood.noise.reshape(m).clone()
            mean = model.mean_module.constant.reshape(m).clone()
            difference = (x[None, :, None, :] - x[None, None, :, :]) / lengthscale[:, None, None, :]
            gram = outputscale[:, None, None] * torch.exp(-0.5 * difference.square().sum(-1))
            gram = gram + noise[:, None, None] * torch.eye(n_points, dtype=x.dtype, device=x.device)
            weights = torch.cholesky_solve((y - mean[:, None])[..., None], torch.linalg.cholesky(gram))[..., 0]
        camera = GPCameraModel(x.clone(), weights.T.contiguous(), mean, lengthscale, outputscale)
        # kept (not as a sub-module) for comparison with gpytorch's own predictive mean
        object.__setattr__(camera, "gpytorch_model", model)
        camera.noise_variance = noise
        camera.log_marginal_likelihood = log_marginal_likelihood
        return camera


def fit_gp_camera(
    positions: torch.Tensor, readings: torch.Tensor, iterations: int = 150, learning_rate: float = 0.1
) -> GPCameraModel:
    """Fit an exact GP (gpytorch, ARD squared-exponential kernel) per camera coordinate by maximising the exact
    marginal likelihood ``log p(y | q, theta)`` (:class:`CameraGPRegression`) with ``iterations`` Adam steps of
    size ``learning_rate``, then freeze its predictive mean into a :class:`GPCameraModel`.

    Parameters
    ----------
    positions : ``(N, n)`` joint configurations ``q_i``
    readings : ``(N, m)`` camera readings ``y_v,i``.
    """
    if not isinstance(iterations, int) or iterations < 0:
        raise ValueError(f"iterations: expected a non-negative int, got {iterations!r}")
    if not learning_rate > 0:
        raise ValueError(f"learning_rate: expected > 0, got {learning_rate!r}")
    regression = CameraGPRegression(positions, readings)
    optimizer = torch.optim.Adam(regression.parameters(), lr=learning_rate)
    with torch.enable_grad():
        for _ in range(iterations):
            optimizer.zero_grad()
            regression.negative_log_likelihood().backward()
            optimizer.step()
    return regression.freeze()
