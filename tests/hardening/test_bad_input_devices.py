"""Tensors on a device that holds no values (``meta``), the one wrong device every machine has: each entry point
names the argument, where torch raised "Cannot copy out of meta tensor" or "Tensor.item() cannot be called on
meta tensors" from inside."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from aiflow.compat import pytorch_mppi
from aiflow.continuous import AIC, UAIC
from aiflow.discrete import from_pymdp
from aiflow.mppi import MPPI

META = torch.ones(1, device="meta")
ZERO = torch.zeros(1, 2, dtype=torch.float64)


def _dynamics(x, u):
    return x + u


def _cost(x, u):
    return (x**2).sum(-1)


def _controller(kind):
    controller = {"aic": AIC, "uaic": UAIC}[kind]()
    controller.reset(ZERO)
    return controller


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: MPPI(_dynamics, _cost, 1, 8, 3).command(META), "state: a tensor on the meta device"),
        (lambda: MPPI(_dynamics, _cost, 1, 8, 3, u_max=META), "u_max: a tensor on the meta device"),
        (lambda: pytorch_mppi.MPPI(_dynamics, _cost, 1, torch.eye(1), 8, 3).command(META), "state: a tensor on"),
        (lambda: pytorch_mppi.MPPI(_dynamics, _cost, 1, torch.eye(1, device="meta")), "noise_sigma: a tensor on"),
        (
            lambda: from_pymdp([np.eye(2)], [np.stack([np.eye(2)] * 2, -1)])(torch.ones(1, 1, 2, device="meta")),
            "observation: a tensor on the meta device",
        ),
        (lambda: UAIC().reset(torch.zeros(1, 2, device="meta")), "position: a tensor on the meta device"),
        (lambda: _controller("uaic").step({"q": ZERO, "qd": ZERO}, torch.zeros(2, device="meta")), "goal: a tensor"),
        (
            lambda: _controller("aic").step({"q": torch.zeros(1, 2, device="meta"), "qd": ZERO}, torch.zeros(2)),
            r"readings\['q'\]: expected real numbers, got a meta tensor",
        ),
    ],
)
def test_a_meta_tensor_is_named_at_the_boundary(call, match):
    with pytest.raises(ValueError, match=match):
        call()
