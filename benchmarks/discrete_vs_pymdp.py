"""Throughput of one discrete Active Inference step: aiflow vs inferactively-pymdp (JAX, jitted), in one run.

Three models, each defined once in pymdp's layout (object arrays, ``B[s', s, a]``, log-preferences) and read by
aiflow through ``from_pymdp``, so both libraries run the same model on the same plans:

- ``factors``: 5 binary state factors, each with its own idle/act control, B_act = [[.95, .9], [.05, .1]],
  A = 0.9 on the diagonal, C = [1, 0] per modality, policy length 2 (1024 plans).
- ``tmaze``: the T-maze of the literature (location x context; reward and cue modalities depend on both),
  policy length 2 (16 plans).
- ``grid``: a 7 x 7 grid world (49 locations; stay/up/down/left/right), noisy location sensor, a goal corner,
  policy length 3 (125 plans).

One step = state inference + expected free energy of every plan + plan posterior + action (+ the prior for the
next step). aiflow is timed eagerly (``model(...)``) and through ``model.lean_step()`` (torch.compile); pymdp as
one jitted function. The first step's plan posteriors of both libraries are compared (max |difference|).
Targets: batch 1 at or below pymdp's jitted step, and >= 10x pymdp's agent-steps per second at batch 1000.
Run: ``python benchmarks/discrete_vs_pymdp.py [--threads N] [--repeats N] [--models factors,tmaze,grid]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


@dataclass
class Problem:
    name: str
    A: list
    B: list
    C: list
    D: list
    A_dependencies: list
    B_dependencies: list
    policy_len: int
    observation: list  # outcome index per modality (the first step's observation)


def factors_problem() -> Problem:
    A = [np.array([[0.9, 0.1], [0.1, 0.9]])] * 5
    B = [np.stack([np.eye(2), np.array([[0.95, 0.9], [0.05, 0.1]])], axis=-1)] * 5  # (s', s, a)
    return Problem(
        "factors",
        A,
        B,
        [np.array([1.0, 0.0])] * 5,
        [np.ones(2) / 2] * 5,
        [[f] for f in range(5)],
        [[f] for f in range(5)],
        2,
        [1, 0, 1, 1, 0],
    )


def tmaze_problem(cue_validity: float = 0.9, reward_probability: float = 0.98) -> Problem:
    centre, left, right, cue = range(4)
    location = np.eye(4)
    rewards = np.zeros((3, 4, 2))  # null, reward, loss
    rewards[0, [centre, cue], :] = 1.0
    p = reward_probability
    rewards[1:, left, 0], rewards[1:, left, 1] = (p, 1 - p), (1 - p, p)
    rewards[1:, right, 0], rewards[1:, right, 1] = (1 - p, p), (p, 1 - p)
    cues = np.zeros((3, 4, 2))  # null, cue left, cue right
    cues[0, [centre, left, right], :] = 1.0
    v = cue_validity
    cues[1:, cue, 0], cues[1:, cue, 1] = (v, 1 - v), (1 - v, v)
    moves = np.zeros((4, 4, 4))
    for s in range(4):
        for a in range(4):
            moves[s if s in (left, right) else a, s, a] = 1.0  # the arms are absorbing
    return Problem(
        "tmaze",
        [location, rewards, cues],
        [moves, np.eye(2)[:, :, None]],
        [np.zeros(4), np.array([0.0, 3.0, -6.0]), np.zeros(3)],
        [np.eye(4)[centre], np.ones(2) / 2],
        [[0], [0, 1], [0, 1]],
        [[0], [1]],
        2,
        [centre, 0, 0],
    )


def grid_problem(side: int = 7, noise: float = 0.1) -> Problem:
    n = side * side
    A = np.full((n, n), noise / (n - 1))
    np.fill_diagonal(A, 1 - noise)
    B = np.zeros((n, n, 5))
    for s in range(n):
        row, col = divmod(s, side)
        for a, (dr, dc) in enumerate(((0, 0), (-1, 0), (1, 0), (0, -1), (0, 1))):
            r, c = min(max(row + dr, 0), side - 1), min(max(col + dc, 0), side - 1)
            B[r * side + c, s, a] = 1.0
    C = np.zeros(n)
    C[n - 1] = 4.0
    return Problem("grid", [A], [B], [C], [np.eye(n)[0]], [[0]], [[0]], 3, [0])


def _timeit(step, repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        step()
    best = float("inf")
    for _ in range(3):  # best of three blocks, each the mean of `repeats` steps
        start = time.perf_counter()
        for _ in range(repeats):
            step()
        best = min(best, (time.perf_counter() - start) / repeats)
    return best


def pymdp_agent(problem: Problem, batch: int):
    import jax.numpy as jnp
    from pymdp.agent import Agent

    def batched(arrays):
        return [jnp.broadcast_to(jnp.asarray(a), (batch, *np.shape(a))) for a in arrays]

    num_controls = [b.shape[-1] for b in problem.B]
    return Agent(
        A=batched(problem.A),
        B=batched(problem.B),
        C=batched(problem.C),
        D=batched(problem.D),
        A_dependencies=problem.A_dependencies,
        B_dependencies=problem.B_dependencies,
        num_controls=num_controls,
        policy_len=problem.policy_len,
        batch_size=batch,
        action_selection="deterministic",
    )


def pymdp_step(problem: Problem, batch: int, repeats: int):
    import jax
    import jax.numpy as jnp

    agent = pymdp_agent(problem, batch)
    observation = [jnp.full((batch, 1), o) for o in problem.observation]

    @jax.jit
    def one_step(prior):
        qs = agent.infer_states(observation, empirical_prior=prior)
        q_pi, _ = agent.infer_policies(qs)
        action = agent.sample_action(q_pi)
        return agent.update_empirical_prior(action, qs), action, q_pi

    state = {"prior": agent.D}
    first = np.asarray(one_step(agent.D)[2])

    def step() -> None:
        state["prior"], action, _ = one_step(state["prior"])
        action.block_until_ready()

    # pymdp 1.0.4 wraps the plans in a Policies object whose item access rebuilds the whole array per item
    # (np.asarray over it ran for minutes); take the array itself where it has one
    policies = getattr(agent.policies, "policy_arr", agent.policies)
    return _timeit(step, repeats), first, np.asarray(policies)


def aiflow_steps(problem: Problem, batch: int, repeats: int, policies) -> tuple[float, float, np.ndarray]:
    from aiflow.discrete import from_pymdp

    model = from_pymdp(
        problem.A,
        problem.B,
        problem.C,
        problem.D,
        A_dependencies=problem.A_dependencies,
        B_dependencies=problem.B_dependencies,
        policy_len=problem.policy_len,
        policies=policies,
    )
    with torch.inference_mode():  # every input an inference tensor, as the steps' outputs (one compiled graph)
        observation = model.observation_from_indices(torch.tensor([problem.observation] * batch))
        initial = model.initial_state.expand(batch, -1, -1).contiguous()
        first = model(observation, initial)["plan_posterior"].numpy()
    state = {"prior": initial}

    def eager() -> None:
        with torch.inference_mode():
            out = model(observation, state["prior"])
            state["prior"] = out["prior_next"]
            out["action"].numpy()

    eager_time = _timeit(eager, repeats)
    lean = model.lean_step()
    state["prior"] = initial

    def compiled() -> None:
        with torch.inference_mode():
            action, state["prior"], _, _ = lean(observation, state["prior"])
            action.numpy()

    return eager_time, _timeit(compiled, repeats), first


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--threads", type=int, default=1, help="CPU threads for torch (and XLA's intra-op pool)")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--models", default="factors,tmaze,grid")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    os.environ.setdefault("XLA_FLAGS", f"--xla_cpu_multi_thread_eigen={'true' if args.threads > 1 else 'false'}")
    builders = {"factors": factors_problem, "tmaze": tmaze_problem, "grid": grid_problem}

    rows = []
    for name in args.models.split(","):
        problem = builders[name]()
        for batch in (1, 1000):
            repeats = args.repeats * (50 if batch == 1 else 1)
            try:
                theirs, their_first, policies = pymdp_step(problem, batch, max(repeats // 5, 3))
            except ImportError:
                theirs, their_first, policies = None, None, None
            eager, compiled, our_first = aiflow_steps(problem, batch, repeats, policies)
            difference = float(np.abs(our_first - their_first).max()) if their_first is not None else None
            rows.append((name, batch, eager, compiled, theirs, difference))
            print(
                f"measured {name} batch {batch}: eager {eager * 1e3:.3f} ms, lean_step {compiled * 1e3:.3f} ms, "
                f"pymdp {theirs * 1e3 if theirs else float('nan'):.3f} ms",
                flush=True,
            )

    print(f"discrete Active Inference step, {args.threads} thread(s); ms per step (agent-steps per second)")
    print(
        f"{'model':>8} | {'batch':>5} | {'aiflow eager':>20} | {'aiflow lean_step':>20} | {'pymdp jit':>20} | "
        f"{'speed-up':>8} | {'max |dq(pi)|':>12}"
    )
    print("-" * 112)

    def cell(seconds, batch):
        return f"{seconds * 1e3:8.3f} ({batch / seconds:9.0f})" if seconds else f"{'n/a':>20}"

    for name, batch, eager, compiled, theirs, difference in rows:
        best = min(eager, compiled)
        ratio = f"{theirs / best:7.1f}x" if theirs else f"{'n/a':>8}"
        diff = f"{difference:12.1e}" if difference is not None else f"{'n/a':>12}"
        print(
            f"{name:>8} | {batch:>5} | {cell(eager, batch)} | {cell(compiled, batch)} | {cell(theirs, batch)} | "
            f"{ratio} | {diff}"
        )
    for name, batch, eager, compiled, theirs, _ in rows:
        if theirs:
            ratio = theirs / min(eager, compiled)
            goal = ratio >= 1 if batch == 1 else ratio >= 10
            print(
                f"target {name} batch {batch}: {'>= 1x' if batch == 1 else '>= 10x'} -> {ratio:.1f}x "
                f"({'met' if goal else 'NOT met'})"
            )


if __name__ == "__main__":
    main()
