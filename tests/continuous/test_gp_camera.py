import math

import torch

from aiflow.continuous import fit_gp_camera
from physics.arm2dof import ArmSensors, TwoLinkArm


def _data(points, seed=0):
    generator = torch.Generator().manual_seed(seed)
    q = torch.tensor([-math.pi / 2, -0.3]) + torch.tensor([1.8, 1.3]) * torch.rand(points, 2, generator=generator)
    q = q.double()
    sensors = ArmSensors()
    clean = sensors.camera(TwoLinkArm(points), q)
    return q, clean + 0.01 * torch.randn(points, 2, generator=generator, dtype=torch.float64), clean


def test_gp_mean_equals_gpytorch_predictive_mean():
    q, y, _ = _data(60)
    camera = fit_gp_camera(q, y, iterations=40)
    test_q, _, _ = _data(10, seed=1)
    camera.gpytorch_model.eval()
    with torch.no_grad():
        reference = camera.gpytorch_model(test_q).mean.T  # (10, 2)
    assert torch.allclose(camera.predict_position(test_q), reference, atol=1e-6)


def test_gp_jacobian_matches_autograd_of_the_mean():
    q, y, _ = _data(40)
    camera = fit_gp_camera(q, y, iterations=20)
    test_q = _data(5, seed=2)[0].requires_grad_(True)
    mean = camera.predict_position(test_q)
    rows = [torch.autograd.grad(mean[:, c].sum(), test_q, retain_graph=True)[0] for c in range(2)]
    autograd_jacobian = torch.stack(rows, 1)
    assert torch.allclose(camera.jacobian(test_q.detach()), autograd_jacobian, atol=1e-8)


def test_gp_predicts_the_distorted_camera_within_its_noise():
    q, y, _ = _data(120)
    camera = fit_gp_camera(q, y, iterations=80)
    test_q, _, clean = _data(50, seed=3)
    error = (camera.predict_position(test_q) - clean).abs()
    assert error.mean() < 0.01
