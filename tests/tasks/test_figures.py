import matplotlib
import numpy as np
import py_trees
import pytest

from aiflow.bt import Action, render_png
from tasks._figures import trajectory_figure, trajectory_gif


@pytest.fixture
def svg_backend():
    """A backend other than the test run's, to see whether anything switches it."""
    before = matplotlib.get_backend()
    matplotlib.use("svg")
    yield "svg"
    matplotlib.use(before)


def test_writing_figures_keeps_the_callers_matplotlib_backend(svg_backend, tmp_path):
    # a notebook's inline backend must survive a task writing its figures (no matplotlib.use inside aiflow)
    robot = np.stack([np.linspace(-1, 1, 12), np.zeros(12)], axis=-1)
    obj = np.stack([np.linspace(0, 1, 12), np.zeros(12), np.zeros(12)], axis=-1)
    scene = dict(robot=robot, robot_radius=0.2, circles=np.array([[0.5, 0.5, 0.1]]), boxes=np.zeros((0, 5)),
                 limits=(-2, 2, -2, 2), goal=np.array([1.5, 0.0, 0.0]), obj=obj, object_size=(0.2, 0.2))  # fmt: skip
    trajectory_figure(tmp_path / "run.png", title="run", **scene)
    trajectory_gif(tmp_path / "run.gif", max_frames=4, **scene)
    render_png(Action("act", lambda: py_trees.common.Status.SUCCESS), tmp_path / "tree.png")
    assert matplotlib.get_backend() == svg_backend
    for name in ("run.png", "run.gif", "tree.png"):
        assert (tmp_path / name).stat().st_size > 0
