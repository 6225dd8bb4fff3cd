"""Batched simulators behind one contract (:class:`physics.protocol.Simulator`, checked by behaviour in
``tests/physics/test_contract.py``).

Every simulator resets K worlds to one observed state, rolls out K input sequences ``(K, T, m)`` without changing
that state (the Warp simulators in one fused kernel launch: one thread per world, the time loop inside the
kernel) and returns a :class:`physics.protocol.Rollout`: states (TensorDict, batch ``(K, T)``) and contact forces
``(K, T, C)`` of named contact groups; ``step`` advances the nominal "real world" and returns its contact forces.

* :class:`physics.point_robot.PointRobot` holonomic point robot among circles and boxes, ``m = 2``, ``C = 1``.
* :class:`physics.planar_push.PlanarPush` omnidirectional base pushing a box or a sphere among walls and
  obstacles, ``m = 3`` (world or body frame), ``C = 2`` (obstacle force on robot, on object).
* :class:`physics.diffdrive.DiffDrivePush` the same with a differential-drive robot, ``m = 2``.
* :class:`physics.panda.PandaArm` torque-controlled 7-DOF Franka Emika Panda in Newton (Featherstone),
  ``m = 7``, URDF in ``physics/assets/panda.urdf``.
* :class:`physics.newton.model.ModelWorlds` any URDF or MJCF model (K worlds in one Newton model, Featherstone),
  inputs from the file's actuators (:class:`physics.newton.model.Actuator`), contact groups by body name.
* :mod:`physics.contact` planar contact geometry and penalty contact with Coulomb friction (Warp functions).
* :mod:`physics.simulator` shared machinery: per-world randomisation (:class:`Randomisation`), reset, ``step``
  for the nominal "real world" (``sim.clone()``), and ``rollout_differentiable`` (``wp.Tape`` -> torch autograd).
* :mod:`physics.threads` the K worlds split into chunks run on several CPU threads (``sim.set_threads(n)``), chunk
  sizes balanced from the measured times.

The classes are importable from here (``from physics import PlanarPush``); Warp is imported on first use.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "PointRobot": "physics.point_robot",
    "PlanarPush": "physics.planar_push",
    "PandaArm": "physics.panda",
    "DiffDrivePush": "physics.diffdrive",
    "ModelWorlds": "physics.newton.model",
    "Actuator": "physics.newton.model",
    "WarpSimulator": "physics.simulator",
    "Randomisation": "physics.protocol",
    "Rollout": "physics.protocol",
    "Step": "physics.protocol",
    "Simulator": "physics.protocol",
    "StateSpec": "physics.protocol",
    "ControlSpec": "physics.protocol",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'physics' has no attribute {name!r}")
