import logging

import lightning as L
import pytest
import torch

from aiflow.continuous import CameraGPRegression, fit_gp_camera
from aiflow.learn import GPCameraFit, camera_readings

logging.getLogger("lightning.pytorch").setLevel(logging.WARNING)


def _fit(module, steps):
    trainer = L.Trainer(
        max_steps=steps,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    trainer.fit(module)
    return module


def test_lightning_fit_raises_the_marginal_likelihood_and_equals_the_plain_fit():
    q, y, _ = camera_readings(60, generator=torch.Generator().manual_seed(0))
    module = GPCameraFit(q, y, learning_rate=0.1)
    initial = module.log_marginal_likelihood()
    camera = _fit(module, 40).camera()
    assert len(module.history) == 40
    assert camera.log_marginal_likelihood > initial + 100.0
    reference = fit_gp_camera(q, y, iterations=40, learning_rate=0.1)  # one implementation: same Adam path
    assert torch.allclose(camera.weights, reference.weights, atol=1e-8)
    assert torch.allclose(camera.lengthscale, reference.lengthscale, atol=1e-10)
    assert abs(camera.log_marginal_likelihood - reference.log_marginal_likelihood) < 1e-8


def test_lightning_fit_predicts_held_out_configurations_and_recovers_the_camera_noise():
    generator = torch.Generator().manual_seed(1)
    q, y, _ = camera_readings(120, generator=generator)
    camera = _fit(GPCameraFit(q, y), 150).camera()
    test_q, _, clean = camera_readings(50, generator=generator)
    error = (camera.predict_position(test_q) - clean).abs()
    assert error.mean() < 0.005 and error.max() < 0.03  # camera noise sigma_v = 0.01 m
    noise = camera.noise_variance.sqrt()
    assert torch.all((noise > 0.008) & (noise < 0.015))  # the fitted noise recovers sigma_v


def test_bad_gp_inputs_raise():
    with pytest.raises(ValueError, match="positions/readings"):
        CameraGPRegression(torch.zeros(5, 2), torch.zeros(4, 2))
    with pytest.raises(ValueError, match="positions/readings"):
        GPCameraFit(torch.full((5, 2), float("nan")), torch.zeros(5, 2))
    with pytest.raises(ValueError, match="learning_rate"):
        GPCameraFit(torch.zeros(5, 2), torch.zeros(5, 2), learning_rate=0.0)
    with pytest.raises(ValueError, match="count"):
        camera_readings(0)
    with pytest.raises(ValueError, match="iterations"):
        fit_gp_camera(torch.zeros(5, 2), torch.zeros(5, 2), iterations=-1)
