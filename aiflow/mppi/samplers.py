"""Noise samplers for MPPI: i.i.d. Gaussian and Halton splines.

Both draw perturbations ``E`` of shape ``(B, K, T, m)`` with zero mean and per-step covariance ``Sigma`` (m x m):
B independent problems (candidates of a tuner, modes of M3P2I), K samples, T steps, m inputs.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from aiflow._validation import floating_dtype
from aiflow.mppi.validation import real_tensor, seed_value, torch_device


def _count(value, name: str) -> int:
    """``value`` if it is an int >= 1 (bools are not counts)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name}: expected an int >= 1, got {value!r}")
    return value


def _covariance_factor(noise_sigma: torch.Tensor | float, control_dim: int, dtype, device) -> torch.Tensor:
    """Cholesky factor L of Sigma (m, m); accepts a scalar std, an (m,) vector of stds or an (m, m) covariance."""
    sigma = real_tensor(noise_sigma, "noise_sigma", dtype, device)
    if sigma.ndim == 0:
        sigma = sigma.expand(control_dim)
    if sigma.ndim == 1:
        if sigma.shape != (control_dim,):
            raise ValueError(f"noise_sigma: expected {control_dim} standard deviations, got shape {tuple(sigma.shape)}")
        if not torch.all(torch.isfinite(sigma)) or torch.any(sigma <= 0):
            raise ValueError("noise_sigma: standard deviations must be finite and > 0")
        return torch.diag(sigma)
    if sigma.shape != (control_dim, control_dim):
        raise ValueError(f"noise_sigma: expected a ({control_dim}, {control_dim}) covariance, got {tuple(sigma.shape)}")
    if not bool(torch.isfinite(sigma).all()):  # Cholesky factors an infinite variance into inf and NaN noise
        raise ValueError("noise_sigma: covariance must be finite (no NaN or inf)")
    try:
        return torch.linalg.cholesky(sigma)
    except RuntimeError as error:
        raise ValueError("noise_sigma: covariance must be symmetric positive definite") from error


class NoiseSampler(nn.Module):
    """The per-step noise covariance shared by the samplers: ``Sigma = L L^T`` with the Cholesky factor
    ``scale_tril`` L ``(m, m)`` (buffer), kept as the stds ``diag(L)`` where Sigma is diagonal (a scale instead of
    a matrix product when drawing)."""

    def _init_noise(self, noise_sigma: torch.Tensor | float, control_dim: int, dtype, device) -> None:
        floating_dtype(dtype)
        torch_device(device)
        self.register_buffer("scale_tril", _covariance_factor(noise_sigma, control_dim, dtype, device))
        self.register_buffer("_stds", torch.diagonal(self.scale_tril).clone())
        self._diagonal = bool(torch.equal(self.scale_tril, torch.diag(self._stds)))

    def set_noise_sigma(self, noise_sigma: torch.Tensor | float) -> None:
        """Replace Sigma in place (a scalar std, ``(m,)`` stds or an ``(m, m)`` covariance, as at construction;
        validated the same way), e.g. from a tuner or a live slider; the next draw uses it."""
        factor = _covariance_factor(noise_sigma, self.control_dim, self.scale_tril.dtype, self.scale_tril.device)
        self.scale_tril.copy_(factor)
        self._stds.copy_(torch.diagonal(factor))
        self._diagonal = bool(torch.equal(factor, torch.diag(self._stds)))

    @property
    def covariance(self) -> torch.Tensor:
        """Per-step Sigma ``(m, m)``."""
        return self.scale_tril @ self.scale_tril.T


class GaussianSampler(NoiseSampler):
    """i.i.d. Gaussian noise ``E[b, k, t] = L z``, ``z ~ N(0, I_m)``, so ``cov(E[b, k, t]) = Sigma = L L^T``.

    Parameters
    ----------
    control_dim : int
        m.
    noise_sigma : float | Tensor
        scalar std, ``(m,)`` stds or ``(m, m)`` covariance Sigma.
    """

    def __init__(self, control_dim: int, noise_sigma: torch.Tensor | float, dtype=torch.float32, device="cpu"):
        super().__init__()
        self.control_dim = _count(control_dim, "control_dim")
        self._init_noise(noise_sigma, control_dim, dtype, device)

    def forward(
        self,
        batch: int,
        samples: int,
        horizon: int,
        generator: torch.Generator | None = None,
        out: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Draw ``E`` ``(batch, samples, horizon, m)``; into ``out`` (a tensor of that shape, the noise's dtype and
        device, e.g. a persistent buffer a captured launch reads) where given, with the same values."""
        z = torch.randn(
            batch,
            samples,
            horizon,
            self.control_dim,
            generator=generator,
            dtype=self.scale_tril.dtype,
            device=self.scale_tril.device,
            out=out,
        )
        if self._diagonal:  # independent inputs: a scale instead of a matrix product
            return z.mul_(self._stds)
        coloured = z @ self.scale_tril.T
        return coloured if out is None else out.copy_(coloured)


_PRIMES = (
    2,
    3,
    5,
    7,
    11,
    13,
    17,
    19,
    23,
    29,
    31,
    37,
    41,
    43,
    47,
    53,
    59,
    61,
    67,
    71,
    73,
    79,
    83,
    89,
    97,
    101,
    103,
    107,
    109,
    113,
    127,
    131,
    137,
    139,
    149,
    151,
    157,
    163,
    167,
    173,
    179,
    181,
    191,
    193,
    197,
    199,
)


def halton(indices: torch.Tensor, dims: int) -> torch.Tensor:
    """Halton points ``h_d(i) = sum_j digit_j(i; p_d) p_d^-(j+1)`` (radical inverse in prime base p_d).

    Parameters
    ----------
    indices : Tensor
        ``(N,)`` non-negative integer indices i.
    dims : int
        number of dimensions (at most ``len(_PRIMES)``).

    Returns
    -------
    Tensor ``(N, dims)`` in [0, 1), float64.
    """
    if isinstance(dims, bool) or not isinstance(dims, int) or not 1 <= dims <= len(_PRIMES):
        raise ValueError(f"dims: expected an int in [1, {len(_PRIMES)}] (Halton dimensions supported), got {dims!r}")
    i = indices.to(torch.int64)
    if i.ndim != 1 or (i.numel() and int(i.min()) < 0):
        raise ValueError(f"indices: expected (N,) non-negative integers, got shape {tuple(i.shape)}")
    out = torch.zeros(i.shape[0], dims, dtype=torch.float64, device=i.device)
    max_index = int(i.max().item()) if i.numel() else 0
    for d in range(dims):  # loop over dimensions and digits, never over points
        base = _PRIMES[d]
        n = i.clone()
        factor = 1.0 / base
        for _ in range(max(1, int(math.log(max_index + 1, base)) + 2)):
            out[:, d] += (n % base).to(torch.float64) * factor
            n = n // base
            factor /= base
    return out


def natural_cubic_spline_basis(knot_times: torch.Tensor, eval_times: torch.Tensor) -> torch.Tensor:
    """Matrix ``A`` ``(T, n)`` with ``s(eval_times) = A y`` for the natural cubic spline through ``(knot_times, y)``.

    The spline is linear in the knot values y, so interpolating each unit vector gives one column of A.
    Second derivatives M solve the tridiagonal system ``h_{j-1} M_{j-1} + 2 (h_{j-1} + h_j) M_j + h_j M_{j+1} =
    6 ((y_{j+1} - y_j) / h_j - (y_j - y_{j-1}) / h_{j-1})`` with ``M_0 = M_{n-1} = 0``.
    """
    x = knot_times.to(torch.float64)
    if x.ndim != 1 or x.shape[0] < 1 or not bool(torch.isfinite(x).all()) or bool((x[1:] <= x[:-1]).any()):
        raise ValueError(f"knot_times: expected (n,) finite, strictly increasing times, got {x.tolist()}")
    n = x.shape[0]
    eye = torch.eye(n, dtype=torch.float64)
    if n == 1:
        return torch.ones(eval_times.shape[0], 1, dtype=torch.float64)
    h = x[1:] - x[:-1]
    second = torch.zeros(n, n, dtype=torch.float64)  # M = second @ y
    if n > 2:
        system = torch.zeros(n - 2, n - 2, dtype=torch.float64)
        rhs = torch.zeros(n - 2, n, dtype=torch.float64)
        for j in range(1, n - 1):
            r = j - 1
            system[r, r] = 2 * (h[j - 1] + h[j])
            if r > 0:
                system[r, r - 1] = h[j - 1]
            if r < n - 3:
                system[r, r + 1] = h[j]
            rhs[r] = 6 * ((eye[j + 1] - eye[j]) / h[j] - (eye[j] - eye[j - 1]) / h[j - 1])
        second[1:-1] = torch.linalg.solve(system, rhs)
    t = eval_times.to(torch.float64)
    seg = torch.clamp(torch.searchsorted(x, t, right=True) - 1, 0, n - 2)
    x0, x1, hs = x[seg], x[seg + 1], h[seg]
    a, b = (x1 - t) / hs, (t - x0) / hs
    y0, y1 = eye[seg], eye[seg + 1]
    m0, m1 = second[seg], second[seg + 1]
    return (
        a[:, None] * y0 + b[:, None] * y1 + ((a**3 - a)[:, None] * m0 + (b**3 - b)[:, None] * m1) * (hs**2)[:, None] / 6
    )


class HaltonSplineSampler(NoiseSampler):
    """Smooth noise: Halton knots mapped to Gaussians, interpolated by a natural cubic spline over the horizon.

    ``z = sqrt(2) erfinv(2 u - 1)`` maps Halton points u (randomly shifted modulo 1 every call,
    Cranley-Patterson rotation, so successive iterations differ) to standard-normal knot values
    ``Z`` ``(B, K, m, n)`` (n knot values of each of the m inputs); the noise is ``E = A Z L^T`` with the
    spline basis A ``(T, n)`` precomputed once and its rows normalised to unit norm, so every step has
    ``cov(E[b, k, t]) = Sigma`` exactly in expectation while neighbouring steps are strongly correlated.
    Drawing noise for all samples is one matrix product ``(B K m, n) @ (n, T)``.

    Noise is drawn in banks: one call draws the noise of the next ``bank`` calls of the same shape, each with its
    own shift drawn from the drawing call's generator in the order the calls would have drawn them (so with one
    generator the values are those of call-by-call draws), and the calls return its slices in turn; the bank is
    dropped when the shape, the device or the dtype changes or Sigma is set (:meth:`set_noise_sigma`). On the
    control-rate path this pays the dozen tensor operations of a draw once per ``bank`` iterations.

    Parameters
    ----------
    control_dim : int
        m.
    noise_sigma : float | Tensor
        scalar std, ``(m,)`` stds or ``(m, m)`` covariance Sigma.
    horizon : int
        T.
    num_knots : int
        n; at most T (and ``n * m <= 46``, the Halton dimensions available).
    table_size : int
        number of precomputed Halton points, used in turn.
    bank : int
        calls whose noise one draw makes in advance (1: every call draws its own; banks are capped at
        ``2^22`` noise values).
    """

    def __init__(
        self,
        control_dim: int,
        noise_sigma: torch.Tensor | float,
        horizon: int,
        num_knots: int = 4,
        dtype=torch.float32,
        device="cpu",
        seed: int = 0,
        table_size: int = 1 << 15,
        bank: int = 16,
    ):
        super().__init__()
        for name, value in (("control_dim", control_dim), ("horizon", horizon), ("num_knots", num_knots),
                            ("table_size", table_size), ("bank", bank)):  # fmt: skip
            _count(value, name)
        seed_value(seed)
        if not 1 <= num_knots <= horizon:
            raise ValueError(f"num_knots: expected 1 <= num_knots <= horizon={horizon}, got {num_knots}")
        if num_knots * control_dim > len(_PRIMES):
            raise ValueError(f"num_knots * control_dim must be <= {len(_PRIMES)}, got {num_knots * control_dim}")
        self.control_dim, self.horizon, self.num_knots = control_dim, horizon, num_knots
        self._init_noise(noise_sigma, control_dim, dtype, device)
        knots = torch.linspace(0, horizon - 1, num_knots, dtype=torch.float64)
        basis = natural_cubic_spline_basis(knots, torch.arange(horizon, dtype=torch.float64))
        basis = basis / basis.norm(dim=1, keepdim=True)
        self.register_buffer("basis", basis.to(dtype=dtype, device=device))
        self.register_buffer("_mixing", self._knots_to_noise(), persistent=False)
        # Halton points are precomputed once and used in turn (index 0, the all-zero point, is skipped); each
        # call adds a fresh random shift modulo 1, so reusing the table after it wraps still gives new
        # samples.
        points = halton(torch.arange(1, table_size + 1), num_knots * control_dim)
        self.register_buffer("points", points.to(dtype=dtype, device=device))  # float32: 2^-24 is fine for u
        self._next_index = 0
        self._seed = seed
        self.bank = bank
        self._drawn: torch.Tensor | None = None  # (n, B, K, T, m) noise of the next calls
        self._drawn_shape: tuple[int, int] | None = None
        self._drawn_next = 0

    def set_noise_sigma(self, noise_sigma: torch.Tensor | float) -> None:
        """As :meth:`NoiseSampler.set_noise_sigma`; noise drawn in advance with the old Sigma is dropped."""
        super().set_noise_sigma(noise_sigma)
        self._mixing.copy_(self._knots_to_noise())
        self._drawn = None

    def _knots_to_noise(self) -> torch.Tensor:
        """``W`` ``(n m, T m)`` with ``E = X W`` for the rows ``X = erfinv(2 u - 1)`` ``(N, n m)`` of a draw:
        ``W[d n + i, t m + e] = sqrt(2) A_ti L_ed`` (the normal quantile's sqrt(2), the spline and the Cholesky
        factor in one product whose output is the noise's ``(T, m)`` layout)."""
        horizon, knots, m = self.horizon, self.num_knots, self.control_dim
        mixing = self.basis.T[None, :, :, None] * self.scale_tril.T[:, None, None, :]  # (m, n, T, m): A_ti L_ed
        return (math.sqrt(2.0) * mixing).reshape(knots * m, horizon * m)

    def forward(self, batch: int, samples: int, horizon: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw ``E`` ``(batch, samples, horizon, m)``; ``horizon`` must equal the T given at construction. The result
        is a slice of the current bank: the caller may change it in place, no later call returns it again."""
        bank, index = self.next_in_bank(batch, samples, horizon, generator)
        return bank[index]

    def next_in_bank(
        self, batch: int, samples: int, horizon: int, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, int]:
        """The bank ``(n, batch, samples, horizon, m)`` and the index of the call's noise in it, drawing a new bank
        where the current one is used up or of another shape (class docstring); advances to the next call."""
        if horizon != self.horizon:
            raise ValueError(f"horizon: this sampler was built for T={self.horizon}, got {horizon}")
        drawn = self._drawn
        if (drawn is None or self._drawn_shape != (batch, samples) or self._drawn_next == drawn.shape[0]
                or drawn.device != self.basis.device or drawn.dtype != self.basis.dtype):  # fmt: skip
            calls = max(1, min(self.bank, (1 << 22) // max(1, batch * samples * horizon * self.control_dim)))
            self._drawn = self._draw(calls, batch, samples, generator)
            self._drawn_shape, self._drawn_next = (batch, samples), 0
        index = self._drawn_next
        self.__dict__["_drawn_next"] = index + 1  # a plain int: nn.Module's attribute set costs ~10 us per call
        return self._drawn, index

    def keep_bank_in(self, buffer: torch.Tensor) -> None:
        """Copy the current bank into ``buffer`` (a tensor of its shape, e.g. a caller's persistent buffer that a
        captured launch reads) and draw from ``buffer`` from now on (the same values, the same position)."""
        if self._drawn is None or buffer.shape != self._drawn.shape or buffer.dtype != self._drawn.dtype:
            raise ValueError(f"buffer: expected the bank's shape {getattr(self._drawn, 'shape', None)}")
        if buffer is not self._drawn:
            buffer.copy_(self._drawn)
            self._drawn = buffer

    def _draw(self, calls: int, batch: int, samples: int, generator: torch.Generator | None) -> torch.Tensor:
        """The noise of ``calls`` successive calls ``(calls, B, K, T, m)``: consecutive table points, one random
        shift per call (drawn in call order)."""
        horizon, count, dims = self.horizon, batch * samples, self.num_knots * self.control_dim
        table, total = self.points.shape[0], calls * count
        first = self._next_index
        if first + total <= table:  # a view of the table; gather only where it wraps around
            points = self.points[first : first + total]
        else:
            points = self.points[torch.arange(first, first + total, device=self.points.device) % table]
        self._next_index = (first + total) % table
        shifts = torch.stack([torch.rand(dims, generator=generator, dtype=torch.float64) for _ in range(calls)])
        u = points.view(calls, count, dims) + shifts.to(self.points.dtype).to(self.points.device)[:, None]
        u = u.remainder_(1.0).clamp_(1e-7, 1 - 1e-7)
        x = u.mul_(2).sub_(1).erfinv_()  # z = sqrt(2) x, the sqrt(2) is in the product below
        # Halton dimension j * n + i is knot i of input j: one 2-D product (calls B K, n m) @ (n m, T m) writes the
        # contiguous (T, m) noise of each sample (the spline and L in one matrix, _knots_to_noise); the
        # (calls B K m, n) @ (n, T) product with a strided scale after it took 1.7 ms of a 16-call bank at
        # K = 500, T = 8, m = 3, this 0.6 ms
        mixing = self._mixing
        if mixing.dtype != x.dtype or mixing.device != x.device:  # e.g. a sampler whose points were cast alone
            mixing = mixing.to(dtype=x.dtype, device=x.device)
        return (x.view(total, dims) @ mixing).view(calls, batch, samples, horizon, self.control_dim)
