"""aiflow: a differentiable torch/Warp toolkit for robot control with Active Inference and MPPI.

Sub-packages, one concept each:

- :mod:`aiflow.discrete`   categorical generative models, state inference, expected free energy, plan selection
- :mod:`aiflow.bt`         behaviour-tree prior nodes and adaptive action selection (on top of py_trees)

The logarithm convention used everywhere is ``ln(x + e^-16)`` (see :func:`aiflow.discrete.maths.log_stable`).
"""

__version__ = "0.1.0"
