"""Other libraries' APIs on aiflow's engine, so their users port a script by changing one import.

- :mod:`aiflow.compat.pytorch_mppi`: pytorch_mppi's ``MPPI`` (constructor, attributes, ``command``), built on
  the stages and samplers of :mod:`aiflow.mppi`: ``from aiflow.compat import pytorch_mppi as mppi``.

(pymdp models come in through :func:`aiflow.discrete.pymdp_io.from_pymdp`.)
"""
