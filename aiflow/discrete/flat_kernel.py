"""The flat tabulated step (:mod:`aiflow.discrete.tabulated`) of a few agents in two Warp CPU kernels.

At one agent the NumPy step costs its count of array calls (about sixty, a microsecond or more each), not its
arithmetic (a few thousand multiply-adds). Here the same arithmetic, from the same tables, is two launches, one
thread per agent, around one NumPy product:

1. ``flat_posterior_kernel``: ``l_j = ln((x A_blk)_j + e^-16)`` of the stacked observation and prior ``x``
   ``(B, D)`` with the block likelihood, summed into every joint state by the 0/1 matrix ``Gamma``, ``z = l Gamma``
   ``(B, S)``; ``q(s) = softmax(z)``; ``ln p(o) = max z + ln sum exp(z - max z)``; the factor marginals ``q(s) Mu``
   (the posterior) and ``X_0 = q_1 ⊗ .. ⊗ q_F``;
2. ``y = X_0 Phi`` over the flat table's columns before the children's (one BLAS product: a Warp loop costs about
   2 ns a multiply-add on the CPU, the product a fraction of that);
3. ``flat_plans_kernel``: ``G(pi) = sum_{tau, o} y_o (ln(y_o + e^-16) [- y_w]) + y_h(pi)``,
   ``q(pi) = softmax(ln E - gamma G)``, the plan of the largest ``q(pi)`` (the first of ties) and its first
   controls, the model average ``sum_pi q(pi) y_{pi, tau}`` (depth 0 is the posterior itself), the next prior (the
   marginals of ``T_c X_0`` for the chosen first control ``c``) and ``F = missing - ln p(o)`` per plan.

The numbers are the NumPy step's to float32 rounding (sums taken in another order), so an action can differ only
between plans tied to rounding. Each agent gets one row ``[posterior (F M) | F (P) | G (P) | q(pi) (P) | average
((L + 1) F M) | prior_next (F M)]``; a flag is raised when an input entry is negative, infinite or NaN (then the
full checks run and name the argument). The kernels are compiled once for every shape (the sizes are read from
the arrays) and kept in Warp's kernel cache across processes; each launch is replayed as a captured CPU graph where
Warp has CPU capture. The buffers of each batch size are kept with the tables; float32 on the CPU only.
"""

from __future__ import annotations

import numpy as np
import torch
import warp as wp

from physics.replay import CPU_CAPTURE_LOCK

from .maths import LOG_EPSILON

#: the largest batch the kernels take: one CPU thread runs the agents in turn, so from a few tens of agents the
#: NumPy step's products, which share each table read over the batch, are cheaper (T-maze on this project's CPU:
#: 57 against 124 us at 1 agent, 155 against 241 us at 16, 248 against 239 us at 32)
KERNEL_BATCH_LIMIT = 16


@wp.kernel(enable_backward=False)
def flat_posterior_kernel(
    stacked: wp.array2d(dtype=wp.float32),
    evidence: wp.array2d(dtype=wp.float32),
    evidence_bias: wp.array(dtype=wp.float32),
    gather: wp.array2d(dtype=wp.float32),
    marginal: wp.array2d(dtype=wp.float32),
    joint_index: wp.array2d(dtype=wp.int32),
    missing: wp.float32,
    joint: wp.array2d(dtype=wp.float32),
    X: wp.array2d(dtype=wp.float32),
    out: wp.array2d(dtype=wp.float32),
    invalid: wp.array(dtype=wp.int32),
):
    """State inference of agent ``b`` from its stacked observation and prior ``(B, D)``: the posterior (the first
    ``F M`` entries of its row of ``out``), ``F`` (the next entry) and ``X_0`` ``(B, S)``; ``joint`` ``(B, S)``
    scratch; ``invalid[0] = 1`` where an input entry is negative, infinite or NaN."""
    b = wp.tid()
    D, E = evidence.shape[0], evidence.shape[1]
    S, K, F = gather.shape[1], marginal.shape[1], joint_index.shape[1]
    for i in range(D):
        v = stacked[b, i]
        if not (v >= 0.0 and v < wp.inf):  # False for NaN
            wp.atomic_max(invalid, 0, 1)
    # z = ln(x A_blk + eps) Gamma, q(s) = softmax(z)
    for s in range(S):
        joint[b, s] = wp.float32(0.0)
    for j in range(E):
        acc = wp.float32(0.0)
        for i in range(D):
            acc += stacked[b, i] * evidence[i, j]
        log_j = wp.log(acc + evidence_bias[j])
        for s in range(S):
            joint[b, s] += log_j * gather[j, s]
    top = joint[b, 0]
    for s in range(1, S):
        top = wp.max(top, joint[b, s])
    total = wp.float32(0.0)
    for s in range(S):
        e = wp.exp(joint[b, s] - top)
        joint[b, s] = e
        total += e
    for s in range(S):
        joint[b, s] = joint[b, s] / total
    for k in range(K):  # the factor marginals: the posterior
        acc = wp.float32(0.0)
        for s in range(S):
            acc += joint[b, s] * marginal[s, k]
        out[b, k] = acc
    for s in range(S):  # X_0 = q_1 ⊗ .. ⊗ q_F
        if F == 1:
            X[b, s] = joint[b, s]
        else:
            x = out[b, joint_index[s, 0]]
            for f in range(1, F):
                x *= out[b, joint_index[s, f]]
            X[b, s] = x
    out[b, K] = missing - (top + wp.log(total))  # F = missing - ln p(o), repeated over the plans below


@wp.kernel(enable_backward=False)
def flat_plans_kernel(
    Y: wp.array2d(dtype=wp.float32),
    X: wp.array2d(dtype=wp.float32),
    flat: wp.array2d(dtype=wp.float32),
    log_habits: wp.array(dtype=wp.float32),
    first: wp.array(dtype=wp.int32),
    first_action: wp.array2d(dtype=wp.int64),
    precision: wp.float32,
    plan_length: int,
    outcomes: int,
    novelty: int,
    out: wp.array2d(dtype=wp.float32),
    action: wp.array2d(dtype=wp.int64),
):
    """The plans of agent ``b`` from ``y = X_0 Phi`` ``(B, C')`` (the columns before the children's): ``G``, ``q(pi)``,
    the chosen plan, the model average and the next prior (see the module docstring)."""
    b = wp.tid()
    S, P = X.shape[1], log_habits.shape[0]
    W = out.shape[1]
    K = (W - 3 * P) // (plan_length + 3)
    eps = wp.float32(LOG_EPSILON)
    LO = plan_length * outcomes
    count = P * LO
    linear = count * (1 + novelty)
    predictions = linear + P
    depth = (plan_length + 1) * K
    children = predictions + P * depth
    # every plan's expected free energy and the plan posterior
    free, efe, post = K, K + P, K + 2 * P
    free_energy = out[b, K]
    top = wp.float32(-wp.inf)
    for p in range(P):
        g = wp.float32(0.0)
        for j in range(LO):
            c = p * LO + j
            o = Y[b, c]
            surprise = wp.log(o + eps)
            if novelty != 0:
                surprise -= Y[b, count + c]
            g += o * surprise
        g += Y[b, linear + p]
        out[b, free + p] = free_energy
        out[b, efe + p] = g
        logit = log_habits[p] - precision * g
        out[b, post + p] = logit
        top = wp.max(top, logit)
    total = wp.float32(0.0)
    for p in range(P):
        e = wp.exp(out[b, post + p] - top)
        out[b, post + p] = e
        total += e
    best = int(0)  # noqa: UP018  (a dynamic Warp variable, mutated in the loop)
    for p in range(P):
        q = out[b, post + p] / total
        out[b, post + p] = q
        if q > out[b, post + best]:
            best = p
    for f in range(action.shape[1]):
        action[b, f] = first_action[best, f]
    # the Bayesian model average (depth 0: the posterior, sum_pi q(pi) = 1) and the next prior under the chosen
    # plan's first control
    average = post + P
    for k in range(K):
        out[b, average + k] = out[b, k]
    for t in range(K, depth):
        out[b, average + t] = wp.float32(0.0)
    for p in range(P):
        q = out[b, post + p]
        for t in range(K, depth):
            out[b, average + t] += q * Y[b, predictions + p * depth + t]
    chosen = children + first[best] * K
    following = average + depth
    for k in range(K):
        acc = wp.float32(0.0)
        for s in range(S):
            acc += X[b, s] * flat[s, chosen + k]
        out[b, following + k] = acc


def _replay(launch: wp.Launch):
    """A zero-argument call that replays ``launch``: its CPU graph where this Warp captures on the CPU (about a
    microsecond per replay; a recorded launch rebuilds its argument struct at every call, about half a microsecond
    per argument), else the recorded launch itself."""
    with CPU_CAPTURE_LOCK:  # Warp's CPU capture is process-wide (physics.replay.CPU_CAPTURE_LOCK)
        try:
            wp.capture_begin(device="cpu")
        except Exception:  # a Warp without CPU capture, or a capture already running
            return launch.launch
        try:
            launch.launch()
        finally:
            graph = wp.capture_end(device="cpu")
    return lambda: wp.capture_launch(graph)


class _Run:
    """The kernels' buffers and recorded launches for one batch size."""

    def __init__(self, arrays: dict, batch: int) -> None:
        device = "cpu"
        D, S = arrays["evidence"].shape[0], arrays["gather"].shape[1]
        self.stacked = wp.zeros((batch, D), dtype=wp.float32, device=device)
        self.joint = wp.zeros((batch, S), dtype=wp.float32, device=device)  # scratch
        self.X = wp.zeros((batch, S), dtype=wp.float32, device=device)
        self.Y = wp.zeros((batch, arrays["head"].shape[1]), dtype=wp.float32, device=device)
        self.out = wp.zeros((batch, arrays["width"]), dtype=wp.float32, device=device)
        self.action = wp.zeros((batch, arrays["first_action"].shape[1]), dtype=wp.int64, device=device)
        self.invalid = wp.zeros(1, dtype=wp.int32, device=device)
        state = [arrays[name] for name in ("evidence", "evidence_bias", "gather", "marginal", "joint_index")]
        self.posterior = wp.launch(
            flat_posterior_kernel,
            dim=batch,
            inputs=[self.stacked, *state, arrays["missing"], self.joint, self.X, self.out, self.invalid],
            device=device,
            record_cmd=True,
        )
        plans = [arrays[name] for name in ("flat", "log_habits", "first", "first_action", "precision", "plan_length")]
        self.plans = wp.launch(
            flat_plans_kernel,
            dim=batch,
            inputs=[self.Y, self.X, *plans, arrays["outcomes"], arrays["novelty"], self.out, self.action],
            device=device,
            record_cmd=True,
        )
        # the launches (and with them every array they write) live as long as their replays
        self.launches = (self.posterior, self.plans)
        self.posterior, self.plans = _replay(self.posterior), _replay(self.plans)
        self.stacked_np, self.X_np, self.Y_np = self.stacked.numpy(), self.X.numpy(), self.Y.numpy()
        self.out_np, self.action_np, self.invalid_np = self.out.numpy(), self.action.numpy(), self.invalid.numpy()


class FlatStepKernel:
    """The flat tabulated step of batches up to :data:`KERNEL_BATCH_LIMIT` agents in two Warp launches around one
    NumPy product (see the module docstring), from the float32 NumPy tables of ``TabulatedStep._make_tables``.

    Copies and pickles of a model drop the Warp arrays (they are rebuilt on first use)."""

    def __init__(self, tables: dict, novelty: bool) -> None:
        self._tables, self._novelty = tables, novelty
        self._arrays: dict | None = None
        self._runs: dict[int, _Run] = {}
        # one step at a time on the shared buffers (a launch releases the GIL), and none while another thread
        # captures a Warp CPU graph (process-wide; physics.replay.CPU_CAPTURE_LOCK): the process-wide lock
        self._lock = CPU_CAPTURE_LOCK

    def __getstate__(self) -> dict:
        return {"_tables": self._tables, "_novelty": self._novelty}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["_tables"], state["_novelty"])

    def __deepcopy__(self, memo: dict) -> FlatStepKernel:
        import copy

        return FlatStepKernel(copy.deepcopy(self._tables, memo), self._novelty)

    def _bind(self, batch: int) -> _Run:
        level = wp.config.log_level  # no Warp banner or module-load line in an agent's loop
        wp.config.log_level = max(level, wp.LOG_WARNING)
        try:
            return self._bind_quietly(batch)
        finally:
            wp.config.log_level = level

    def _bind_quietly(self, batch: int) -> _Run:
        if self._arrays is None:
            t = self._tables
            P, L, K = t["num_plans"], t["plan_length"], t["marginal"].shape[1]
            children = t["flat"].shape[1] - t["num_controls"] * K  # the columns before the children's
            arrays = {
                name: wp.array(np.ascontiguousarray(t[name], dtype=np.float32), dtype=wp.float32, device="cpu")
                for name in ("evidence", "evidence_bias", "gather", "marginal", "flat", "log_habits")
            }
            for name in ("joint_index", "first"):
                arrays[name] = wp.array(np.ascontiguousarray(t[name], dtype=np.int32), dtype=wp.int32, device="cpu")
            first_action = np.ascontiguousarray(t["first_action"], dtype=np.int64)
            arrays["first_action"] = wp.array(first_action, dtype=wp.int64, device="cpu")
            arrays["head"] = np.ascontiguousarray(t["flat"][:, :children], dtype=np.float32)
            arrays["width"] = 3 * P + (L + 3) * K
            arrays["precision"], arrays["missing"] = float(t["precision"]), float(t["missing"])
            arrays["plan_length"], arrays["outcomes"] = int(L), int(t["num_outcomes"])
            arrays["novelty"] = int(self._novelty)
            self._arrays = arrays
        run = self._runs[batch] = _Run(self._arrays, batch)
        return run

    def __call__(self, observation: np.ndarray, prior: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The step's row per agent ``(B, W)`` and action (the chosen plan's first controls) ``(B, F)`` from the
        observation ``(B, G R)`` and the prior ``(B, F M)`` (float32); None when an input entry is negative,
        infinite or NaN."""
        batch = observation.shape[0]
        with self._lock:
            run = self._runs.get(batch) or self._bind(batch)
            split = observation.shape[1]
            run.stacked_np[:, :split] = observation
            run.stacked_np[:, split:] = prior
            run.invalid_np[0] = 0
            run.posterior()
            if run.invalid_np[0]:
                return None
            np.matmul(run.X_np, self._arrays["head"], out=run.Y_np)  # y = X_0 Phi: one BLAS product
            run.plans()
            return run.out_np.copy(), run.action_np.copy()


def outputs(tables: dict, row: np.ndarray, action: np.ndarray, shape: tuple[int, int]) -> dict[str, torch.Tensor]:
    """The step's outputs as tensors on the memory of the kernels' rows ``(B, W)`` (see :class:`FlatStepKernel`)."""
    batch, (F, M) = row.shape[0], shape
    K, P, L = F * M, tables["num_plans"], tables["plan_length"]
    average = row[:, K + 3 * P : K + 3 * P + (L + 1) * K].reshape(batch, L + 1, F, M)
    return {
        "posterior": torch.from_numpy(row[:, :K].reshape(batch, F, M)),
        "free_energy": torch.from_numpy(row[:, K : K + P]),
        "expected_free_energy": torch.from_numpy(row[:, K + P : K + 2 * P]),
        "plan_posterior": torch.from_numpy(row[:, K + 2 * P : K + 3 * P]),
        "average_states": torch.from_numpy(average.transpose(0, 2, 1, 3)),
        "action": torch.from_numpy(action),
        "prior_next": torch.from_numpy(row[:, row.shape[1] - K :].reshape(batch, F, M)),
    }
