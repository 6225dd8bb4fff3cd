"""The lean step of :class:`~aiflow.discrete.model.CategoricalModel`
(:meth:`~aiflow.discrete.model.CategoricalModel.lean_step`): the same step as ``forward`` without input checks,
exported and compiled by inductor (:mod:`aiflow.discrete.ahead`).

Three paths, chosen when the model is built: the independent-factor rollout over per-factor marginals
(``_lean_forward``), the dense rollout over the joint state along the plans' prefix tree (``_lean_dense``, models
with one factor or with transitions that depend on their own factor only, while the joint is small), and the
composed step (``_lean_composed``), which tabulates the distinct composed transitions and outcome rows of the
prefixes ahead so that a step is one product with the root belief.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .maths import log_stable, masked_softmax
from .planning import (
    joint_controls,
    joint_prefix_tree,
    plan_posterior,
)

#: the largest stacked table ``(S, N, S + K)`` (entries) of the dense rollout of
#: :meth:`~aiflow.discrete.model.CategoricalModel.lean_step`
DENSE_TABLE_LIMIT = 2**20

#: the dense rollout expands every prefix by every joint control; it is used while these children number at most
#: this many times the distinct prefixes
DENSE_EXPANSION_LIMIT = 4

#: matrix products of the dense lean step with an inner size and an output up to these are written as a broadcast
#: product and sum, which inductor fuses with their neighbours (at batch 1 a library call costs more than the product)
SMALL_PRODUCT = (32, 2**14)


def _product(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a @ b`` for ``(n, k) @ (k, m)``; a fused multiply-and-sum when ``k`` and ``n m`` are small."""
    if a.shape[-1] > SMALL_PRODUCT[0] or a.shape[0] * b.shape[-1] > SMALL_PRODUCT[1]:
        return a @ b
    return (a.unsqueeze(-1) * b.unsqueeze(0)).sum(1)


#: a probability below this is treated as 0 when the composed lean step groups equal transitions and outcome rows: an
#: outcome ``o < 1e-20`` adds ``|o ln(o + e^-16)| < 2e-19`` to a plan's expected free energy, and beliefs or rows
#: equal but for such entries give terms equal to within as little, far below float32 resolution (structural zeros
#: are stored as logits of 1e-30)
NEGLIGIBLE = 1e-20


def _block_likelihood(A: torch.Tensor) -> torch.Tensor:
    """The block-diagonal likelihood ``(G R, G S)`` of the joint-state tables ``A`` ``(G, R, S)``: ``A_g`` in block
    ``(g, g)``, so one product with the stacked observations ``(B, G R)`` gives every ``A_g^T o_g`` ``(B, G S)``."""
    G, R, S = A.shape
    return torch.einsum("grs,gh->grhs", A, torch.eye(G, dtype=A.dtype, device=A.device)).reshape(G * R, G * S)


_SUBNORMAL, _ONE = 5e-324, 1.0  # a subnormal double, 0 once multiplied where the CPU flushes subnormals


class LeanSteps:
    """The lean steps of :class:`~aiflow.discrete.model.CategoricalModel` (a mixin: it reads the model's
    parameters and buffers; see the module docstring)."""

    def _setup_dense(self) -> None:
        """Decide whether :meth:`lean_step` rolls the plans out densely over the joint state (``_lean_dense``) and
        store its prefix tree (:func:`~aiflow.discrete.planning.joint_prefix_tree`) as buffers (not persistent:
        derived from the plans, so state dicts stay as they were)."""
        self._dense = self._composed = False
        self._dense_select: list[str | None] = []
        own = all(d == [f] for f, d in enumerate(self.transition_dependencies))
        if not own or (self.independent and self.num_factors > 1):
            return  # coupled transitions; independent factors are cheaper factor by factor
        S, N = math.prod(self.state_sizes), math.prod(self.num_controls)
        K = sum(self.outcome_sizes) * (2 if self.novelty else 1) + 1
        if S > self.joint_limit or S * N * (S + K) > DENSE_TABLE_LIMIT:
            return
        select, leaf = joint_prefix_tree(self.plans, self.num_controls)
        widths = [1] + [int(s.shape[0]) for s in select]
        if sum(w * N for w in widths[:-1]) > DENSE_EXPANSION_LIMIT * sum(widths[1:]):
            return
        self._dense = True
        for tau, (level, width) in enumerate(zip(select, widths[:-1], strict=True), start=1):
            if level.shape[0] == width * N:  # increasing and complete: every child is a prefix, in order
                self._dense_select.append(None)
            else:
                self.register_buffer(f"_dense_select_{tau}", level, persistent=False)
                self._dense_select.append(f"_dense_select_{tau}")
        self.register_buffer("_dense_leaf", leaf, persistent=False)
        # (S, G S + F M): picks, for joint state s, ln(A_g^T o_g)(s) of every modality and ln prior_f(s_f)
        states = torch.stack(torch.unravel_index(torch.arange(S), tuple(self.state_sizes)), -1)  # (S, F)
        M, G = self.state_mask.shape[1], self.num_modalities
        gather = torch.zeros(S, G * S + self.num_factors * M, dtype=self._dtype)
        for g in range(G):
            gather[torch.arange(S), g * S + torch.arange(S)] = 1.0
        for f in range(self.num_factors):
            gather[torch.arange(S), G * S + f * M + states[:, f]] = 1.0
        self.register_buffer("_dense_gather", gather, persistent=False)
        first = joint_controls(self.plans, self.num_controls)[:, 0]  # (P,) each plan's first joint control
        self.register_buffer("_dense_first", first, persistent=False)
        length = self.plans.shape[1]
        reversal = torch.arange(N**length).reshape([N] * length).permute(*reversed(range(length))).reshape(-1)
        # the enumerated plans in lexicographic order: the leaves are the plans with their controls' order reversed
        self._dense_reversed = all(name is None for name in self._dense_select) and torch.equal(leaf, reversal)
        if not self.novelty:
            self._composed_tree = (select, leaf)
            self._composed = self._setup_composed(gate=True)

    def _table_logits(self) -> torch.Tensor:
        """The parameters the tables of :meth:`_setup_composed` are computed from (the logits of ``A`` and ``B``,
        ``ln C``, the logits of ``E``), flattened into one vector."""
        if self.independent:
            sources = (self.likelihood_logits, self.transition_logits)
        else:
            sources = (*self.likelihood_logits_list, *self.transition_logits_list)
        return torch.cat([p.reshape(-1) for p in (*sources, self.log_preference, self.log_habits)])

    @torch.no_grad()
    def _setup_composed(self, gate: bool = False) -> bool:
        """Group the plans' predictions by what they equal and tabulate them, for :meth:`_lean_composed`; returns
        whether to use it.

        Every prefix w of the plans (depth tau, controls ``c_1 .. c_tau``) predicts ``s_w = M_w X_0`` from the
        product of posterior marginals ``X_0``, with the composed transition ``M_w = T_{c_tau} .. T_{c_1}``
        ``(S, S)``, and outcomes ``o_w = A M_w X_0`` (``A`` ``(O, S)``, all modalities). The expected free energy of
        a plan is ``G(pi) = sum_{w in pi} [sum_k o_wk ln o_wk + h^T M_w X_0]`` (``_lean_dense``, with
        ``h = sum_g H[A_g] - A^T ln C``): so prefixes with equal ``M_w`` share everything (e.g. absorbing states,
        or moves that forget where they came from), and outcome rows ``(A M_w)_k`` equal over prefixes and outcomes
        share ``o ln o``; rows whose entries are all below :data:`NEGLIGIBLE` add nothing. With the ``U`` distinct
        rows ``Z`` ``(U, S)``, the count ``Count[pi, u]`` of the (prefix, outcome) pairs of plan pi whose row is
        ``Z_u``, and the linear part ``H[pi] = sum_{w in pi} h^T M_w`` ``(P, S)``,
        ``G = Count (Z X_0 ∘ ln Z X_0) + H X_0`` exactly (to float32 rounding): one log per distinct row and agent
        instead of one per prefix, outcome and agent.

        The tables (``Z``, ``H``, the transitions ``T`` ``(N S, S)`` of the first controls stacked below them, the
        block-diagonal likelihood of state inference and ``ln E``) do not depend on the agents and are computed
        here, in float64, and stored as buffers (not persistent) with a copy of the parameters they come from;
        which rows and transitions are equal depends on the values of ``A`` and ``B``, so the lean step compares
        the parameters with that copy and calls this again when they differ (:meth:`_lean_checked`). Returns
        False (nothing stored) when the plans' tables would exceed :data:`DENSE_TABLE_LIMIT` entries or, with
        ``gate``, when the per-agent work is not under half of the tree's (:meth:`_lean_dense`).
        """
        select, leaf = self._composed_tree
        T = self._joint_transition().double()
        N, S = T.shape[:2]
        device = T.device
        widths = [1] + [int(level.shape[0]) for level in select]
        if gate and sum(widths[1:]) * S * S > DENSE_TABLE_LIMIT:
            return False
        M = torch.eye(S, dtype=T.dtype, device=device).unsqueeze(0)
        states, parents = [], []
        for tau, level in enumerate(select):
            level = level.to(device)
            parent = level % widths[tau]
            M = T[level // widths[tau]] @ M[parent]  # (W_tau, S, S) every prefix's M_w
            states.append(M)
            parents.append(parent)
        offsets = [sum(widths[1 : tau + 1]) for tau in range(len(select))]
        composed = torch.cat(states)  # (W, S, S) over all depths
        count = composed.shape[0]
        cleaned = composed.masked_fill(composed < NEGLIGIBLE, 0.0).reshape(count, -1)
        _, same_state = torch.unique(cleaned, dim=0, return_inverse=True)  # (W,) the distinct M of each prefix
        D, P = int(same_state.max()) + 1, self.num_plans
        if P * D > DENSE_TABLE_LIMIT:  # the plans' incidence table would be too large
            return False
        position = torch.arange(count, device=device)
        first = torch.full((D,), count, device=device).scatter_reduce(0, same_state, position, "amin")  # (D,)
        M = composed[first]  # (D, S, S)
        A_pad, entropy, _ = self._joint_tables()  # (G, R, S) padded
        A = torch.cat([A_pad[g, :r] for g, r in enumerate(self.outcome_sizes)]).double()  # (O, S)
        O = A.shape[0]
        rows = (A @ M).reshape(D * O, S)  # (D O, S): row (d, k) = (A M_d)_k
        live = torch.nonzero(rows.amax(-1) >= NEGLIGIBLE).flatten()
        _, same_row = torch.unique(rows[live].masked_fill(rows[live] < NEGLIGIBLE, 0.0), dim=0, return_inverse=True)
        U = int(same_row.max()) + 1
        if P * U > DENSE_TABLE_LIMIT:
            return False
        first_row = torch.full((U,), D * O, device=device).scatter_reduce(0, same_row, live, "amin")  # (U,)
        row_count = torch.zeros(D, U, dtype=T.dtype, device=device)  # rows of A M_d equal to Z_u
        row_count.index_put_((live // O, same_row), torch.ones_like(live, dtype=T.dtype), accumulate=True)
        # each plan's prefix at every depth, from its leaf upwards, and its distinct transition
        prefix = [leaf.to(device)]
        for tau in range(len(select) - 1, 0, -1):
            prefix.insert(0, parents[tau][prefix[0]])
        plan_state = torch.stack([same_state[offsets[tau] + p] for tau, p in enumerate(prefix)], 1)  # (P, L)
        incidence = torch.zeros(self.num_plans, D, dtype=T.dtype, device=device)  # prefixes of plan pi with M_d
        incidence.scatter_add_(1, plan_state, torch.ones_like(plan_state, dtype=T.dtype))
        if gate:
            K, tree = O + 1, 0
            for tau in range(len(select)):
                tree += N * widths[tau] * ((K + (S if tau < len(select) - 1 else 0)) * S + 4 * O)
            if (U + P + N * S) * S + P * U + 4 * U > tree / 2:
                return False
        log_c = torch.cat([self.log_preference[g, :r] for g, r in enumerate(self.outcome_sizes)]).double()
        h = entropy.double() - log_c @ A  # (S,)
        table = torch.cat([rows[first_row], incidence @ (h @ M), T.reshape(N * S, S)])  # (U + P + N S, S)
        dtype = self._dtype
        self.register_buffer("_composed_table", table.to(dtype), persistent=False)
        self.register_buffer("_composed_count", (incidence @ row_count).to(dtype), persistent=False)  # (P, U)
        self.register_buffer("_composed_block", _block_likelihood(A_pad), persistent=False)
        log_habits = torch.log_softmax(self.log_habits, -1).unsqueeze(-1)  # (P, 1)
        self.register_buffer("_composed_log_habits", log_habits, persistent=False)
        self.register_buffer("_composed_tables", self._table_logits().detach().clone(), persistent=False)
        return True

    def _lean_checked(self, step, observation: torch.Tensor, prior: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``step(observation, prior)`` (:meth:`_lean_forward`, compiled or not) without its last output, the flag
        of the composed step saying that the parameters (``A``, ``B``, ``C``, ``E``) changed since
        :meth:`_setup_composed` tabulated them: then the tables are made again (or, if the grouping no longer
        pays, the dense rollout is used from then on) and the step run again."""
        *out, stale = step(observation, prior)
        if stale is not None and bool(stale):
            self._composed = self._setup_composed(gate=True)  # the tree again if grouping no longer pays
            *out, _ = step(observation, prior)
        return tuple(out)

    def _joint_tables(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Every modality over the joint state ``s = (s_1, .., s_F)`` (C order): ``A`` ``(G, R, S)`` (padded
        outcomes are 0), column entropies summed over modalities ``(S,)``, and novelty weights ``(G, R, S)``."""
        F = self.num_factors
        tables, weights = [], []
        novelty = self.likelihood_novelty()
        for g, deps in enumerate(self.likelihood_dependencies):
            order = sorted(range(len(deps)), key=lambda j: deps[j])
            shape = [self.state_sizes[f] if f in deps else 1 for f in range(F)]

            tables.append(self._to_joint(self.factor_likelihood(g), order, shape))
            if novelty is not None:
                weights.append(self._to_joint(novelty[g], order, shape))
        A = torch.stack(tables)
        entropy = -(A * log_stable(A)).sum(dim=(0, 1))
        W = torch.stack(weights) if weights else torch.zeros_like(A)
        return A, entropy, W

    def _to_joint(self, table: torch.Tensor, order: list[int], shape: list[int]) -> torch.Tensor:
        r = table.shape[0]
        table = table.permute(0, *[1 + j for j in order]).reshape(r, *shape).expand(r, *self.state_sizes)
        return nn.functional.pad(table.reshape(r, -1), (0, 0, 0, self.outcome_mask.shape[1] - r))

    def _lean_posterior(
        self, observation: torch.Tensor, prior: torch.Tensor
    ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """The posterior ``(B, F, M)`` of :meth:`forward` and its unpadded factor marginals: independent factors
        ``q_f = softmax(ln prior_f + sum_{g: f(g) = f} ln(A_g^T o_g))``, dependency lists the marginals of the
        enumerated joint ``q(s) ∝ prod_f prior_f(s_f) prod_g A_g(o_g | s_deps(g))``."""
        if self.independent:
            posterior = masked_softmax(
                log_stable(prior) + self.state_log_likelihood(observation), self.state_mask, dim=-1
            )
            return posterior, self._factor_marginals(posterior)
        batch, F = observation.shape[0], self.num_factors
        A = self._joint_tables()[0]  # (G, R, S)
        log_prior = 0.0
        for f, m in enumerate(self.state_sizes):
            view = [batch] + [m if i == f else 1 for i in range(F)]
            log_prior = log_prior + log_stable(prior[:, f, :m]).reshape(view)
        log_prior = log_prior.expand(batch, *self.state_sizes).reshape(batch, -1)
        log_joint = log_prior + log_stable(torch.einsum("bgr,grs->bgs", observation, A)).sum(1)
        joint = torch.softmax(log_joint, dim=-1).reshape(batch, *self.state_sizes)
        marginals = [joint.sum(dim=[1 + i for i in range(F) if i != f]) for f in range(F)]
        return self._pad_marginals(marginals), marginals

    def _lean_joint(self, observation: torch.Tensor, prior: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The step of :meth:`forward` over the joint state space (dependency lists, self-dependent transitions):
        the posterior as in ``_joint_posterior``, plans rolled out from the product of its marginals through
        ``B_1[u_1] ⊗ .. ⊗ B_F[u_F]``, and G from all modalities at once; a few large operations."""
        batch, F = observation.shape[0], self.num_factors
        A, entropy, W = self._joint_tables()  # (G, R, S), (S,), (G, R, S)
        posterior, marginals = self._lean_posterior(observation, prior)
        # Along a plan the predicted state stays the product of its factor marginals (the transitions act factor by
        # factor), so each factor's marginal is rolled out alone, plan-major (P, B, m_f): one batched product per
        # factor and step, and only the outcome prediction forms the joint (P, B, S).
        log_c = self.log_preference  # (G, R)
        plans = self.plans.shape[0]
        rolled = [m.unsqueeze(0).expand(plans, batch, m.shape[-1]) for m in marginals]
        total = 0.0
        for tau in range(self.plans.shape[1]):
            for f in range(F):
                matrices = self.factor_transition(f)[self.plans[:, tau, f]]  # (P, m', m)
                rolled[f] = torch.bmm(rolled[f], matrices.transpose(1, 2))
            flat = rolled[0]
            for f in range(1, F):
                flat = (flat.unsqueeze(-1) * rolled[f].unsqueeze(-2)).reshape(plans, batch, -1)
            o = (flat.reshape(plans * batch, -1) @ A.reshape(-1, A.shape[-1]).T).reshape(plans, batch, *A.shape[:2])
            risk = (o * (log_stable(o) - log_c)).sum(dim=(-2, -1))
            value = risk + flat @ entropy
            if self.novelty:
                predicted = (flat.reshape(plans * batch, -1) @ W.reshape(-1, W.shape[-1]).T).reshape(o.shape)
                value = value - (o * predicted).sum(dim=(-2, -1))
            total = total + value.T  # (B, P)
        q_pi = plan_posterior(
            total, torch.zeros_like(total), torch.log_softmax(self.log_habits, -1), self.log_policy_precision.exp()
        )
        action = self.plans[q_pi.argmax(dim=-1), 0, :]
        return action, self._predict_next(posterior, action), posterior, q_pi

    def _joint_transition(self) -> torch.Tensor:
        """``T[c] = B_1[c_1] ⊗ .. ⊗ B_F[c_F]`` ``(N, S, S)`` over the joint controls ``c`` and states (C order;
        self-dependent transitions)."""
        T = self.factor_transition(0)
        for f in range(1, self.num_factors):
            b = self.factor_transition(f)
            n, m = b.shape[:2]
            T = (T[:, None, :, None, :, None] * b[None, :, None, :, None, :]).reshape(
                T.shape[0] * n, T.shape[1] * m, T.shape[2] * m
            )
        return T

    def _dense_table(self, A: torch.Tensor, entropy: torch.Tensor, W: torch.Tensor) -> torch.Tensor:
        """The stacked table of the dense rollout, ``(N S + K N, S)`` (column: the parent state ``j``), from the joint
        tables ``A``, ``entropy``, ``W`` of ``_joint_tables``.

        Rows ``(s', c)``: ``T[c, s', j]`` (the child state under joint control c); then rows ``(k, c)`` of
        ``(R T[c])[k, j]`` for the K rows of ``R = [A; W; h^T]``: the outcomes of all modalities (``A`` ``(O, S)``,
        ``O = sum_g r_g``), with novelty its weights ``W`` ``(O, S)``, and ``h = sum_g H[A_g] - A^T ln C``, the part
        of the expected free energy linear in the state.
        """
        T = self._joint_transition()  # (N, S, S)
        N, S = T.shape[:2]
        A = torch.cat([A[g, :r] for g, r in enumerate(self.outcome_sizes)])  # (O, S)
        log_c = torch.cat([self.log_preference[g, :r] for g, r in enumerate(self.outcome_sizes)])  # (O,)
        rows = [A]
        if self.novelty:
            rows.append(torch.cat([W[g, :r] for g, r in enumerate(self.outcome_sizes)]))
        rows.append((entropy - log_c @ A).unsqueeze(0))
        predicted = torch.matmul(torch.cat(rows), T)  # (N, K, S)
        return torch.cat([T.transpose(0, 1).reshape(S * N, S), predicted.transpose(0, 1).reshape(-1, S)])

    def _lean_dense(self, observation: torch.Tensor, prior: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The step of :meth:`forward` rolled out densely over the joint state (one factor, or dependency lists with
        self-dependent transitions, and a small joint): one matrix product per plan depth for all prefixes.

        Agents are the last (fastest) axis throughout. The posterior over the joint state is
        ``q(s) = softmax_s(sum_f ln prior_f(s_f) + sum_g ln(A_g^T o_g)(s))`` (all modalities in one product with a
        block-diagonal ``A^T``), its marginals ``q_f`` are the posterior, and the rollout starts from their product
        ``X_0 = q_1 ⊗ .. ⊗ q_F`` ``(S, B)``. Depth tau expands each of the ``W`` prefixes of depth tau - 1 by every
        joint control c at once, ``[s_tau ; o_tau ; W s_tau ; h^T s_tau] = [T_c ; A T_c ; W T_c ; h^T T_c] X_{tau-1}``,
        one ``(N (S + K), S) @ (S, W B)`` product (``_dense_table``; the last depth skips the state rows), and each
        child's expected free energy is
        ``G_tau = o_tau^T ln o_tau + h^T s_tau [- o_tau^T W s_tau] = sum_g (o_g^T [ln o_g - ln C_g] + H[A_g]^T s_tau)``
        (risk and ambiguity of :func:`~aiflow.discrete.expected_free_energy.expected_free_energy`, and novelty),
        accumulated down the tree, ``G(child) = G(parent) + G_tau(child)``. The children that begin some plan are
        kept (:func:`~aiflow.discrete.planning.joint_prefix_tree`; all of them for the enumerated plans) and the
        whole plans give ``G(pi)``. ``q(pi) = softmax(ln E - gamma G(pi))``: the free energy of the current
        posterior is the same for every plan (the transitions keep ``1^T s_tau = 1``), so it is left out. The next
        prior ``B_a q`` is the marginals of the depth-1 child ``T_a X_0`` of the chosen control.
        """
        batch = observation.shape[0]
        A, entropy, W = self._joint_tables()  # (G, R, S) padded, (S,), (G, R, S)
        S = A.shape[2]
        posterior, _, X = self._dense_posterior(observation, prior, _block_likelihood(A))

        N, O = math.prod(self.num_controls), sum(self.outcome_sizes)
        table = self._dense_table(A, entropy, W)
        K = table.shape[0] // N - S
        G = X.new_zeros(1, batch)  # (W, B)
        depth = len(self._dense_select)
        for tau, name in enumerate(self._dense_select):
            last = tau == depth - 1 and depth > 1
            width = G.shape[0]
            Y = _product(table[S * N :] if last else table, X)  # ([N S +] K N, W B)
            out = Y[Y.shape[0] - K * N :].reshape(K, N * width, batch)
            o = out[:O]
            value = (o * log_stable(o)).sum(0) + out[-1]
            if self.novelty:
                value = value - (o * out[O : 2 * O]).sum(0)
            G = (G.unsqueeze(0) + value.reshape(N, width, batch)).reshape(N * width, batch)
            if not last:
                X = Y[: S * N].reshape(S, N * width, batch)
                if tau == 0:
                    children = X  # (S, N, B): T_c X_0 for every joint control c
            if name is not None:
                select = getattr(self, name)
                G = G[select]
                if not last:
                    X = X[:, select]
            X = X.reshape(S, -1)
        log_habits = torch.log_softmax(self.log_habits, -1)
        if self._dense_reversed:  # the posterior over the leaves (agents last), then the plans' order
            reverse = [*reversed(range(depth))]
            log_habits = log_habits.reshape([N] * depth).permute(*reverse).reshape(-1, 1)
            q_pi = torch.softmax(log_habits - self.log_policy_precision.exp() * G, dim=0)  # plan_posterior, F = 0
            q_pi = q_pi.reshape([N] * depth + [batch]).permute(depth, *reverse).reshape(batch, -1)  # (B, P)
        else:
            G = G.T[:, self._dense_leaf]  # (B, P)
            q_pi = plan_posterior(G, torch.zeros_like(G), log_habits, self.log_policy_precision.exp())
        best = q_pi.argmax(dim=-1)
        control = self._dense_first[best]
        child = children.gather(1, control.reshape(1, 1, batch).expand(S, 1, batch)).reshape(S, batch)
        prior_next = self._pad_marginals([q.T for q in self._joint_marginals(child)])
        return self.plans[best, 0, :], prior_next, posterior, q_pi

    def _dense_posterior(
        self, observation: torch.Tensor, prior: torch.Tensor, block: torch.Tensor
    ) -> tuple[torch.Tensor, list[torch.Tensor], torch.Tensor]:
        """The posterior of the dense lean steps: ``(B, F, M)``, its marginals ``q_f`` ``(m_f, B)`` and their product
        ``X_0 = q_1 ⊗ .. ⊗ q_F`` ``(S, B)`` (see :meth:`_lean_dense`), from the block-diagonal likelihood ``block``
        ``(G R, G S)`` (``A_g`` ``(R, S)`` over the joint state on the diagonal)."""
        batch = observation.shape[0]
        evidence = _product(observation.reshape(batch, -1), block)  # (B, G S): A_g^T o_g of every modality
        logs = torch.cat([log_stable(evidence), log_stable(prior.reshape(batch, -1))], dim=-1)
        # ln q(s) + const = sum_g ln(A_g^T o_g)(s) + sum_f ln prior_f(s_f): one product with a 0/1 matrix, agents last
        joint = torch.softmax(_product(self._dense_gather, logs.T), dim=0)  # (S, B)
        marginals = self._joint_marginals(joint)  # (m_f, B)
        posterior = self._pad_marginals([q.T for q in marginals])  # (B, F, M)
        X = marginals[0]
        for q in marginals[1:]:
            X = (X.unsqueeze(1) * q.unsqueeze(0)).reshape(-1, batch)  # (S, B)
        return posterior, marginals, X

    def _lean_composed(self, observation: torch.Tensor, prior: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The step of :meth:`_lean_dense` with the plans' predictions grouped by what they equal and tabulated
        (:meth:`_setup_composed`): all plans from one product with the root belief ``X_0`` ``(S, B)``.

        The posterior as in :meth:`_lean_dense` (:meth:`_dense_posterior`); then ``[y; g; x'] = [Z; H; T] X_0``
        (``U`` distinct outcome rows, the ``P`` plans' part of the expected free energy linear in ``X_0``, the ``N``
        depth-1 children), ``G = Count (y ∘ ln y) + g`` ``(P, B)``, ``q(pi) = softmax(ln E - gamma G)`` and the next
        prior, the marginals of the child ``x'`` of the chosen first control. Returns, after the four outputs of
        :meth:`lean_step`, whether the parameters changed since the tables were computed (:meth:`_lean_checked`).
        """
        batch = observation.shape[0]
        posterior, _, X = self._dense_posterior(observation, prior, self._composed_block)
        U, S = self._composed_count.shape[1], X.shape[0]
        P = self._composed_count.shape[0]
        Y = _product(self._composed_table, X)  # (U + P + N S, B)
        y = Y[:U]
        G = _product(self._composed_count, y * log_stable(y)) + Y[U : U + P]  # (P, B)
        logits = self._composed_log_habits - self.log_policy_precision.exp() * G  # (P, B)
        q_pi = torch.softmax(logits.T, dim=-1)  # (B, P), contiguous (cheaper than a softmax over P and a copy)
        best = q_pi.argmax(dim=-1)
        control = self._dense_first[best]
        children = Y[U + P :].reshape(-1, S, batch)  # (N, S, B)
        child = children.gather(0, control.reshape(1, 1, batch).expand(1, S, batch)).reshape(S, batch)
        prior_next = self._pad_marginals([q.T for q in self._joint_marginals(child)])
        stale = (self._table_logits() != self._composed_tables).any()  # the tables no longer hold
        return self.plans[best, 0, :], prior_next, posterior, q_pi, stale

    def _joint_marginals(self, joint: torch.Tensor) -> list[torch.Tensor]:
        """Factor marginals ``(m_f, B)`` of joint beliefs ``(S, B)`` (C order over the factors)."""
        if self.num_factors == 1:
            return [joint]
        joint = joint.reshape(*self.state_sizes, joint.shape[-1])
        return [joint.sum(dim=[i for i in range(self.num_factors) if i != f]) for f in range(self.num_factors)]

    def _lean_forward(self, observation: torch.Tensor, prior: torch.Tensor) -> tuple[torch.Tensor, ...]:
        if self._composed and not torch.is_grad_enabled():  # its tables are constants: no gradient to the parameters
            return self._lean_composed(observation, prior)
        if self._dense:
            return *self._lean_dense(observation, prior), None
        joint_ok = all(d == [f] for f, d in enumerate(self.transition_dependencies))
        if not self.independent and joint_ok and math.prod(self.state_sizes) <= self.joint_limit:
            return *self._lean_joint(observation, prior), None
        out = self.evaluate_plans(observation, prior)
        q_pi = plan_posterior(
            out["expected_free_energy"],
            out["free_energy"],
            torch.log_softmax(self.log_habits, -1),
            self.log_policy_precision.exp(),
        )
        action = self.plans[q_pi.argmax(dim=-1), 0, :]
        return action, self._predict_next(out["posterior"], action), out["posterior"], q_pi, None

    def lean_step(self, compile: bool = True, ahead_of_time: bool = False, cache_dir: str | None = None):
        """A fast perception-action step ``(observation, prior) -> (action, prior_next, posterior, plan_posterior)``.

        The same numbers as :meth:`~aiflow.discrete.model.CategoricalModel.forward` with ``action_mode="max_plan"`` and
        no plan mask, without input checks or the TensorDict, and (``compile=True``) exported as a pure function of the
        inputs and the model's tensors and fused by inductor (C++ wrapper) into a few kernels
        (:class:`aiflow.discrete.ahead.CompiledStep`): what one agent's step costs is then the work, not the count of
        small tensor operations. One factor, or dependency lists whose transitions depend on their own factor only, over
        a small joint state roll the plans out densely (all prefixes of one depth in one matrix product,
        ``_lean_dense``), or, where the plans' predictions repeat (absorbing states, moves that forget where they came
        from), from one product with tables of the distinct predictions computed ahead (``_setup_composed``,
        ``_lean_composed``; the step compares the parameters with the ones the tables came from and recomputes them when
        they changed; with gradients enabled the dense rollout runs instead, differentiable in the parameters); with
        independent factors it leaves out the free energy of the window, the same for every plan. Shapes as in
        :meth:`~aiflow.discrete.model.CategoricalModel.forward` (observation ``(B, G, R)``, prior ``(B, F, M)``, both
        already valid). The first call per batch size exports and compiles (seconds); a call runs without gradient.

        Beliefs carried from step to step keep probabilities near ``e^-64`` whose products (e.g. of two factor
        marginals) are subnormal floats, which the CPU computes many times slower than normal ones. The compiled
        steps flush subnormal values to zero during their own call (``torch.set_flush_denormal``, restored
        afterwards; values below ``1.2e-38`` in float32), which leaves every result unchanged at any tolerance the
        tests use.

        ``ahead_of_time=True`` compiles the same step ahead of time instead (:mod:`aiflow.discrete.ahead`): exported
        with ``torch.export`` as a pure function of the inputs and the model's tensors and compiled by AOTInductor
        into a library cached on disk under ``cache_dir`` (default :func:`aiflow.discrete.ahead.default_cache_dir`)
        by a hash of the exported program; a call is one call into that library, cheaper again than the in-memory
        compiled step at small batches (no Python wrapper around the kernels). The first call per batch size
        exports the step (under a second) and compiles it (tens of seconds) or, in a later process, loads it.
        """
        if ahead_of_time:
            from .ahead import AheadOfTimeStep

            return AheadOfTimeStep(self, cache_dir)
        if not compile:

            def eager(observation: torch.Tensor, prior: torch.Tensor) -> tuple[torch.Tensor, ...]:
                return self._lean_checked(self._lean_forward, observation, prior)

            return eager
        from .ahead import CompiledStep

        return CompiledStep(self)
