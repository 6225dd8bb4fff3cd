"""Training and tuning. :mod:`aiflow.learn.autotune`: CMA-ES (batched candidates, optuna storage) and gradient
tuning of MPPI cost weights, noise and temperature bounds."""
