"""Independent float64 numpy references of the Warp models, written step by step from the module docstrings.

They share no code with ``physics/``: geometry, penalty contact and integration are re-derived here,
vectorised over worlds with explicit loops over time, sub-steps and obstacles."""

from __future__ import annotations

import numpy as np


def rot(yaw):
    """(..., 2, 2) rotation matrices."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def apply(matrix, v):
    return np.einsum("...ij,...j->...i", matrix, v)


def clip_norm(v, limit):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v * np.minimum(1.0, limit / np.maximum(n, 1e-300))


def cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def circle_contact(p, radius, centre, centre_radius):
    """Depth and normal (centre -> p) of discs at p (K, 2) against a disc."""
    d = p - centre
    dist = np.linalg.norm(d, axis=-1)
    return radius + centre_radius - dist, d / dist[:, None]


def box_contact(p, radius, centre, yaw, half):
    """Depth and outward normal of discs at p (K, 2) against boxes (centre (K|1, 2), yaw, half (K|1, 2))."""
    r = rot(np.broadcast_to(yaw, p.shape[:1]))
    q = apply(np.swapaxes(r, -1, -2), p - centre)
    closest = np.clip(q, -half, half)
    d = q - closest
    dist = np.linalg.norm(d, axis=-1)
    outside = dist > 0
    normal = np.where(outside[:, None], d / np.where(outside, dist, 1.0)[:, None], 0.0)
    depth = np.where(outside, radius - dist, 0.0)
    gap = half - np.abs(q)
    x_face = gap[:, 0] < gap[:, 1]
    inside_normal = np.where(
        x_face[:, None],
        np.stack([np.where(q[:, 0] >= 0, 1.0, -1.0), np.zeros(len(q))], -1),
        np.stack([np.zeros(len(q)), np.where(q[:, 1] >= 0, 1.0, -1.0)], -1),
    )
    inside_depth = radius + np.where(x_face, gap[:, 0], gap[:, 1])
    normal = np.where(outside[:, None], normal, inside_normal)
    depth = np.where(outside, depth, inside_depth)
    return depth, apply(r, normal)


def vertex_depth(v, centre, yaw, half):
    """Depth (to the nearest face) and outward normal of points v (K, 2) inside boxes."""
    r = rot(np.broadcast_to(yaw, v.shape[:1]))
    q = apply(np.swapaxes(r, -1, -2), v - centre)
    gap = half - np.abs(q)
    x_face = gap[:, 0] < gap[:, 1]
    normal = np.where(
        x_face[:, None],
        np.stack([np.where(q[:, 0] >= 0, 1.0, -1.0), np.zeros(len(q))], -1),
        np.stack([np.zeros(len(q)), np.where(q[:, 1] >= 0, 1.0, -1.0)], -1),
    )
    return np.minimum(gap[:, 0], gap[:, 1]), apply(r, normal)


def contact_force(depth, normal, point, pa, va, wa, inv_ma, inv_ia, pb, vb, wb, inv_mb, inv_ib, k, c, mu, h):
    """Penalty normal force + capped Coulomb friction on body A; returns (F (K, 2), arm_a, arm_b)."""
    arm_a, arm_b = point - pa, point - pb
    vel_a = va + wa[:, None] * np.stack([-arm_a[:, 1], arm_a[:, 0]], -1)
    vel_b = vb + wb[:, None] * np.stack([-arm_b[:, 1], arm_b[:, 0]], -1)
    v_rel = vel_a - vel_b
    t = np.stack([-normal[:, 1], normal[:, 0]], -1)
    vn = np.sum(v_rel * normal, -1)
    fn = np.where(depth > 0, np.maximum(k * depth - c * vn, 0.0), 0.0)
    w_t = inv_ma + cross(arm_a, t) ** 2 * inv_ia + inv_mb + cross(arm_b, t) ** 2 * inv_ib
    vt = np.sum(v_rel * t, -1)
    ft = np.clip(-vt / (w_t * h), -mu * fn, mu * fn)
    force = normal * fn[:, None] + t * ft[:, None]
    return np.where((depth > 0)[:, None], force, 0.0), arm_a, arm_b


def point_robot(
    initial,
    controls,
    params,
    circles,
    boxes,
    *,
    dt,
    substeps,
    max_speed,
    max_accel,
    time_constant,
    stiffness,
    damping,
):
    """initial (K, 4), controls (K, T, 2), params (K, 3) [mass, radius, friction] -> states, contacts."""
    k_worlds, horizon, _ = controls.shape
    mass, radius, mu = params[:, 0], params[:, 1], params[:, 2]
    h = dt / substeps
    p, v = initial[:, :2].astype(np.float64), initial[:, 2:4].astype(np.float64)
    zeros2, zeros1 = np.zeros((k_worlds, 2)), np.zeros(k_worlds)
    states = np.zeros((k_worlds, horizon, 4))
    contacts = np.zeros((k_worlds, horizon, 1))
    for t in range(horizon):
        u = controls[:, t].astype(np.float64)
        for _ in range(substeps):
            force = np.zeros((k_worlds, 2))
            contacts_t = np.zeros(k_worlds)
            shapes = [circle_contact(p, radius, c[:2], c[2]) for c in circles]
            shapes += [box_contact(p, radius, b[:2], b[2], b[3:5]) for b in boxes]
            for depth, normal in shapes:
                f, _, _ = contact_force(
                    depth,
                    normal,
                    p - normal * radius[:, None],
                    p,
                    v,
                    zeros1,
                    1 / mass,
                    zeros1,
                    p,
                    zeros2,
                    zeros1,
                    0.0,
                    0.0,
                    stiffness,
                    damping,
                    mu,
                    h,
                )
                force += f
                contacts_t += np.linalg.norm(f, axis=-1)
            accel = clip_norm((clip_norm(u, max_speed) - v) / time_constant, max_accel)
            v = v + h * (accel + force / mass[:, None])
            p = p + h * v
            contacts[:, t, 0] += contacts_t / substeps
        states[:, t, :2], states[:, t, 2:] = p, v
    return states, contacts
