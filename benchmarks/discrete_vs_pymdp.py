"""Throughput of one discrete Active Inference step: aiflow vs inferactively-pymdp (JAX, jitted), in one run.

Three models, each defined once in pymdp's layout (object arrays, ``B[s', s, a]``, log-preferences) and read by
aiflow through ``from_pymdp``, so both libraries run the same model on the same plans:

- ``factors``: 5 binary state factors, each with its own idle/act control, B_act = [[.95, .9], [.05, .1]],
  A = 0.9 on the diagonal, C = [1, 0] per modality, policy length 2 (1024 plans).
- ``tmaze``: the T-maze of the literature (location x context; reward and cue modalities depend on both),
  policy length 2 (16 plans).
- ``grid``: a 7 x 7 grid world (49 locations; stay/up/down/left/right), noisy location sensor, a goal corner,
  policy length 3 (125 plans).

One step = state inference + expected free energy of every plan + plan posterior + action (+ the prior for the next
step). aiflow is timed four ways: ``ActiveInferenceAgent.step`` as a user's loop calls it (the tabulated step,
eager), the differentiable ``forward`` (:meth:`differentiable_forward`, what training runs), ``model.lean_step()``
(exported, compiled in memory by inductor) and ``model.lean_step(ahead_of_time=True)`` (exported, compiled by
AOTInductor, cached on disk); pymdp as one jitted function. The first step's plan posteriors of both libraries are
compared (max |difference|), and the first step of a fresh Python process is timed at batch 1 for the agent and for
both lean steps (compile, or the cache load, included; the benchmark's own run has filled both caches just before).
Targets: ``agent.step`` at batch 1 at or below pymdp's jitted step; a lean step >= 1.5x pymdp at batch 1 and
>= 10x at batch 1000.
Run: ``python benchmarks/discrete_vs_pymdp.py [--threads N] [--repeats N] [--models factors,tmaze,grid]
[--no-first-step]``.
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


def aiflow_model(problem: Problem, policies=None):
    from aiflow.discrete import from_pymdp

    return from_pymdp(
        problem.A,
        problem.B,
        problem.C,
        problem.D,
        A_dependencies=problem.A_dependencies,
        B_dependencies=problem.B_dependencies,
        policy_len=problem.policy_len,
        policies=policies,
    )


def aiflow_steps(problem: Problem, batch: int, repeats: int, policies) -> tuple[float, float, float, float, np.ndarray]:
    """Seconds per step of ``ActiveInferenceAgent.step`` (the documented loop, as a user writes it: no
    ``inference_mode``), of the differentiable ``forward``, of ``lean_step`` (exported, inductor) and of
    ``lean_step(ahead_of_time=True)``, and the first step's plan posterior."""
    from aiflow.discrete import ActiveInferenceAgent

    model = aiflow_model(problem, policies)
    observation = model.observation_from_indices(torch.tensor([problem.observation] * batch))
    agent = ActiveInferenceAgent(model, batch)
    first = agent.step(observation)["plan_posterior"].numpy()
    agent.reset()

    def agent_step() -> None:
        agent.step(observation)["action"].numpy()

    agent_time = _timeit(agent_step, repeats)
    with torch.inference_mode():  # every input an inference tensor, as the steps' outputs (one compiled graph)
        observation = model.observation_from_indices(torch.tensor([problem.observation] * batch))
        initial = model.initial_state.expand(batch, -1, -1).contiguous()
    state = {"prior": initial}

    def differentiable() -> None:
        with torch.inference_mode():
            out = model.differentiable_forward(observation, state["prior"])
            state["prior"] = out["prior_next"]
            out["action"].numpy()

    differentiable_time = _timeit(differentiable, max(repeats // 10, 3))
    lean = model.lean_step()
    state["prior"] = initial

    def compiled() -> None:
        with torch.inference_mode():
            action, state["prior"], _, _ = lean(observation, state["prior"])
            action.numpy()

    compiled_time = _timeit(compiled, repeats)
    ahead = model.lean_step(ahead_of_time=True)
    state["prior"] = initial

    def ahead_of_time() -> None:
        with torch.inference_mode():
            action, state["prior"], _, _ = ahead(observation, state["prior"])
            action.numpy()

    return agent_time, differentiable_time, compiled_time, _timeit(ahead_of_time, repeats), first


FIRST_STEP = """
import sys, time
start = time.perf_counter()
sys.path.insert(0, {root!r})
import torch
torch.set_num_threads({threads})
from benchmarks.discrete_vs_pymdp import {builder}, aiflow_model
from aiflow.discrete import ActiveInferenceAgent
problem = {builder}()
model = aiflow_model(problem)
observation = model.observation_from_indices(torch.tensor([problem.observation]))
ready = time.perf_counter()
if {lean!r}:
    with torch.inference_mode():
        step = model.lean_step(ahead_of_time={lean!r} == "aot")
        step(observation, model.initial_state.expand(1, -1, -1).contiguous())[0].numpy()
else:
    ActiveInferenceAgent(model).step(observation)["action"].numpy()
print(time.perf_counter() - ready, ready - start)
"""


def first_step(name: str, threads: int, lean: bool | str) -> tuple[float, float]:
    """Seconds of the first step at batch 1 in a fresh Python process (tables, or compile and cache load, included)
    and of its imports and model building before it."""
    import subprocess

    root = str(Path(__file__).resolve().parents[1])
    code = FIRST_STEP.format(root=root, threads=threads, builder=f"{name}_problem", lean=lean)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=root)
    step, setup = (float(x) for x in out.stdout.split())
    return step, setup


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--threads", type=int, default=1, help="CPU threads for torch (and XLA's intra-op pool)")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--models", default="factors,tmaze,grid")
    parser.add_argument("--no-first-step", action="store_true", help="skip the fresh-process first-step runs")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    os.environ.setdefault("XLA_FLAGS", f"--xla_cpu_multi_thread_eigen={'true' if args.threads > 1 else 'false'}")
    builders = {"factors": factors_problem, "tmaze": tmaze_problem, "grid": grid_problem}

    rows, firsts = [], []
    for name in args.models.split(","):
        problem = builders[name]()
        for batch in (1, 1000):
            repeats = args.repeats * (50 if batch == 1 else 1)
            try:
                theirs, their_first, policies = pymdp_step(problem, batch, max(repeats // 5, 3))
            except ImportError:
                theirs, their_first, policies = None, None, None
            agent, differentiable, compiled, ahead, our_first = aiflow_steps(problem, batch, repeats, policies)
            difference = float(np.abs(our_first - their_first).max()) if their_first is not None else None
            rows.append((name, batch, agent, differentiable, compiled, ahead, theirs, difference))
            print(
                f"measured {name} batch {batch}: agent.step {agent * 1e3:.3f} ms, differentiable "
                f"{differentiable * 1e3:.3f} ms, lean_step {compiled * 1e3:.3f} ms, ahead of time "
                f"{ahead * 1e3:.3f} ms, pymdp {theirs * 1e3 if theirs else float('nan'):.3f} ms",
                flush=True,
            )
        if not args.no_first_step:
            agent_first, setup = first_step(name, args.threads, lean=False)
            lean_first, _ = first_step(name, args.threads, lean=True)
            ahead_first, _ = first_step(name, args.threads, lean="aot")
            firsts.append((name, agent_first, lean_first, ahead_first, setup))
            print(
                f"measured {name} first step of a fresh process: agent.step {agent_first * 1e3:.1f} ms, lean_step "
                f"{lean_first:.2f} s, ahead of time {ahead_first:.2f} s (imports and model {setup:.2f} s before it)",
                flush=True,
            )

    print(f"discrete Active Inference step, {args.threads} thread(s); ms per step (agent-steps per second)")
    print(
        f"{'model':>8} | {'batch':>5} | {'agent.step':>20} | {'differentiable':>20} | {'lean_step':>20} | "
        f"{'ahead of time':>20} | {'pymdp jit':>20} | {'agent':>6} | {'lean':>6} | {'ahead':>6} | {'max |dq(pi)|':>12}"
    )
    print("-" * 168)

    def cell(seconds, batch):
        return f"{seconds * 1e3:8.3f} ({batch / seconds:9.0f})" if seconds else f"{'n/a':>20}"

    def ratio(theirs, ours):
        return f"{theirs / ours:5.1f}x" if theirs else f"{'n/a':>6}"

    for name, batch, agent, differentiable, compiled, ahead, theirs, difference in rows:
        diff = f"{difference:12.1e}" if difference is not None else f"{'n/a':>12}"
        print(
            f"{name:>8} | {batch:>5} | {cell(agent, batch)} | {cell(differentiable, batch)} | "
            f"{cell(compiled, batch)} | {cell(ahead, batch)} | {cell(theirs, batch)} | {ratio(theirs, agent)} | "
            f"{ratio(theirs, compiled)} | {ratio(theirs, ahead)} | {diff}"
        )
    for name, agent_first, lean_first, ahead_first, setup in firsts:
        print(
            f"first step, fresh process, batch 1, {name}: agent.step {agent_first * 1e3:.1f} ms, lean_step "
            f"{lean_first:.2f} s, ahead of time {ahead_first:.2f} s (after {setup:.2f} s of imports and model "
            "building; both caches filled by this run)"
        )
    for name, batch, agent, _, compiled, ahead, theirs, _ in rows:
        if not theirs:
            continue
        goal = 1.5 if batch == 1 else 10.0
        goals = [("lean_step", compiled, goal), ("lean_step(ahead_of_time=True)", ahead, goal)]
        if batch == 1:
            goals.insert(0, ("agent.step", agent, 1.0))
        for label, seconds, goal in goals:
            met = theirs / seconds >= goal
            print(
                f"target {name} batch {batch} {label}: >= {goal:g}x pymdp -> {theirs / seconds:.1f}x "
                f"({'met' if met else 'NOT met'})"
            )


if __name__ == "__main__":
    main()
