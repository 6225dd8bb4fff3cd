"""Batched simulators behind one protocol (see :mod:`physics.protocol`)."""
