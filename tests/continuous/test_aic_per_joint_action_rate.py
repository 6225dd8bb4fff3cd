"""The AIC's action rate k_a may be one value per joint (arms whose joint inertias differ widely, e.g. the Panda)."""

import pytest
import torch

from aiflow.continuous import AIC


def _one_step(action_rate) -> torch.Tensor:
    controller = AIC(3, action_rate=action_rate)
    controller.reset(torch.zeros(2, 3, dtype=torch.float64))
    readings = {"q": torch.full((2, 3), 0.1, dtype=torch.float64), "qd": torch.zeros(2, 3, dtype=torch.float64)}
    controller.step(readings, torch.zeros(3, dtype=torch.float64))
    return controller.step(readings, torch.zeros(3, dtype=torch.float64))


def test_per_joint_rates_scale_each_joints_action():
    scalar = _one_step(500.0)
    per_joint = _one_step([500.0, 1000.0, 50.0])
    assert torch.allclose(per_joint[:, 0], scalar[:, 0])
    assert torch.allclose(per_joint[:, 1], 2 * scalar[:, 1])
    assert torch.allclose(per_joint[:, 2], 0.1 * scalar[:, 2])


@pytest.mark.parametrize("rate", [[1.0, 2.0], [1.0, -2.0, 3.0]])
def test_bad_per_joint_rates_raise_value_error(rate):
    with pytest.raises(ValueError, match="action_rate"):
        AIC(3, action_rate=rate)
