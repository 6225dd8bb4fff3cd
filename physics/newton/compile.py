"""How Newton's Warp modules are compiled for the batched worlds: forward kernels only.

The Newton worlds of aiflow (:class:`physics.newton.worlds.NewtonWorlds`, :class:`physics.newton.model.ModelWorlds`,
:class:`physics.panda.PandaArm`) are sampling or simulation models: MPPI rolls them out without gradients and
nothing records them on a ``wp.Tape``. Warp generates, by default (``enable_backward``), the adjoint of every kernel
of a module next to its forward kernel; for Newton's XPBD, Featherstone and articulation modules that is about as
much code again, so the first compile of a 3-D world (tens of seconds on a CPU) pays for kernels that never run.
Newton declares its collision kernels forward-only already; :func:`compile_forward_only` does the same for the rest
of its loaded modules.
"""

from __future__ import annotations

import sys


def compile_forward_only() -> int:
    """Switch off the backward kernels (``enable_backward = False``) of every Warp module of Newton loaded so far.

    A module is Newton's when a kernel defined in a ``newton`` Python module belongs to it; a module whose option is
    off already is left alone (setting an option marks a module modified, which would reload it). It first loads
    the modules of the two solvers the worlds use (XPBD, Featherstone: Newton imports them on first access). Call it
    before a world's first launch, model finalisation included, so that no module is compiled yet: each is then
    compiled once, forward-only (its cache entry differs from the one with adjoints). Options are per process:
    gradients through Newton's own kernels (a ``wp.Tape`` over a Newton solver step) are not available in a process
    that has built these worlds.

    Returns:
        the number of modules switched in this call (0 when every one is forward-only already).
    """
    import newton
    import warp as wp

    _ = newton.solvers.SolverXPBD, newton.solvers.SolverFeatherstone  # their kernel modules load on first access

    modules = {}
    for name, python_module in list(sys.modules.items()):
        if not name.startswith("newton") or python_module is None:
            continue
        for value in list(vars(python_module).values()):
            if isinstance(value, wp.Kernel) and value.func.__module__.startswith("newton"):
                modules[value.module.name] = value.module
    switched = 0
    for module in modules.values():
        if wp.get_module_options(module).get("enable_backward", True):
            wp.set_module_options({"enable_backward": False}, module=module)
            switched += 1
    return switched
