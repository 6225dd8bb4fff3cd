"""Variational free energy of Gaussian generative models, as pure batched autograd-friendly functions.

Every factor of the generative models used here is Gaussian with a *diagonal* precision stored as its logarithm
(``log_precision``), so that precisions stay positive under gradient-based learning. A factor with prediction
error ``eps`` contributes

    F_i = 1/2 (eps_i^T P_i eps_i - ln|P_i|),   P_i = diag(exp(log_precision_i)).

A ``mask`` (0 or 1 per arm) removes a factor from F altogether; this is how a faulty sensor is taken out of the
loop (its precision set to zero, ``P_fs = 0``) without an infinite ``-ln|P|`` term.
"""

from __future__ import annotations

import torch


def gaussian_energy(error: torch.Tensor, log_precision: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Free energy of one diagonal Gaussian factor, ``1/2 (eps^T P eps - ln|P|)``, summed over the last dim(s).

    Parameters
    ----------
    error : ``(B, *E)`` prediction errors ``eps``.
    log_precision : ``(*E,)`` or ``(B, *E)`` log of the diagonal of ``P``.
    mask : ``(B,)`` optional; 0 removes the factor for that arm (precision zero), 1 keeps it.

    Returns
    -------
    ``(B,)`` the factor's free energy per arm.
    """
    energy = 0.5 * (torch.exp(log_precision) * error.square() - log_precision)
    energy = energy.reshape(error.shape[0], -1).sum(-1)
    return energy if mask is None else energy * mask


def aic_prediction_errors(
    belief: torch.Tensor, position: torch.Tensor, velocity: torch.Tensor | None, goal: torch.Tensor, tau: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Prediction errors of the standard AIC in generalised coordinates.

    State prior f(mu) = (mu_d - mu) / tau, so for order i = 0 .. n_d - 1

        eps_x^(i) = mu^(i+1) - f^(i)(mu) = mu^(i+1) + (mu^(i) - [i = 0] mu_d) / tau,

    and the sensory errors eps_q = y_q - mu, eps_qd = y_qd - mu'.

    Parameters
    ----------
    belief : ``(B, n_d + 1, n)`` generalised belief ``[mu, mu', ..., mu^(n_d)]``.
    position, velocity : ``(B, n)`` encoder and velocity readings (``velocity`` may be None).
    goal : ``(B, n)`` desired position ``mu_d``.

    Returns
    -------
    state_error ``(B, n_d, n)``, position_error ``(B, n)``, velocity_error ``(B, n)`` or None.
    """
    target = torch.zeros_like(belief[:, :-1])
    target[:, 0] = goal
    state_error = belief[:, 1:] + (belief[:, :-1] - target) / tau
    position_error = position - belief[:, 0]
    velocity_error = None if velocity is None else velocity - belief[:, 1]
    return state_error, position_error, velocity_error


def aic_free_energy(
    belief: torch.Tensor,
    position: torch.Tensor,
    velocity: torch.Tensor | None,
    goal: torch.Tensor,
    log_sensor_precision: torch.Tensor,
    log_state_precision: torch.Tensor,
    tau: float = 1.0,
    sensor_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Free energy of the AIC, ``F = 1/2 sum_i (eps_i^T P_i eps_i - ln|P_i|)``.

    Parameters
    ----------
    belief : ``(B, n_d + 1, n)``; position, velocity, goal : ``(B, n)`` (velocity may be None).
    log_sensor_precision : ``(2, n)`` log precisions of ``y_q`` (row 0) and ``y_qd`` (row 1).
    log_state_precision : ``(n_d, n)`` log precisions of the state-prior errors ``eps_x^(i)``.
    sensor_mask : ``(B, 2)`` optional 0/1 per sensor (0 = sensor out of the loop).

    Returns
    -------
    ``(B,)`` free energy per arm.
    """
    state_error, position_error, velocity_error = aic_prediction_errors(belief, position, velocity, goal, tau)
    mask_q = None if sensor_mask is None else sensor_mask[:, 0]
    energy = gaussian_energy(state_error, log_state_precision)
    energy = energy + gaussian_energy(position_error, log_sensor_precision[0], mask_q)
    if velocity_error is not None:
        mask_qd = None if sensor_mask is None else sensor_mask[:, 1]
        energy = energy + gaussian_energy(velocity_error, log_sensor_precision[1], mask_qd)
    return energy


def euler_prediction(belief: torch.Tensor, dt: float) -> torch.Tensor:
    """Constant-velocity prediction of the u-AIC, ``x_hat_{k+1} = [[I, I dt], [0, I]] mu_x_k``.

    ``belief`` ``(B, 2, n)`` = ``[mu, mu']``; returns ``(B, 2, n)``.
    """
    return torch.stack((belief[:, 0] + dt * belief[:, 1], belief[:, 1]), dim=1)


def uaic_free_energy(
    sensor_errors: list[torch.Tensor],
    log_sensor_precisions: list[torch.Tensor],
    state_error: torch.Tensor,
    log_state_precision: torch.Tensor,
    action_errors: list[torch.Tensor],
    log_action_precisions: list[torch.Tensor],
    sensor_masks: list[torch.Tensor | None] | None = None,
) -> torch.Tensor:
    """Free energy of the unbiased AIC,

        F = 1/2 (eps_y^T P_y eps_y + eps_x^T P_x eps_x + sum_j eps_u,j^T P_u,j eps_u,j - ln|P_y P_x prod_j P_u,j|),

    with ``eps_y = y - g(mu_x)`` per sensor, ``eps_x = mu_x - x_hat`` and one action error per action factor
    (``eps_u = mu_u - f*(mu_x, mu_g)``, plus optional feed-forward, control-cost and smoothing priors).

    Parameters
    ----------
    sensor_errors : per sensor ``(B, m_s)``; log_sensor_precisions : per sensor ``(m_s,)``.
    state_error : ``(B, 2, n)``; log_state_precision : ``(2, n)``.
    action_errors : per action factor ``(B, n)``; log_action_precisions : per factor ``(n,)``.
    sensor_masks : per sensor ``(B,)`` 0/1 or None.

    Returns
    -------
    ``(B,)`` free energy per arm.
    """
    energy = gaussian_energy(state_error, log_state_precision)
    masks = sensor_masks if sensor_masks is not None else [None] * len(sensor_errors)
    for error, log_precision, mask in zip(sensor_errors, log_sensor_precisions, masks, strict=True):
        energy = energy + gaussian_energy(error, log_precision, mask)
    for error, log_precision in zip(action_errors, log_action_precisions, strict=True):
        energy = energy + gaussian_energy(error, log_precision)
    return energy


def biased_belief(
    measurement: torch.Tensor,
    goal: torch.Tensor,
    velocity_belief: torch.Tensor,
    sensor_variance: torch.Tensor | float,
    prior_variance: torch.Tensor | float,
) -> torch.Tensor:
    """Fixed point of the 1-D AIC belief, a precision-weighted mix of measurement and goal:

        mu = (s_mu y + s_y mu_g - s_y mu') / (s_mu + s_y).

    This is the goal bias of the standard AIC (``y = -0.355, mu_g = -0.2, s = 1, mu' = 0.053`` gives -0.304).
    """
    return (prior_variance * measurement + sensor_variance * (goal - velocity_belief)) / (
        prior_variance + sensor_variance
    )
