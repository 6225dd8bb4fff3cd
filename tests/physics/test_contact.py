import numpy as np
import torch
import warp as wp
from hypothesis import given, settings
from hypothesis import strategies as st

from physics.contact import box_vs_box, disc_box_contact, penalty_force


@wp.kernel
def disc_box_kernel(
    points: wp.array(dtype=wp.vec2),
    boxes: wp.array2d(dtype=float),
    radius: float,
    out: wp.array2d(dtype=float),
):
    i = wp.tid()
    rot = wp.vec2(wp.cos(boxes[i, 2]), wp.sin(boxes[i, 2]))
    depth, normal = disc_box_contact(
        points[i], radius, wp.vec2(boxes[i, 0], boxes[i, 1]), rot, wp.vec2(boxes[i, 3], boxes[i, 4])
    )
    out[i, 0] = depth
    out[i, 1] = normal[0]
    out[i, 2] = normal[1]


@wp.kernel
def box_box_kernel(moving: wp.array2d(dtype=float), fixed: wp.array2d(dtype=float), out: wp.array2d(dtype=float)):
    i = wp.tid()
    q = wp.vec3(moving[i, 0], moving[i, 1], moving[i, 2])
    rot = wp.vec2(wp.cos(moving[i, 2]), wp.sin(moving[i, 2]))
    fixed_rot = wp.vec2(wp.cos(fixed[i, 2]), wp.sin(fixed[i, 2]))
    wrench, magnitude = box_vs_box(
        q, rot, wp.vec3(0.0, 0.0, 0.0), wp.vec2(moving[i, 3], moving[i, 4]), 1.0, 1.0,
        wp.vec2(fixed[i, 0], fixed[i, 1]), fixed_rot, wp.vec2(fixed[i, 3], fixed[i, 4]),
        1000.0, 0.0, 0.0, 0.01,
    )  # fmt: skip
    out[i, 0] = wrench[0]
    out[i, 1] = wrench[1]
    out[i, 2] = wrench[2]
    out[i, 3] = magnitude


@wp.kernel
def penalty_kernel(inputs: wp.array2d(dtype=float), out: wp.array2d(dtype=float)):
    i = wp.tid()
    f = penalty_force(
        inputs[i, 0],
        wp.vec2(1.0, 0.0),
        wp.vec2(inputs[i, 1], inputs[i, 2]),
        1.0,
        1.0,
        1000.0,
        10.0,
        0.5,
        0.01,
    )
    out[i, 0] = f[0]
    out[i, 1] = f[1]


def signed_distance_to_box(p, box):
    """Exact signed distance of points (N, 2) to an oriented box [x, y, yaw, hx, hy] (negative inside)."""
    c, s = np.cos(box[2]), np.sin(box[2])
    local = (p - box[:2]) @ np.array([[c, -s], [s, c]])
    q = np.abs(local) - box[3:5]
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(np.maximum(q[:, 0], q[:, 1]), 0.0)
    return outside + inside


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_disc_box_depth_is_radius_minus_exact_signed_distance(seed):
    rng = np.random.default_rng(seed)
    n = 64
    box = np.concatenate([rng.uniform(-1, 1, 2), rng.uniform(-np.pi, np.pi, 1), rng.uniform(0.05, 0.6, 2)])
    points = rng.uniform(-1.5, 1.5, (n, 2)).astype(np.float32)
    out = wp.zeros((n, 3), dtype=float)
    wp.launch(
        disc_box_kernel, dim=n,
        inputs=[wp.array(points, dtype=wp.vec2), wp.array(np.tile(box, (n, 1)).astype(np.float32)), 0.1, out],
    )  # fmt: skip
    out = out.numpy()
    np.testing.assert_allclose(out[:, 0], 0.1 - signed_distance_to_box(points.astype(np.float64), box), atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(out[:, 1:], axis=-1), 1.0, atol=1e-5)
    # moving the disc along the normal by a small step reduces the depth by that step (outside the box)
    step = 1e-3
    outside = signed_distance_to_box(points.astype(np.float64), box) > 2 * step
    moved = points.astype(np.float64) + step * out[:, 1:]
    np.testing.assert_allclose((0.1 - signed_distance_to_box(moved, box))[outside], out[outside, 0] - step, atol=1e-5)


def test_box_resting_flat_on_a_box_gets_two_contacts_of_the_overlap_depth():
    # a 0.4 x 0.2 box overlapping a wall's top face by 1 cm, tilted a little: force up, depth 1 cm on average
    moving = torch.tensor([[0.0, 0.095 + 0.1, 0.0, 0.2, 0.1], [0.05, 0.095 + 0.1, 0.02, 0.2, 0.1]])
    fixed = torch.tensor([[0.0, 0.0, 0.0, 1.0, 0.105], [0.0, 0.0, 0.0, 1.0, 0.105]])
    out = wp.zeros((2, 4), dtype=float)
    wp.launch(box_box_kernel, dim=2, inputs=[wp.from_torch(moving), wp.from_torch(fixed), out])
    out = out.numpy()
    # flat: two corners each 1 cm deep, k = 1000 N/m -> 20 N up, no torque, no sideways force
    np.testing.assert_allclose(out[0], [0.0, 20.0, 0.0, 20.0], atol=1e-3)
    # tilted by 0.02 rad: corners 1 cm -+ 0.2 sin(0.02) deep; total still 20 N up, torque restoring (< 0)
    assert abs(out[1, 1] - 20.0) < 0.05 and abs(out[1, 0]) < 1e-3 and out[1, 2] < -0.1


def test_separated_boxes_have_no_contact():
    moving = torch.tensor([[0.0, 0.5, 0.3, 0.2, 0.1]])
    fixed = torch.tensor([[0.0, 0.0, 0.0, 1.0, 0.1]])
    out = wp.zeros((1, 4), dtype=float)
    wp.launch(box_box_kernel, dim=1, inputs=[wp.from_torch(moving), wp.from_torch(fixed), out])
    assert np.all(out.numpy() == 0.0)


def test_friction_never_exceeds_the_coulomb_cone_and_opposes_slip():
    rng = np.random.default_rng(0)
    inputs = np.stack([rng.uniform(-0.01, 0.03, 256), rng.uniform(-1, 1, 256), rng.uniform(-2, 2, 256)], 1)
    out = wp.zeros((256, 2), dtype=float)
    wp.launch(penalty_kernel, dim=256, inputs=[wp.array(inputs.astype(np.float32)), out])
    normal, tangent = out.numpy()[:, 0], out.numpy()[:, 1]
    assert np.all(normal >= 0) and np.all(normal[inputs[:, 0] <= 0] == 0)
    assert np.all(np.abs(tangent) <= 0.5 * normal + 1e-5)
    assert np.all(tangent * inputs[:, 2] <= 1e-9)
