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


def contact_force(depth, normal, point, pa, va, wa, inv_ma, inv_ia, pb, vb, wb, inv_mb, inv_ib, k, c, mu, h):
    """Penalty normal force + capped Coulomb friction on body A, stiffness and damping capped by the
    effective mass (k <= m_n / (2 h^2), c <= m_n / (4 h)), half the slip removed when sticking.

    Returns (F, arm_a, arm_b)."""
    arm_a, arm_b = point - pa, point - pb
    vel_a = va + wa[:, None] * np.stack([-arm_a[:, 1], arm_a[:, 0]], -1)
    vel_b = vb + wb[:, None] * np.stack([-arm_b[:, 1], arm_b[:, 0]], -1)
    v_rel = vel_a - vel_b
    t = np.stack([-normal[:, 1], normal[:, 0]], -1)
    w_n = inv_ma + cross(arm_a, normal) ** 2 * inv_ia + inv_mb + cross(arm_b, normal) ** 2 * inv_ib
    w_t = inv_ma + cross(arm_a, t) ** 2 * inv_ia + inv_mb + cross(arm_b, t) ** 2 * inv_ib
    k_eff = np.minimum(k, 0.5 / (w_n * h * h))
    c_eff = np.minimum(c, 0.25 / (w_n * h))
    vn = np.sum(v_rel * normal, -1)
    fn = np.where(depth > 0, np.maximum(k_eff * depth - c_eff * vn, 0.0), 0.0)
    vt = np.sum(v_rel * t, -1)
    ft = np.clip(-0.5 * vt / (w_t * h), -mu * fn, mu * fn)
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


def box_axes(yaw):
    """(K, 2, 2): rows are the box x and y axes in the world frame."""
    return np.swapaxes(rot(yaw), -1, -2)


def sat_box_contacts(pa, yaw_a, half_a, pb, yaw_b, half_b):
    """Moving boxes A (K) against one static box B: list of (depth, normal on A, point) (K each), from the
    separating axes of the four face normals and the clipped incident edge against the reference face."""
    k = len(pa)
    axes_a, axes_b = box_axes(yaw_a), box_axes(np.full(k, yaw_b))
    half_b = np.broadcast_to(half_b, (k, 2))
    pb = np.broadcast_to(pb, (k, 2))
    d = pa - pb

    def overlap(axis):
        ra = sum(half_a[:, i] * np.abs(np.sum(axes_a[:, i] * axis, -1)) for i in range(2))
        rb = sum(half_b[:, i] * np.abs(np.sum(axes_b[:, i] * axis, -1)) for i in range(2))
        return ra + rb - np.abs(np.sum(d * axis, -1))

    oa = np.stack([overlap(axes_a[:, 0]), overlap(axes_a[:, 1])], -1)
    ob = np.stack([overlap(axes_b[:, 0]), overlap(axes_b[:, 1])], -1)
    touching = np.minimum(oa.min(-1), ob.min(-1)) > 0
    ref_is_a = oa.min(-1) < 0.95 * ob.min(-1) - 0.0005
    idx = np.arange(k)
    axis_a, axis_b = np.argmin(oa, -1), np.argmin(ob, -1)  # ties -> x axis, like the kernel's <=
    ref_p, inc_p = np.where(ref_is_a[:, None], pa, pb), np.where(ref_is_a[:, None], pb, pa)
    ref_axes = np.where(ref_is_a[:, None, None], axes_a, axes_b)
    inc_axes = np.where(ref_is_a[:, None, None], axes_b, axes_a)
    ref_half = np.where(ref_is_a[:, None], half_a, half_b)
    inc_half = np.where(ref_is_a[:, None], half_b, half_a)
    ref_axis = np.where(ref_is_a, axis_a, axis_b)
    u = ref_axes[idx, ref_axis]
    hn, ht = ref_half[idx, ref_axis], ref_half[idx, 1 - ref_axis]
    n = u * np.where(np.sum((inc_p - ref_p) * u, -1) >= 0, 1.0, -1.0)[:, None]
    t = np.stack([-n[:, 1], n[:, 0]], -1)
    dots = np.stack([np.sum(inc_axes[:, i] * n, -1) for i in range(2)], -1)
    face_axis = np.where(np.abs(dots[:, 0]) > np.abs(dots[:, 1]), 0, 1)
    face = -np.where(dots[idx, face_axis] >= 0, 1.0, -1.0)[:, None] * inc_axes[idx, face_axis]
    centre = inc_p + face * inc_half[idx, face_axis][:, None]
    edge = inc_axes[idx, 1 - face_axis] * inc_half[idx, 1 - face_axis][:, None]
    v1, v2 = centre + edge, centre - edge
    s1, s2 = np.sum((v1 - ref_p) * t, -1), np.sum((v2 - ref_p) * t, -1)
    ds = s2 - s1
    moving = np.abs(ds) > 1e-9
    safe = np.where(moving, ds, 1.0)
    la, lb = (-ht - s1) / safe, (ht - s1) / safe
    lo = np.where(moving, np.maximum(0.0, np.minimum(la, lb)), 0.0)
    hi = np.where(moving, np.minimum(1.0, np.maximum(la, lb)), np.where(np.abs(s1) > ht, -1.0, 1.0))
    on_a = np.where(ref_is_a[:, None], -n, n)
    contacts = []
    for lam in (lo, hi):
        point = v1 + (v2 - v1) * lam[:, None]
        depth = hn - np.sum((point - ref_p) * n, -1)
        contacts.append((np.where(touching & (lo <= hi), depth, -1.0), on_a, point))
    return contacts


def planar_push(
    initial,
    controls,
    params,
    circles,
    boxes,
    *,
    shape,
    drive,
    dt,
    substeps,
    max_speed,
    max_yaw_rate,
    max_accel,
    max_yaw_accel,
    time_constant,
    lateral_time_constant,
    stiffness,
    damping,
    gravity=9.81,
    suction=None,
    suction_force=15.0,
    suction_distance=0.1,
):
    """initial (K, 12), controls (K, T, m), params (K, 8) in ``PlanarPush.param_names`` order.

    ``shape`` in {"box", "sphere"}, ``drive`` in {"world", "body", "differential"}. Returns states (K, T, 12)
    and contacts (K, T, 2).
    """
    k_worlds, horizon, _ = controls.shape
    m_r, r_r, m_o, sx, sy, mu_g, mu_ro, mu_obs = (params[:, i].astype(np.float64) for i in range(8))
    i_r = 0.5 * m_r * r_r**2
    i_o = m_o * (sx**2 + sy**2) / 3.0 if shape == "box" else 0.4 * m_o * sx**2
    half = np.stack([sx, sy], -1)
    rho = np.sqrt(i_o / m_o)
    h = dt / substeps
    x = initial.astype(np.float64).copy()
    rp, ryaw, rv, rw = x[:, 0:2], x[:, 2], x[:, 3:5], x[:, 5]
    op, oyaw, ov, ow = x[:, 6:8], x[:, 8], x[:, 9:11], x[:, 11]
    zeros1, zeros2 = np.zeros(k_worlds), np.zeros((k_worlds, 2))
    states = np.zeros((k_worlds, horizon, 12))
    contacts = np.zeros((k_worlds, horizon, 2))

    def static(depth, normal, point, p, v, w, inv_m, inv_i, mu):
        f, arm, _ = contact_force(
            depth,
            normal,
            point,
            p,
            v,
            w,
            inv_m,
            inv_i,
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
        return f, cross(arm, f), np.linalg.norm(f, axis=-1)

    for t in range(horizon):
        u = controls[:, t].astype(np.float64)
        if drive == "differential":
            u = np.stack([u[:, 0], np.zeros(k_worlds), u[:, 1]], -1)
        for _ in range(substeps):
            f_r, tau_r, f_o, tau_o = zeros2.copy(), zeros1.copy(), zeros2.copy(), zeros1.copy()
            # robot-object
            if shape == "box":
                depth, n = box_contact(rp, r_r, op, oyaw, half)
            else:
                depth, n = circle_contact(rp, r_r, op, sx)
            f, arm_a, arm_b = contact_force(
                depth,
                n,
                rp - n * r_r[:, None],
                rp,
                rv,
                rw,
                1 / m_r,
                1 / i_r,
                op,
                ov,
                ow,
                1 / m_o,
                1 / i_o,
                stiffness,
                damping,
                mu_ro,
                h,
            )
            f_r, tau_r = f_r + f, tau_r + cross(arm_a, f)
            f_o, tau_o = f_o - f, tau_o - cross(arm_b, f)
            if suction is not None:  # per-world flags (K,): pull the object towards a robot moving away
                away = np.sum(rv * (rp - op), -1) > 0
                on = (suction > 0) & (-depth < suction_distance) & away
                pull = n * (suction * suction_force * on)[:, None]
                f_o, f_r = f_o + pull, f_r - pull
            mag_r, mag_o = zeros1.copy(), zeros1.copy()
            # robot-obstacles
            robot_hits = [circle_contact(rp, r_r, c[:2], c[2]) for c in circles]
            robot_hits += [box_contact(rp, r_r, b[:2], b[2], b[3:5]) for b in boxes]
            for depth, n in robot_hits:
                f, tau, m = static(depth, n, rp - n * r_r[:, None], rp, rv, rw, 1 / m_r, 1 / i_r, mu_obs)
                f_r, tau_r, mag_r = f_r + f, tau_r + tau, mag_r + m
            # object-obstacles: (depth, normal on object, point)
            hits = []
            for c in circles:
                centre = np.broadcast_to(c[:2], (k_worlds, 2))
                if shape == "box":
                    depth, n = box_contact(centre, np.full(k_worlds, c[2]), op, oyaw, half)
                    hits.append((depth, -n, centre - n * c[2]))
                else:
                    depth, n = circle_contact(op, sx, c[:2], c[2])
                    hits.append((depth, n, op - n * sx[:, None]))
            for b in boxes:
                if shape == "box":
                    hits += sat_box_contacts(op, oyaw, half, b[:2], b[2], b[3:5])
                else:
                    depth, n = box_contact(op, sx, b[:2], b[2], b[3:5])
                    hits.append((depth, n, op - n * sx[:, None]))
            for depth, n, point in hits:
                f, tau, m = static(depth, n, point, op, ov, ow, 1 / m_o, 1 / i_o, mu_obs)
                f_o, tau_o, mag_o = f_o + f, tau_o + tau, mag_o + m
            # robot drive
            v_cmd = clip_norm(u[:, :2], max_speed)
            r = rot(ryaw)
            if drive != "world":
                v_cmd = apply(r, v_cmd)
            accel = clip_norm((v_cmd - rv) / time_constant, max_accel)
            if drive == "differential":
                error = apply(np.swapaxes(r, -1, -2), v_cmd - rv)
                body = np.stack(
                    [
                        np.clip(error[:, 0] / time_constant, -max_accel, max_accel),
                        error[:, 1] / lateral_time_constant,
                    ],
                    -1,
                )
                accel = apply(r, body)
            alpha = np.clip(
                (np.clip(u[:, 2], -max_yaw_rate, max_yaw_rate) - rw) / time_constant,
                -max_yaw_accel,
                max_yaw_accel,
            )
            rv = rv + h * (accel + f_r / m_r[:, None])
            rw = rw + h * (alpha + tau_r / i_r)
            rp, ryaw = rp + h * rv, ryaw + h * rw
            ov_free, ow_free = ov + h * f_o / m_o[:, None], ow + h * tau_o / i_o
            speed = np.sqrt(np.sum(ov_free**2, -1) + (rho * ow_free) ** 2)
            scale = 1.0 - np.minimum(mu_g * gravity * h, speed) / np.maximum(speed, 1e-300)
            ov, ow = ov_free * scale[:, None], ow_free * scale
            op, oyaw = op + h * ov, oyaw + h * ow
            contacts[:, t, 0] += mag_r / substeps
            contacts[:, t, 1] += mag_o / substeps
        states[:, t] = np.concatenate([rp, ryaw[:, None], rv, rw[:, None], op, oyaw[:, None], ov, ow[:, None]], -1)
    return states, contacts
