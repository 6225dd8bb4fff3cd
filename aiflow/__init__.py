"""aiflow: a differentiable torch/Warp toolkit for robot control with Active Inference and MPPI.

Sub-packages, one concept each:

- :mod:`aiflow.discrete`   categorical generative models, state inference, expected free energy, plan selection
- :mod:`aiflow.bt`         behaviour-tree prior nodes and adaptive action selection (on top of py_trees)
- :mod:`aiflow.continuous` continuous Active Inference for arms: free energies, AIC, u-AIC, GP camera, faults
- :mod:`aiflow.mppi`       MPPI over torch callables or batched Warp simulators, Halton-spline noise, temperature
- :mod:`aiflow.learn`      tuning and training: CMA-ES / gradient auto-tuning of MPPI costs, Lightning modules
- :mod:`aiflow.compat`     other libraries' APIs on aiflow's engine (pytorch_mppi's ``MPPI``)

The logarithm convention used everywhere is ``ln(x + e^-16)`` (see :func:`aiflow.discrete.maths.log_stable`).
"""

__version__ = "0.1.0"
