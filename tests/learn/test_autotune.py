import math

import pytest
import torch
from tensordict import TensorDict

from aiflow.learn.autotune import GradientTuner, Parameter, tune_cmaes


def test_cmaes_evaluates_each_generation_in_one_batched_call_and_improves():
    calls = []

    def objective(theta):
        calls.append(theta.shape[0])
        return ((theta.log() - math.log(3.0)) ** 2).sum(1)  # minimum at (3, 3)

    parameters = [Parameter("a", 0.1, 0.01, 100.0), Parameter("b", 30.0, 0.01, 100.0)]
    result = tune_cmaes(objective, parameters, generations=15, population=6, seed=0)
    assert calls == [1] + [6] * 15  # the initial point, then one call per generation
    initial = objective(torch.tensor([[0.1, 30.0]], dtype=torch.float64)).item()
    assert result.best_value < 0.05 * initial
    assert abs(math.log(result.best["a"] / 3.0)) < 0.5 and abs(math.log(result.best["b"] / 3.0)) < 0.5
    assert result.evaluations == 1 + 90 and result.wall_time_s > 0


def test_cmaes_sweep_can_resume_from_a_shared_storage(tmp_path):
    storage = f"sqlite:///{tmp_path / 'sweep.db'}"

    def objective(theta):
        return (theta[:, 0] - 2.0) ** 2

    parameters = [Parameter("x", 1.0, 0.0, 5.0, log=False)]
    first = tune_cmaes(objective, parameters, generations=2, population=4, storage=storage, study_name="s")
    second = tune_cmaes(objective, parameters, generations=2, population=4, storage=storage, study_name="s")
    assert second.evaluations == 8  # the second worker skips the initial point already in the study
    assert second.best_value <= first.best_value


WORKER = """
import sys, time
from pathlib import Path
import torch
from aiflow.learn.autotune import Parameter, tune_cmaes
storage, start = sys.argv[1], Path(sys.argv[2])
while not start.exists():  # both workers are imported and waiting: they start at the same moment
    time.sleep(0.002)
def objective(theta):
    return (theta[:, 0] - 2.0) ** 2 + (theta[:, 1] - 1.0) ** 2
parameters = [Parameter("x", 1.0, 0.0, 5.0, log=False), Parameter("y", 3.0, 0.0, 5.0, log=False)]
result = tune_cmaes(objective, parameters, generations=3, population=4, storage=storage, study_name="shared")
print("evaluations", result.evaluations)
"""


def test_two_workers_started_together_on_a_fresh_storage_share_one_sweep(tmp_path):
    import subprocess
    import sys
    import time
    from pathlib import Path

    import optuna

    root = Path(__file__).resolve().parents[2]
    storage, start = f"sqlite:///{tmp_path / 'sweep.db'}", tmp_path / "start"
    workers = [
        subprocess.Popen(
            [sys.executable, "-c", WORKER, storage, str(start)],
            cwd=root,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(2)
    ]
    time.sleep(8.0)  # let both import torch and optuna and reach the start line
    start.touch()
    outputs = [worker.communicate(timeout=240) for worker in workers]
    for worker, (_, err) in zip(workers, outputs, strict=True):
        assert worker.returncode == 0, err[-2000:]
    evaluations = sorted(int(out.split()[-1]) for out, _ in outputs)
    assert evaluations == [12, 13]  # one of them evaluated the initial point, both ran 3 x 4 candidates
    trials = optuna.load_study(study_name="shared", storage=storage).get_trials(
        states=(optuna.trial.TrialState.COMPLETE,)
    )
    points = [(trial.params["x"], trial.params["y"]) for trial in trials]
    assert len(points) == 25 and len(set(points)) == 25  # each candidate evaluated once
    assert points.count((1.0, 3.0)) == 1  # the initial point once


def test_invalid_parameter_bounds_are_rejected():
    with pytest.raises(ValueError, match="low"):
        Parameter("w", 5.0, 1.0, 2.0)
    with pytest.raises(ValueError, match="log"):
        Parameter("w", 0.5, 0.0, 1.0, log=True)


def test_gradient_tuner_moves_the_goal_weight_to_lower_the_task_loss():
    pytest.importorskip("physics.point_robot")
    from aiflow.mppi import MPPI, PositionToGoal, WeightedCost
    from aiflow.mppi.costs import ControlEffort
    from physics.point_robot import PointRobot

    goal = torch.tensor([1.0, 0.0])
    cost = WeightedCost(
        {"goal": PositionToGoal("robot_pos", goal), "effort": ControlEffort()}, {"goal": 0.05, "effort": 1.0}
    )
    mppi = MPPI(
        PointRobot(64, dt=0.05),
        cost,
        control_dim=2,
        num_samples=64,
        horizon=8,
        noise_sigma=1.0,
        eta_bounds=(5, 20),
        u_min=-1.5,
        u_max=1.5,
        seed=0,
    )

    def loss(rollout):
        return (rollout.states["robot_pos"][:, -1] - goal).norm(dim=-1).sum()

    tuner = GradientTuner(mppi, PointRobot(1, dt=0.05), loss, learning_rate=0.1)
    state = TensorDict({"robot_pos": torch.zeros(2)}, batch_size=())
    before = cost.weights["goal"].item() / cost.weights["effort"].item()
    for _ in range(5):
        action, value = tuner.step(state)
        assert action.shape == (2,) and math.isfinite(value)
    after = cost.weights["goal"].item() / cost.weights["effort"].item()
    assert after > before
