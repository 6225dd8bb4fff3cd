"""The live view of ``aiflow view TASK``: a task's closed loop in real time (or slowed, paused, stepped) with its
scene, sampled rollouts, plots and sliders in the browser.

* :mod:`tasks._view.control` what the page changes, free of any GUI library: the tunable :class:`Parameter`
  (slider range and validation), :class:`ViewControl` (pause / step / reset / speed and pending slider values,
  shared between the page's thread and the control loop) and the config file that ``aiflow run --config``
  reads;
* :mod:`tasks._view.adapters` one adapter per task (``omni-push``, ``push-pull``, ``cartpole-swingup``,
  ``quadruped-standup``, ``arm-push``, ``stacking``, ``whole-body-pick``): builds the stepping loop of a single
  trial, applies slider values to the running controller and takes a :class:`~tasks._view.adapters.Snapshot`
  (poses, a subset of the rollouts with their weights, the plan, cost terms, temperatures, mode shares, beliefs);
* :mod:`tasks._view.world` the 3-D tasks' scenes: a Newton world drawn from its model's shapes, one frame per
  body;
* :mod:`tasks._view.server` the page itself, served by `viser <https://viser.studio>`_ (optional dependency,
  ``pip install aiflow[view]``), imported only by the ``view`` subcommand.

The package name starts with an underscore, so the task discovery of :mod:`tasks` does not import it (nor viser).
"""
