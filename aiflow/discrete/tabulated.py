"""The tabulated step of :class:`~aiflow.discrete.model.CategoricalModel`: the numbers of its differentiable
``forward`` from a few products with tables computed ahead from the parameters, eager (no compile).

At one agent a step costs the count of array operations, not the arithmetic. So what does not depend on the agents
is computed once and kept until a parameter changes: the joint transition ``T_c`` ``(S, S)`` of every joint control
``c`` (C order over the factors), its predicted rows ``R T_c`` with ``R = [A; W; h^T]`` (outcomes of all
modalities ``A`` ``(O, S)``, novelty weights ``W``, ``h = sum_g H[A_g] - A^T ln C``, the part of the expected free
energy linear in the state), the block-diagonal likelihood of state inference and ``ln E``. A step is then

- the joint posterior ``q(s) = softmax_s(sum_g ln(A_g^T o_g)(s) + sum_f ln prior_f(s_f))`` (one product of the
  stacked observation and prior with a block matrix, one log, one product with a 0/1 matrix), its factor marginals
  (the posterior) and their product ``X_0`` ``(B, S)``, from which the plans are predicted (as ``forward`` does);
- every plan's expected free energy ``G(pi) = sum_tau [o^T ln o + h^T s (- o^T W s)]`` with ``s = M X_0`` and
  ``o = A s`` (risk, ambiguity and novelty of :func:`~aiflow.discrete.expected_free_energy.expected_free_energy`),
  either *flat*, one product of ``X_0`` with the rows of every plan's composed transitions
  ``M_{pi,tau} = T_{c_tau} .. T_{c_1}`` (small models: :data:`FLAT_TABLE_LIMIT`), or along the plans' prefix tree,
  one product per depth for all prefixes, ``[s; R s]`` of every child from its parent's state, accumulating
  ``G(child) = G(parent) + ..`` and keeping the children that begin some plan;
- ``q(pi) = softmax(ln E - gamma G(pi))`` (the free energy of the window is the same for every plan), the action,
  the next prior (the marginals of ``T_c X_0`` for the chosen control), the Bayesian model average (every
  prediction weighted by the probability of the plans through it) and ``F`` (``-ln p(o)`` of the posterior; with
  independent factors plus the constant of the missing future observations, as ``forward``).

For up to :data:`~aiflow.discrete.flat_kernel.KERNEL_BATCH_LIMIT` float32 agents the flat step runs as two Warp
CPU kernels around one product (:mod:`aiflow.discrete.flat_kernel`: its Python calls are most of the NumPy step's
cost at one agent). Otherwise the arrays are small, so the step runs in NumPy on the tensors' memory (a NumPy call
costs a fraction of a microsecond where a torch call costs microseconds); the outputs are torch tensors on that
memory. It applies to models on the CPU whose transitions depend on their own factor only, over a small joint state
(``_setup_tabulated``), when no gradient is needed; the tables are recomputed when a parameter, a Dirichlet
concentration or a precision is replaced, moved or changed in place (its version counter).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .flat_kernel import KERNEL_BATCH_LIMIT, FlatStepKernel
from .flat_kernel import outputs as flat_kernel_outputs
from .lean import DENSE_EXPANSION_LIMIT, DENSE_TABLE_LIMIT, _block_likelihood
from .maths import LOG_EPSILON, MASKED, log_stable
from .planning import joint_controls, select_action

#: multiply-adds per step above which a model with several independent factors is evaluated factor by factor
#: (the differentiable path) instead of over the joint state: the joint rollout grows with the product of the
#: factors' sizes, the factor-wise one with their sum, so the joint pays only while the batch is small
JOINT_WORK_LIMIT = 2**22


#: the largest table (entries) of the flat tabulated step, which predicts every plan at every depth in one product
#: with the root belief; a larger one (e.g. many plans, or long ones) is read from memory at each step, and the
#: step rolls the plans' prefix tree out depth by depth instead (one small product per depth)
FLAT_TABLE_LIMIT = 2**15


#: products with more multiply-adds than this run through torch (its threads, ``torch.set_num_threads``), the smaller
#: ones in NumPy (a fraction of the call cost); NumPy's BLAS (OpenBLAS) keeps a thread pool of its own, used from
#: 9216 multiply-adds of a matrix-vector product, which on a busy machine contends with torch's and slowed the tree
#: step of the benchmark's models tenfold
NUMPY_PRODUCT_LIMIT = 2**13


#: the factor-by-factor step sums the plans' terms per factor sequence (and spreads them back) by products with the
#: 0/1 incidence ``(F U, P)``: U multiply-adds per plan and factor, where indexing by each plan's sequence costs one
#: element each but several nanoseconds a piece (5 binary factors, 1024 plans, U = 4 at one agent: 3.6 us against
#: 18 us for the gather and 47 us for the bincount); the indexing takes over above this many sequences per factor
INDEX_SEQUENCE_LIMIT = 16


def _product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b`` for ``(n, k) @ (k, m)``: small in NumPy, large through torch."""
    if a.shape[0] * a.shape[1] * b.shape[1] <= NUMPY_PRODUCT_LIMIT:
        return a @ b
    return torch.mm(torch.from_numpy(np.ascontiguousarray(a)), torch.from_numpy(b)).numpy()


def _batched_product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b`` for ``(B, n, k) @ (B, k, m)``: small in NumPy, large through torch (NumPy's batched product of
    strided arrays loops in C without BLAS)."""
    a, b = np.ascontiguousarray(a), np.ascontiguousarray(b)
    if a.shape[0] * a.shape[1] * a.shape[2] * b.shape[2] <= NUMPY_PRODUCT_LIMIT:
        return np.matmul(a, b)
    return torch.bmm(torch.from_numpy(a), torch.from_numpy(b)).numpy()


def _version(tensor: torch.Tensor) -> int:
    try:
        return tensor._version
    except RuntimeError:  # an inference tensor keeps no version counter (and cannot change outside inference mode)
        return -1


class TabulatedStep:
    """The tabulated step of :class:`~aiflow.discrete.model.CategoricalModel` (a mixin: it reads the model's
    parameters and buffers; see the module docstring)."""

    def _setup_tabulated(self) -> None:
        """Decide whether the model has a tabulated step and store the plans' prefix tree over joint controls,
        numbered parent-major (child ``w N + c`` of prefix w under control c): per depth the kept children (None when
        all are kept in order) and every plan's prefix."""
        self._tabulated = False  # or the kind: "factors", "flat" or "tree"
        self._flat_kernel = True  # the flat step of a few float32 agents as Warp kernels (flat_kernel)
        self._tabulated_cache = None
        self._observation_shape = (self.num_modalities, self.outcome_mask.shape[1])
        self._belief_shape = (self.num_factors, self.state_mask.shape[1])
        names = [name for names in self.concentration_names.values() for name in names if name is not None]
        self._tabulated_buffers = [*names, "log_policy_precision", "log_action_precision"]
        plans, steps = self.num_plans, self.plans.shape[1]
        novelty = 2 if self.novelty else 1
        if self.independent and self.num_factors > 1:
            # factor by factor: every factor's distinct control sequences, flat, in one table per factor
            M, R, U = self.state_mask.shape[1], self.outcome_mask.shape[1], self.sequences.shape[1]
            rows = max(int(self.modality_to_factor[:, f].sum()) for f in range(self.num_factors)) * R
            columns = U * steps * rows * novelty + U + U * (steps + 1) * M + max(self.num_controls) * M
            if self.num_factors * M * columns <= FLAT_TABLE_LIMIT:
                self._tabulated, self._tabulated_rows = "factors", rows
                return
        if not all(d == [f] for f, d in enumerate(self.transition_dependencies)):
            return  # coupled transitions: the predicted joint is no product of marginals
        S, N = math.prod(self.state_sizes), math.prod(self.num_controls)
        K = sum(self.outcome_sizes) * novelty + 1
        if S > self.joint_limit or S * N * (S + K) > DENSE_TABLE_LIMIT:
            return
        joint = joint_controls(self.plans, self.num_controls)  # (P, L)
        prefix, widths, select, prefixes = torch.zeros(plans, dtype=torch.long), [1], [], []
        for tau in range(steps):
            kept, prefix = torch.unique(prefix * N + joint[:, tau], sorted=True, return_inverse=True)
            select.append(None if kept.shape[0] == widths[-1] * N else kept)  # sorted and complete: all, in order
            widths.append(int(kept.shape[0]))
            prefixes.append(None if torch.equal(prefix, torch.arange(plans)) else prefix)
        if sum(w * N for w in widths[:-1]) > DENSE_EXPANSION_LIMIT * sum(widths[1:]):
            return  # sparse plan sets: most children would be thrown away
        flat = S * (plans * steps * (sum(self.outcome_sizes) * novelty + S) + plans + N * S)
        self._tabulated = "flat" if flat <= FLAT_TABLE_LIMIT else "tree"
        self._tabulated_work = sum(w * N * (S + K) * S for w in widths[:-1])
        self._tabulated_select, self._tabulated_prefixes = select, prefixes
        self._tabulated_first = joint[:, 0].contiguous()  # (P,) each plan's first joint control
        self._tabulated_strides = torch.tensor([math.prod(self.num_controls[f + 1 :]) for f in range(self.num_factors)])

    def _table_sources(self) -> list[torch.Tensor]:
        """The tensors the tables come from: the parameters, the Dirichlet concentrations and the precisions (the
        other buffers describe the model's structure, fixed when it is built)."""
        sources = list(self._parameters.values())
        for module in self._modules.values():
            sources.extend(module._parameters.values())
        buffers = self._buffers
        sources.extend(buffers[name] for name in self._tabulated_buffers)
        return sources

    def _tabulated_tables(self) -> dict | None:
        """The tables of the tabulated step, recomputed when a source changed; None when a parameter requires a
        gradient and gradients are enabled, or the model is not on the CPU (then the differentiable path runs)."""
        sources = self._table_sources()
        if torch.is_grad_enabled() and any(t.requires_grad for t in sources):
            return None
        # which tensors (the cache holds them, so no other tensor takes their id), their versions and their memory
        try:
            key = [(id(t), t._version, t.data_ptr()) for t in sources]
        except RuntimeError:  # an inference tensor keeps no version counter (and cannot change outside inference mode)
            key = [(id(t), _version(t), t.data_ptr()) for t in sources]
        cache = self._tabulated_cache
        if cache is not None and cache[0] == key:
            return cache[1]
        if self.plans.device.type != "cpu" or sources[0].device.type != "cpu":
            return None
        with torch.no_grad():
            tables = self._make_tables()
        self._tabulated_cache = (key, tables, sources)
        return tables

    def _make_tables(self) -> dict:
        """The tables of the step from the current parameters (see the module docstring), as NumPy arrays."""
        if self._tabulated == "factors":
            return self._make_factor_tables()
        A_pad, entropy, W_pad = self._joint_tables()  # (G, R, S), (S,), (G, R, S)
        T = self._joint_transition()  # (N, S, S): T[c, s', s]
        N, S = T.shape[:2]
        dtype = T.dtype
        F, M, G, P = self.num_factors, self.state_mask.shape[1], self.num_modalities, self.num_plans
        A = torch.cat([A_pad[g, :r] for g, r in enumerate(self.outcome_sizes)])  # (O, S)
        log_c = torch.cat([self.log_preference[g, :r] for g, r in enumerate(self.outcome_sizes)])  # (O,)
        h = (entropy - log_c @ A).unsqueeze(0)  # (1, S)
        rows = torch.cat(
            [A, torch.cat([W_pad[g, :r] for g, r in enumerate(self.outcome_sizes)])] if self.novelty else [A]
        )
        arange = torch.arange(S)
        states = torch.stack(torch.unravel_index(arange, tuple(self.state_sizes)), -1)  # (S, F)
        gather = torch.zeros(G * S + F * M, S, dtype=dtype)  # sums the logs of each joint state
        for g in range(G):
            gather[g * S + arange, arange] = 1.0
        for f in range(F):
            gather[G * S + f * M + states[:, f], arange] = 1.0
        marginal = torch.zeros(S, F * M, dtype=dtype)  # joint (S) -> factor marginals (F M)
        marginal[arange[:, None], states + torch.arange(F) * M] = 1.0
        missing = 0.0
        if self.independent:  # forward's window free energy counts -ln e^-16 per missing future observation
            missing = -float(log_stable(torch.zeros((), dtype=dtype))) * self.plans.shape[1] * G
        tables = {
            "evidence": torch.block_diag(_block_likelihood(A_pad), torch.eye(F * M, dtype=dtype)),
            "evidence_bias": torch.full((G * S + F * M,), LOG_EPSILON, dtype=dtype),
            "gather": gather,
            "marginal": marginal,
            "joint_index": states + torch.arange(F) * M,  # (S, F) into the marginals (F M)
            "log_habits": torch.log_softmax(self.log_habits, -1),
            "first_action": self.plans[:, 0, :],
            "first": self._tabulated_first,
        }
        if self._tabulated == "flat":
            # M_{pi,tau} of every plan and depth (tau = 0 the identity): outcome (and novelty) rows, the linear part
            # summed over the plan, the marginals of every prediction, and those of the depth-1 children
            joint = joint_controls(self.plans, self.num_controls)  # (P, L)
            composed = [torch.eye(S, dtype=dtype).expand(P, S, S)]
            for tau in range(joint.shape[1]):
                composed.append(T[joint[:, tau]] @ composed[-1])
            composed = torch.stack(composed, 1)  # (P, L + 1, S, S)
            ahead = composed[:, 1:]
            predicted = torch.matmul(rows, ahead)  # (P, L, O | 2 O, S)
            O = A.shape[0]
            parts = [predicted[:, :, :O].reshape(-1, S)]
            if self.novelty:
                parts.append(predicted[:, :, O:].reshape(-1, S))
            parts.append((h @ ahead).sum(1).reshape(-1, S))
            parts.append((marginal.T @ composed).reshape(-1, S))  # (P (L + 1) F M, S)
            parts.append((marginal.T @ T).reshape(-1, S))  # (N F M, S)
            tables["flat"] = torch.cat(parts).T  # (S, P L O [+ P L O] + P + P (L + 1) F M + N F M)
        else:
            predicted = torch.matmul(torch.cat([rows, h]), T)  # (N, K, S)
            stacked = torch.cat([T, predicted], dim=1)  # (N, S + K, S)
            tables["rollout"] = stacked.permute(2, 0, 1).reshape(S, -1)  # X @ rollout = (.., N, S + K)
            tables["predicted"] = predicted.permute(2, 0, 1).reshape(S, -1)  # the last depth: (.., N, K)
            tables["transitions"] = T.permute(0, 2, 1).reshape(N * S, S)  # Z (.., N S) @ it = sum_c T_c Z_c
            tables["children"] = (marginal.T @ T).permute(2, 0, 1).reshape(S, -1)  # (S, N F M)
        arrays = {name: np.ascontiguousarray(t.detach().numpy()) for name, t in tables.items()}
        arrays["precision"] = float(self.log_policy_precision.exp())
        arrays["action_precision"] = self.log_action_precision.exp().detach().clone()
        arrays["initial"] = np.ascontiguousarray(self.initial_state.detach().numpy())
        arrays["missing"] = missing
        arrays["num_controls"], arrays["num_outcomes"] = N, A.shape[0]
        arrays["num_plans"], arrays["plan_length"] = P, self.plans.shape[1]
        if self._tabulated == "flat" and self._flat_kernel and dtype == torch.float32:
            arrays["kernel"] = FlatStepKernel(arrays, self.novelty)
        if self._tabulated == "tree":
            arrays["select"] = [None if t is None else t.numpy() for t in self._tabulated_select]
            arrays["prefixes"] = [None if p is None else p.numpy() for p in self._tabulated_prefixes]
        return arrays

    def _tabulated_inputs(self, tables: dict, observation, prior) -> tuple | None:
        """The observation ``(B, G R)`` and prior ``(B, F M)`` as arrays on the tensors' memory, with the checked
        tensors (the full checks, with their messages, where the input is not a plain tensor of the model's dtype
        and shapes; the values are checked by the step, in one reduction, and by :meth:`_check_values` where that
        fails); None if either requires a gradient or is not on the CPU (the differentiable path)."""
        if not (type(observation) is torch.Tensor and observation.dtype == self._dtype and observation.ndim == 3):
            observation = self.check_observation(observation)
        batch = observation.shape[0]
        if batch == 0:
            self.check_observation(observation)  # raises, naming the empty batch
        if prior is not None and not (
            type(prior) is torch.Tensor and prior.dtype == self._dtype and prior.ndim == 3 and prior.shape[0] == batch
        ):
            prior = self.check_belief(prior, "prior", batch)
        if observation.shape[1:] != self._observation_shape or (
            prior is not None and prior.shape[1:] != self._belief_shape
        ):
            observation = self.check_observation(observation)
            prior = None if prior is None else self.check_belief(prior, "prior", batch)
        if observation.requires_grad or (prior is not None and prior.requires_grad):
            return None
        if not observation.is_cpu or (prior is not None and not prior.is_cpu):
            return None
        o = observation.numpy().reshape(batch, -1)
        q = np.broadcast_to(tables["initial"], (batch, *self._belief_shape)) if prior is None else prior.numpy()
        return o, q.reshape(batch, -1), observation, prior

    def _check_values(self, observation: torch.Tensor, prior) -> None:
        """The full checks of the inputs, with their messages (run where the one-reduction check failed)."""
        self.check_observation(observation)
        if prior is not None:
            self.check_belief(prior, "prior", observation.shape[0])

    def _tabulated_forward(
        self,
        tables: dict,
        observation: torch.Tensor,
        prior,
        plan_mask: torch.Tensor | None,
        action_mode: str,
        generator: torch.Generator | None,
    ) -> dict[str, torch.Tensor] | None:
        """The outputs of ``forward`` (see the module docstring); None where the differentiable path must run."""
        inputs = self._tabulated_inputs(tables, observation, prior)
        if inputs is None:
            return None
        o, q, observation, prior = inputs
        batch, (F, M) = o.shape[0], self._belief_shape
        kernel = tables.get("kernel")
        if kernel is not None and plan_mask is None and action_mode == "max_plan" and batch <= KERNEL_BATCH_LIMIT:
            result = kernel(o, q)
            if result is not None:
                return flat_kernel_outputs(tables, *result, self._belief_shape)
        stacked = np.concatenate([o, q], axis=1)
        if not (stacked.min() >= 0.0 and stacked.max() < math.inf):  # False for NaN
            self._check_values(observation, prior)
        if self._tabulated == "factors":
            return self._factor_forward(tables, stacked, plan_mask, action_mode, generator)
        if self.independent and self.num_factors > 1 and batch * self._tabulated_work > JOINT_WORK_LIMIT:
            return None
        logits = _product(
            np.log(_product(stacked, tables["evidence"]) + tables["evidence_bias"]), tables["gather"]
        )  # (B, S)
        top = logits.max(-1, keepdims=True)
        joint = np.exp(logits - top)
        total = joint.sum(-1, keepdims=True)
        joint /= total  # q(s)
        log_evidence = top + np.log(total)  # ln p(o) (B, 1)
        S = joint.shape[1]
        posterior = joint if F == 1 and M == S else _product(joint, tables["marginal"])  # (B, F M)
        X = joint if F == 1 else posterior[:, tables["joint_index"]].prod(-1)  # X_0 = q_1 ⊗ .. ⊗ q_F (B, S)
        N, O, P = tables["num_controls"], tables["num_outcomes"], tables["num_plans"]
        if self._tabulated == "flat":
            Y = _product(X, tables["flat"])
            count = P * tables["plan_length"] * O
            o = Y[:, :count]
            surprise = np.log(o + LOG_EPSILON)
            if self.novelty:
                surprise -= Y[:, count : 2 * count]
                count *= 2
            G = (o * surprise).reshape(batch, P, -1).sum(-1) + Y[:, count : count + P]  # (B, P)
            predictions = Y[:, count + P : Y.shape[1] - N * F * M].reshape(batch, P, -1)  # (B, P, (L + 1) F M)
            children = Y[:, Y.shape[1] - N * F * M :].reshape(batch, N, F * M)
        else:
            G, children, predictions = self._tabulated_tree(tables, X, N, O)
        logits = tables["log_habits"] - tables["precision"] * G
        if plan_mask is not None:
            mask = self._check_plan_mask(plan_mask, batch)
            logits = np.where(mask.numpy(), logits, -np.inf)
        q_pi = np.exp(logits - logits.max(-1, keepdims=True))
        q_pi /= q_pi.sum(-1, keepdims=True)
        if action_mode == "max_plan":
            best = q_pi.argmax(-1)
            action, control = torch.from_numpy(tables["first_action"][best]), tables["first"][best]
        else:
            action = select_action(
                torch.from_numpy(q_pi), self.plans, action_mode, generator, tables["action_precision"],
                self.first_controls,
            )  # fmt: skip
            control = (action.numpy() * self._tabulated_strides.numpy()).sum(-1)
        prior_next = children[np.arange(batch), control]  # (B, F M)
        if self._tabulated == "flat":  # the Bayesian model average: predictions weighted by the plans' probabilities
            average = np.matmul(q_pi[:, None, :], predictions).reshape(batch, -1, F, M)
        else:
            average = predictions(q_pi)
        return {
            "posterior": torch.from_numpy(posterior.reshape(batch, F, M)),
            "free_energy": torch.from_numpy(np.repeat(tables["missing"] - log_evidence, P, axis=1)),
            "expected_free_energy": torch.from_numpy(G),
            "plan_posterior": torch.from_numpy(q_pi),
            "average_states": torch.from_numpy(average.transpose(0, 2, 1, 3)),
            "action": action,
            "prior_next": torch.from_numpy(prior_next.reshape(batch, F, M)),
        }

    def _tabulated_tree(self, tables: dict, X: np.ndarray, N: int, O: int):
        """``G`` ``(B, P)``, the marginals of the depth-1 children ``(B, N, F M)`` and a function of the plan
        posterior giving the model average ``(B, L + 1, F, M)``, rolled out along the plans' prefix tree from
        ``X_0`` ``(B, S)``: one product per depth (the last one without the children's states)."""
        batch, S = X.shape
        root, G, levels = X, np.zeros((batch, 1), X.dtype), [X[:, None]]  # depth 0: W = 1
        depth = len(tables["select"])
        for tau, select in enumerate(tables["select"]):
            last = tau == depth - 1
            width, offset = levels[-1].shape[1], 0 if last else S
            table = tables["predicted"] if last else tables["rollout"]
            Y = _product(levels[-1].reshape(-1, S), table).reshape(batch, width * N, -1)  # child w N + c
            o = Y[..., offset : offset + O]
            surprise = np.log(o + LOG_EPSILON)
            if self.novelty:
                surprise -= Y[..., offset + O : offset + 2 * O]
            value = (o * surprise).sum(-1) + Y[..., -1]  # o^T ln o + h^T s [- o^T W s]
            G = (G[:, :, None] + value.reshape(batch, width, N)).reshape(batch, width * N)
            if select is not None:
                G = G[:, select]
            if not last:
                levels.append(Y[..., :S] if select is None else Y[:, select, :S])
        leaf = tables["prefixes"][-1]
        G = np.ascontiguousarray(G if leaf is None else G[:, leaf])
        children = _product(root, tables["children"]).reshape(batch, N, -1)  # T_c X_0 (B, N, F M)
        F, M = self._belief_shape

        def average(q_pi: np.ndarray) -> np.ndarray:
            states = [root]
            for X, prefix in zip(levels[1:], tables["prefixes"][:-1], strict=True):  # depths 1 .. L - 1
                states.append(_batched_product(q_pi[:, None, :], X if prefix is None else X[:, prefix])[:, 0])
            # depth L: sum_k r_k T_{c_k} X_{w_k} over the last depth's children k = w N + c = sum_c T_c Z_c
            weights = q_pi
            if leaf is not None:
                weights = np.zeros((batch, int(leaf.max()) + 1), q_pi.dtype)
                np.add.at(weights, (slice(None), leaf), q_pi)
            select, parents = tables["select"][-1], levels[-1]
            if select is not None:
                full = np.zeros((batch, parents.shape[1] * N), q_pi.dtype)
                full[:, select[: weights.shape[1]]] = weights
                weights = full
            Z = _batched_product(weights.reshape(batch, -1, N).transpose(0, 2, 1), parents)  # (B, N, S)
            states.append(_product(Z.reshape(batch, -1), tables["transitions"]))
            return _product(np.stack(states, 1).reshape(-1, S), tables["marginal"]).reshape(batch, -1, F, M)

        return G, children, average

    def _make_factor_tables(self) -> dict:
        """The tables of the factor-by-factor step (independent factors): per factor f, every distinct control
        sequence u and depth tau, ``M_{f,u,tau} = B_f[u_tau] .. B_f[u_1]`` ``(M, M)``; as columns of one
        ``(M, C)`` table per factor, the outcome (and novelty) rows ``A_g M`` of f's modalities, the linear part
        ``sum_tau h_f^T M`` with ``h_f = sum_{g: f(g) = f} (H[A_g] - A_g^T ln C_g)``, the predictions ``M`` and the
        transitions ``B_f[c]`` (the next prior)."""
        A, B = self.likelihood, self.transition  # (G, R, M), (F, N, M, M)
        F, N, M = B.shape[:3]
        G, R = A.shape[:2]
        dtype = A.dtype
        sequences = self.sequences  # (F, U, L)
        U, L = sequences.shape[1:]
        factor = torch.arange(F)[:, None]
        composed = [torch.eye(M, dtype=dtype).expand(F, U, M, M)]
        for tau in range(L):
            composed.append(B[factor, sequences[:, :, tau]] @ composed[-1])
        composed = torch.stack(composed, 2)  # (F, U, L + 1, M, M)
        ahead = composed[:, :, 1:]
        entropy = -(A * log_stable(A)).sum(1)  # (G, M)
        h = entropy - torch.einsum("gr,grm->gm", self.log_preference, A)  # (G, M)
        novelty = self.likelihood_novelty()
        if novelty is not None:
            W = torch.zeros_like(A)
            for g, w in enumerate(novelty):
                W[g, : w.shape[0], : w.shape[1]] = w
        tables = []
        for f in range(F):
            mine = [g for g in range(G) if int(self.modality_factor[g]) == f]
            outcomes = torch.zeros(U, L, self._tabulated_rows, M, dtype=dtype)
            outcomes[:, :, : len(mine) * R] = torch.matmul(A[mine].reshape(-1, M), ahead[f])
            parts = [outcomes.reshape(-1, M)]
            if novelty is not None:
                weights = torch.zeros_like(outcomes)
                weights[:, :, : len(mine) * R] = torch.matmul(W[mine].reshape(-1, M), ahead[f])
                parts.append(weights.reshape(-1, M))
            parts.append((h[mine].sum(0) @ ahead[f]).sum(1))  # (U, M)
            parts.append(composed[f].reshape(-1, M))  # (U (L + 1) M, M)
            parts.append(B[f].reshape(-1, M))  # (N M, M)
            tables.append(torch.cat(parts).T)
        evidence = torch.einsum("grm,gh->grhm", A, torch.eye(G, dtype=dtype)).reshape(G * R, G * M)
        gather = torch.zeros(G * M + F * M, F * M, dtype=dtype)  # sums each factor's logs
        for g in range(G):
            f = int(self.modality_factor[g])
            gather[g * M + torch.arange(M), f * M + torch.arange(M)] = 1.0
        gather[G * M :, :] = torch.eye(F * M, dtype=dtype)
        missing = -float(log_stable(torch.zeros((), dtype=dtype))) * L * G
        arrays = {
            "factor_flat": torch.stack(tables),  # (F, M, C)
            "evidence": torch.block_diag(evidence, torch.eye(F * M, dtype=dtype)),
            "evidence_bias": torch.full((G * M + F * M,), LOG_EPSILON, dtype=dtype),
            "gather": gather,
            "padding": torch.where(self.state_mask, 0.0, MASKED).to(dtype).reshape(-1),  # (F M) masked_softmax
            # (F P,): f U + the sequence of factor f that plan pi uses; and the same as the incidence (F U, P)
            "plan_sequence": (self.plan_index.T + torch.arange(F)[:, None] * U).reshape(-1),
            "incidence": self.factor_incidence,
            "incidence_t": self.factor_incidence.T,
            "log_habits": torch.log_softmax(self.log_habits, -1),
            "first_action": self.plans[:, 0, :],
        }
        arrays = {name: np.ascontiguousarray(t.detach().numpy()) for name, t in arrays.items()}
        arrays["precision"] = float(self.log_policy_precision.exp())
        arrays["action_precision"] = self.log_action_precision.exp().detach().clone()
        arrays["initial"] = np.ascontiguousarray(self.initial_state.detach().numpy())
        arrays["missing"] = missing
        arrays["sequences"], arrays["steps"] = U, L
        arrays["num_plans"] = self.num_plans
        return arrays

    def _factor_forward(
        self,
        tables: dict,
        stacked: np.ndarray,
        plan_mask: torch.Tensor | None,
        action_mode: str,
        generator: torch.Generator | None,
    ) -> dict[str, torch.Tensor]:
        """The factor-by-factor step (independent factors) from the stacked observation and prior ``(B, G R + F
        M)``: each factor's posterior, every factor's sequences in one product per factor, ``G(pi)`` summed over
        the factors by one product with the factor incidence."""
        batch, (F, M) = stacked.shape[0], self._belief_shape
        U, L, rows = tables["sequences"], tables["steps"], self._tabulated_rows
        logs = np.log(_product(stacked, tables["evidence"]) + tables["evidence_bias"])
        logits = (_product(logs, tables["gather"]) + tables["padding"]).reshape(batch, F, M)
        top = logits.max(-1, keepdims=True)
        posterior = np.exp(logits - top)
        total = posterior.sum(-1, keepdims=True)
        posterior /= total  # q_f (B, F, M)
        log_evidence = (top + np.log(total)).sum(1)  # (B, 1)
        Y = _batched_product(posterior.transpose(1, 0, 2), tables["factor_flat"])  # (F, B, C)
        count = U * L * rows
        o = Y[..., :count]
        surprise = np.log(o + LOG_EPSILON)
        if self.novelty:
            surprise -= Y[..., count : 2 * count]
            count *= 2
        G_sequence = (o * surprise).reshape(F, batch, U, -1).sum(-1) + Y[..., count : count + U]  # (F, B, U)
        G_sequence = np.ascontiguousarray(G_sequence.transpose(1, 0, 2)).reshape(batch, F * U)
        by_index = U > INDEX_SEQUENCE_LIMIT  # gather per plan, else products with the incidence
        if by_index:  # G(pi) = sum_f G_f(u_f(pi))
            G = G_sequence[:, tables["plan_sequence"]].reshape(batch, F, -1).sum(1)
        else:
            G = _product(G_sequence, tables["incidence"])
        logits = tables["log_habits"] - tables["precision"] * G
        if plan_mask is not None:
            logits = np.where(self._check_plan_mask(plan_mask, batch).numpy(), logits, -np.inf)
        q_pi = np.exp(logits - logits.max(-1, keepdims=True))
        q_pi /= q_pi.sum(-1, keepdims=True)
        if action_mode == "max_plan":
            action = torch.from_numpy(tables["first_action"][q_pi.argmax(-1)])
        else:
            action = select_action(
                torch.from_numpy(q_pi), self.plans, action_mode, generator, tables["action_precision"],
                self.first_controls,
            )  # fmt: skip
        start = count + U
        predictions = Y[..., start : start + U * (L + 1) * M].reshape(F, batch, U, -1)  # (F, B, U, (L + 1) M)
        children = Y[..., start + U * (L + 1) * M :].reshape(F, batch, -1, M)  # (F, B, N, M)
        prior_next = children[np.arange(F)[None, :], np.arange(batch)[:, None], action.numpy()]  # (B, F, M)
        if by_index:  # q_f(u) = sum_{pi: u_f(pi) = u} q(pi)
            index = (tables["plan_sequence"][None, :] + (np.arange(batch) * (F * U))[:, None]).ravel()
            sequence = np.bincount(index, np.tile(q_pi, (1, F)).ravel(), minlength=batch * F * U).astype(q_pi.dtype)
        else:
            sequence = _product(q_pi, tables["incidence_t"])
        sequence = sequence.reshape(batch, F, U).transpose(1, 0, 2)  # (F, B, U)
        average = _batched_product(sequence.reshape(F * batch, 1, U), predictions.reshape(F * batch, U, -1))
        return {
            "posterior": torch.from_numpy(posterior),
            "free_energy": torch.from_numpy(np.repeat(tables["missing"] - log_evidence, tables["num_plans"], axis=1)),
            "expected_free_energy": torch.from_numpy(G),
            "plan_posterior": torch.from_numpy(q_pi),
            "average_states": torch.from_numpy(average.reshape(F, batch, L + 1, M).transpose(1, 0, 2, 3)),
            "action": action,
            "prior_next": torch.from_numpy(prior_next),
        }
