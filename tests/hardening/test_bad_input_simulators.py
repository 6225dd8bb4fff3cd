"""Bad settings thrown at the planar Warp simulators' constructors (found by an adversarial probe): each is a
``ValueError`` naming the setting, where ``True`` passed as one world, ``dt=None`` raised a bare ``TypeError``
and an infinite robot radius reached the kernels."""

from __future__ import annotations

import math

import pytest

pytest.importorskip("warp")

from physics import PlanarPush, PointRobot  # noqa: E402


@pytest.mark.parametrize("simulator", [PointRobot, PlanarPush])
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"num_worlds": True}, "num_worlds must be a positive int, got True"),
        ({"dt": None}, "dt must be positive and finite, got None"),
        ({"dt": "x"}, "dt must be positive and finite"),
        ({"dt": math.inf}, "dt must be positive and finite, got inf"),
        ({"robot_radius": math.inf}, "robot_radius must be positive and finite, got inf"),
        ({"max_speed": math.inf}, "max_speed must be positive and finite, got inf"),
    ],
)
def test_bad_settings_are_named(simulator, kwargs, match):
    with pytest.raises(ValueError, match=match):
        simulator(**kwargs)
