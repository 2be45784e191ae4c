"""Exact lasso by least-angle regression (LARS-lasso), batched over samples.

For every patch ``x`` (a row of ``x (N, P)``) and a dictionary ``D (K, P)`` the code ``w (K,)``
minimises

    0.5 * ||x - w D||_2^2 + alpha * ||w||_1,

the objective of SPAMS ``spams.lasso(X, D, lambda1=alpha, mode=2)`` and of scikit-learn's
``sparse_encode(X, D, algorithm="lasso_lars", alpha=alpha)`` (scikit-learn divides ``alpha`` by
``P`` and its ``LassoLars`` multiplies the data term by ``1 / (2 P)``, so the minimisers are the
same).

Algorithm: the LARS homotopy with the lasso modification of Efron, Hastie, Johnstone and
Tibshirani, "Least Angle Regression", Annals of Statistics 2004. The regularisation ``lambda``
starts at ``max_k |x d_kᵀ|`` (where ``w = 0`` is optimal) and decreases; along each segment the
active coefficients move so that every active correlation keeps ``|d_kᵀ r| = lambda`` with the sign
of its coefficient. A segment ends at the first event: an inactive atom's correlation reaches
``lambda`` (it joins), an active coefficient crosses zero (it leaves: the lasso modification), or
``lambda`` reaches ``alpha`` (the last segment is cut there, so the solution is exact, not a
kink of the path).

Batching: all samples of a chunk advance one event per step together. The active set of each
sample lives in ``cap`` padded slots (a validity mask marks the used ones; a dropped atom leaves a
hole that a later atom fills). Only the Gram matrix ``G = D Dᵀ`` is used, never ``x`` again; the
inverse ``G_AA^{-1}`` of the active Gram block is kept per sample and changed by one rank-one
update per event (bordering on a join, the Schur-complement deletion on a leave), so no
per-sample factorisation is ever recomputed. The final coefficients are recomputed from the
final active set, ``w_A = G_AA^{-1} (x D_Aᵀ - alpha s_A)``, plus one step of iterative
refinement, so roundoff does not accumulate along the path. Samples that are done are frozen and
compacted out of the batch, so the cost follows the total number of events rather than the
longest path.

Exact ties (e.g. repeated atoms, or atoms that are integer combinations of others): a joining
atom in the span of the active ones is skipped. After a later leave it may no longer be in that
span, and the homotopy cannot take it back in without cycling at the tie; a code that skipped an
atom is therefore checked against the lasso's optimality conditions at the end and, if off them,
finished by coordinate descent (counted in the warning). Codes that skipped nothing are never
touched.

Several alphas (:func:`lasso_lars_path`): the path passes through the solution of every lambda
below ``lambda_0``, so one run down to the smallest alpha is cut exactly at each of them in turn
(each sample carries the index of its next alpha; reaching one records the codes, recomputed
from the active set as above, and the path goes on with the same direction). The nested
cross-validation codes its lambda grid this way.

The core (:func:`lars_lasso_gram`) only talks to the Gram matrix through a small operator, which
lets :mod:`dlsr_torch.coding.masked_lars` reuse it with per-sample Grams ``D diag(m_n) Dᵀ``
that are never formed.
"""

from __future__ import annotations

import math
import warnings

import torch
from torch import nn

from dlsr_torch import _compile
from dlsr_torch._linalg import linear
from dlsr_torch.coding._checks import check_codes_input, check_gram_input
from dlsr_torch.errors import ConfigError, NumericalWarning

__all__ = ["lasso_lars", "lasso_lars_path", "lars_lasso_gram", "LassoLARS"]

# Samples per chunk: the state is a few (n, K) tensors plus G_AA^{-1} (n, cap, cap), ~100 MB in
# float32 for K = 300 and active sets of ~60, held in two buffers (`_Slabs`), so about twice that.
# Larger chunks amortise the fixed cost of the ~60 tensor ops per step; 4096 was the fastest of
# 256 ... 8192 on 2 CPU threads (P = 288, K = 300); at 1 thread, after the buffers, 2048, 4096
# and 8192 were within the noise (5.7-6.5 CPU s for 8192 patches, 2026-12-17).
_CHUNK = 4096
# Slots are added this many at a time when an active set outgrows its storage.
_CAP_STEP = 16
# With compile, steps of at least this many samples find their joins through the compiled kernel
# (:func:`_join_roots`); smaller ones (a chunk's tail, ODL-1's 256-sample batches) run eagerly.
# lasso_lars on 4096 / 1024 / 256 real patches, 4 alternating runs each (2 threads, AMD EPYC,
# 2026-12-25): compiled 0.82x / 0.94x / 1.02x the eager time (1.12-1.15x in an earlier run of
# 256): the kernel call's fixed cost (~0.15 ms) is what the small steps save.
_COMPILED_MIN_ROWS = 512


class _SharedGram:
    """Gram operator of one dictionary shared by all samples: ``G (K, K)``; ``rank`` bounds the
    rank of ``G`` (``P`` for ``G = D Dᵀ`` with ``D (K, P)``; ``K`` when only ``G`` is known)."""

    def __init__(self, gram: torch.Tensor, rank: int | None = None):
        self.gram = gram
        self.gram_t = gram.T.contiguous()  # linear(v, gram_t) = v G, whether or not G is exactly symmetric
        self.diag = gram.diagonal()
        self.rank = gram.shape[0] if rank is None else min(int(rank), gram.shape[0])

    def max_active(self) -> int:
        """At most this many atoms can be linearly independent (per sample)."""
        return self.rank

    def subset(self, rows: torch.Tensor) -> "_SharedGram":
        return self

    def matvec(self, v: torch.Tensor) -> torch.Tensor:
        """``v G`` for ``v (n, K)``: through :func:`dlsr_torch._linalg.linear` (oneDNN for float32
        on CPUs where it beats torch's BLAS call: 2.2x its rate for (4096, 300) @ (300, 300) on
        the AMD EPYC host, 2 threads)."""
        return linear(v, self.gram_t)

    def column_at(self, j: torch.Tensor, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Entries ``G[j_n, idx_n]`` ``(n, cap)`` and the diagonal ``G[j_n, j_n]`` ``(n,)``."""
        return self.gram.index_select(0, j).gather(1, idx), self.diag[j]


def _check_alpha(alpha: float) -> float:
    if isinstance(alpha, torch.Tensor):
        if alpha.numel() != 1:
            raise ConfigError(f"alpha must be a scalar, got a tensor of shape {tuple(alpha.shape)}")
        alpha = alpha.item()
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float)):
        raise ConfigError(f"alpha must be a float, got {type(alpha).__name__}")
    alpha = float(alpha)
    if not math.isfinite(alpha) or alpha <= 0.0:
        raise ConfigError(
            f"alpha must be a finite float > 0, got {alpha}; alpha = 0 is (minimum-l1) least squares, "
            "which is ill-posed for an overcomplete dictionary: use a small positive alpha or "
            "orthogonal matching pursuit instead"
        )
    return alpha


def _check_max_iter(max_iter: int | None, n_atoms: int) -> int:
    if max_iter is None:
        # Each atom joins and leaves at most a few times on practical paths; 4 K leaves room for
        # drops while still bounding a degenerate (cycling) path.
        return 4 * n_atoms + 10
    if isinstance(max_iter, bool) or not isinstance(max_iter, int):
        raise ConfigError(f"max_iter must be an int or None, got {type(max_iter).__name__}")
    if max_iter < 1:
        raise ConfigError(f"max_iter must be >= 1, got {max_iter}")
    return max_iter


class _Slabs:
    """Two flat buffers that hold ``G_AA^{-1} (n, cap, cap)`` in turn.

    Compacting the batch or adding slots copies the inverses from one buffer into the other, so
    after the first chunk (and the first pass through each size) no new memory is touched. A
    fresh allocation of this size (tens of MB) is mapped page by page on first write, which made
    a compaction copy about 3x slower than the copy itself (CPU, 1 thread)."""

    def __init__(self):
        self.flat: list[torch.Tensor | None] = [None, None]
        self.cur = 0

    def spare(self, shape: tuple[int, int, int], like: torch.Tensor) -> torch.Tensor:
        """A ``shape`` view of the buffer not in use; the caller then makes it current (:meth:`swap`)."""
        i = 1 - self.cur
        numel = shape[0] * shape[1] * shape[2]
        buf = self.flat[i]
        if buf is None or buf.numel() < numel or buf.dtype != like.dtype or buf.device != like.device:
            buf = self.flat[i] = torch.empty(numel, dtype=like.dtype, device=like.device)
        return buf[:numel].view(shape)

    def swap(self) -> None:
        self.cur = 1 - self.cur

    def zeros(self, shape: tuple[int, int, int], like: torch.Tensor) -> torch.Tensor:
        out = self.spare(shape, like).zero_()
        self.swap()
        return out


def _matvec_sym(ginv: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``G_AA^{-1} v`` for ``ginv (n, cap, cap)`` symmetric and ``v (n, cap)``, computed as
    ``vᵀ G_AA^{-1}``: the row-vector product streams each matrix by rows, about 2x faster than
    ``bmm(ginv, v)`` on CPU (same values up to roundoff, the matrices being symmetric)."""
    return torch.bmm(v.unsqueeze(1), ginv).squeeze(1)


def _join_roots(c: torch.Tensor, a: torch.Tensor, lam: torch.Tensor, blocked: torch.Tensor, drop_atom: torch.Tensor,
                drop_pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Each sample's first join on its segment, ``(gamma, atom)`` ``(n,)``: the smallest root,
    over the atoms not ``blocked``, of ``c_k - gamma a_k = +-(lambda - gamma)``.

    :func:`_join_roots_in_place` without in-place ops, for ``torch.compile``, which fuses it into
    one pass over the ``(n, K)`` correlations instead of nine (the same roots and atoms, bit for
    bit). ``drop_atom`` ``(n,)`` is the atom that just left (``-1``: none) and ``drop_pos``
    whether its sign was positive: the root it left from is spurious."""
    lam_ = lam.unsqueeze(1)
    tiny = torch.finfo(c.dtype).tiny
    left = torch.arange(c.shape[1], device=c.device).unsqueeze(0) == drop_atom.unsqueeze(1)
    up = torch.where(left & drop_pos.unsqueeze(1), float("inf"), (lam_ - c) / (1.0 - a).clamp_min(tiny))
    down = torch.where(left & ~drop_pos.unsqueeze(1), float("inf"), (lam_ + c) / (1.0 + a).clamp_min(tiny))
    return torch.minimum(up, down).masked_fill(blocked, float("inf")).min(dim=1)


def _join_roots_in_place(c: torch.Tensor, a: torch.Tensor, lam_: torch.Tensor, st: dict, ar: torch.Tensor,
                         buffers: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, torch.Tensor]:
    """The join roots of :func:`_lars_chunk`'s step (``lam_`` ``(n, 1)``, ``st`` its state), in
    the four reused ``(n, K)`` ``buffers``: the eager form of :func:`_join_roots`, the same values,
    kept because run eagerly it takes 0.45-0.63x the functional form's time (no (n, K)
    temporaries; 2 threads, n = 256 ... 4096, K = 300, 2026-12-25). Clears ``st["drop_atom"]``."""
    t1, t2, t3, t4 = buffers
    tiny = torch.finfo(c.dtype).tiny
    inf = float("inf")
    torch.sub(lam_, c, out=t1)
    torch.sub(1.0, a, out=t2).clamp_min_(tiny)
    t1.div_(t2)
    torch.add(lam_, c, out=t3)
    torch.add(a, 1.0, out=t4).clamp_min_(tiny)
    t3.div_(t4)
    # The atom that just left sits on the boundary it left from: that root (gamma = 0) is
    # spurious (Efron et al. 2004, section 3.1, lasso modification).
    just = st["drop_atom"] >= 0
    if bool(just.any()):
        r = ar[just]
        ja = st["drop_atom"][just]
        pos = st["drop_sign"][just] > 0
        t1[r[pos], ja[pos]] = inf
        t3[r[~pos], ja[~pos]] = inf
        st["drop_atom"][just] = -1
    torch.minimum(t1, t3, out=t1).masked_fill_(st["blocked"], inf)
    return t1.min(dim=1)


def _lars_chunk(
    c0: torch.Tensor,
    op,
    alphas: torch.Tensor,
    max_iter: int,
    counts: dict,
    slabs: _Slabs | None = None,
    skipped: torch.Tensor | None = None,
    compiled: bool = False,
    finish_capped: bool = False,
) -> torch.Tensor:
    """LARS-lasso for one chunk. ``c0 (n, K)`` correlations ``x Dᵀ``, ``alphas (S,)`` strictly
    decreasing; returns codes ``(S, n, K)``, the solution at each alpha of one homotopy path.
    ``slabs`` (reused across chunks) holds the inverses; ``skipped (n,)`` bool, if given, is set
    where a sample skipped a joining atom as linearly dependent, and, with ``finish_capped``, where
    one reached ``max_iter`` (both are then checked and finished by :func:`_finish_skipped`).
    ``compiled``: each step's join roots through ``torch.compile`` of :func:`_join_roots`."""
    n, k = c0.shape
    n_stages = alphas.numel()
    dtype, device = c0.dtype, c0.device
    eps = torch.finfo(dtype).eps
    # A joining atom whose Schur complement 1 - R^2 (relative to its own squared norm) is below
    # this is taken as linearly dependent on the active ones (cf. scikit-learn's lars_path, which
    # drops "degenerate regressors" on a tiny Cholesky pivot).
    dep_tol = 1e3 * eps
    inf = float("inf")

    out = torch.zeros(n_stages, n, k, dtype=dtype, device=device)
    lam = c0.abs().amax(dim=1) if k > 0 else torch.zeros(n, dtype=dtype, device=device)
    # alpha >= max |x Dᵀ|: the zero code is optimal. A sample starts at the first alpha below its
    # lambda_0 (the earlier stages keep the zero code).
    live = torch.nonzero(lam > alphas[-1]).squeeze(1)
    if live.numel() == 0:
        return out

    cap = min(_CAP_STEP, k)
    m = live.numel()
    slabs = _Slabs() if slabs is None else slabs
    st = {
        "row": live,
        "c0": c0[live],
        "c": c0[live].clone(),
        "lam": lam[live],
        "idx": torch.zeros(m, cap, dtype=torch.long, device=device),
        "valid": torch.zeros(m, cap, dtype=torch.bool, device=device),
        "sgn": torch.zeros(m, cap, dtype=dtype, device=device),
        "beta": torch.zeros(m, cap, dtype=dtype, device=device),
        "u": torch.zeros(m, cap, dtype=dtype, device=device),
        "ginv": slabs.zeros((m, cap, cap), c0),
        "blocked": torch.zeros(m, k, dtype=torch.bool, device=device),  # active or dependent
        "drop_atom": torch.full((m,), -1, dtype=torch.long, device=device),
        "drop_sign": torch.zeros(m, dtype=dtype, device=device),
        "iters": torch.zeros(m, dtype=torch.long, device=device),
        "frozen": torch.zeros(m, dtype=torch.bool, device=device),
        "stage": (alphas.unsqueeze(0) >= lam[live].unsqueeze(1)).sum(dim=1),  # index of the next alpha
    }
    op = op.subset(live)
    ar = torch.arange(m, device=device)

    def grow(st: dict, extra: int) -> None:
        pad2 = (0, extra)
        st["idx"] = torch.nn.functional.pad(st["idx"], pad2)
        st["valid"] = torch.nn.functional.pad(st["valid"], pad2)
        for name in ("sgn", "beta", "u"):
            st[name] = torch.nn.functional.pad(st[name], pad2)
        ginv = st["ginv"]
        n_, c_ = ginv.shape[0], ginv.shape[1]
        grown = slabs.spare((n_, c_ + extra, c_ + extra), ginv)
        grown[:, c_:].zero_()
        grown[:, :c_, c_:].zero_()
        grown[:, :c_, :c_].copy_(ginv)
        slabs.swap()
        st["ginv"] = grown

    def add(st: dict, op, ar: torch.Tensor, do: torch.Tensor, atom: torch.Tensor) -> None:
        """Join ``atom (n,)`` where ``do (n,)``: bordering update of G_AA^{-1} and u."""
        nonlocal cap
        full = st["valid"].all(dim=1) & do
        if bool(full.any()):
            extra = min(_CAP_STEP, k - cap) if cap < k else 0
            if extra > 0:
                grow(st, extra)
                cap += extra
        b, gjj = op.column_at(atom, st["idx"])
        b = b * st["valid"]
        beta = _matvec_sym(st["ginv"], b)
        sigma = gjj - (b * beta).sum(dim=1)
        free = ~st["valid"]
        has_slot = free.any(dim=1)
        # a join beyond the rank (P atoms span the patch space; fewer observed entries for a masked
        # sample) is dependent whatever sigma says: the bordered inverse drifts along the path, and
        # in float32 it had let such atoms in (codes with more than P non-zeros, off the KKT)
        at_rank = st["valid"].sum(dim=1) >= op.max_active()
        dependent = do & (~has_slot | at_rank | (sigma <= dep_tol * gjj))
        n_dep = int(dependent.sum())
        if n_dep:
            counts["dependent"] += n_dep
            st["blocked"][ar[dependent], atom[dependent]] = True
            if skipped is not None:
                skipped[st["row"][dependent]] = True
        do = do & ~dependent
        slot = free.to(torch.uint8).argmax(dim=1)
        s_new = torch.sign(st["c"].gather(1, atom.unsqueeze(1)).squeeze(1))
        inv_sigma = torch.where(do, 1.0 / torch.where(do, sigma, torch.ones_like(sigma)), torch.zeros_like(sigma))
        z = beta.clone()
        z[ar, slot] = -1.0
        z = z * do.unsqueeze(1)
        # G'^{-1} = G^{-1} (padded with a zero row/column at the new slot) + z zᵀ / sigma, as
        # y yᵀ with y = z / sqrt(sigma) so that it stays exactly symmetric (`_matvec_sym`).
        y = z * inv_sigma.sqrt().unsqueeze(1)
        st["ginv"].addcmul_(y.unsqueeze(2), y.unsqueeze(1))
        # u' = G'^{-1} s' = u + z (betaᵀ s - s_new) / sigma.
        coef = ((beta * st["sgn"]).sum(dim=1) - s_new) * inv_sigma
        st["u"].add_(z * coef.unsqueeze(1))
        rows = ar[do]
        sl = slot[do]
        at = atom[do]
        sn = s_new[do]
        st["idx"][rows, sl] = at
        st["valid"][rows, sl] = True
        st["sgn"][rows, sl] = sn
        st["beta"][rows, sl] = 0.0
        st["blocked"][rows, at] = True

    def drop(st: dict, ar: torch.Tensor, do: torch.Tensor, slot: torch.Tensor) -> None:
        """Leave slot ``slot (n,)`` where ``do (n,)``: Schur-complement deletion from G_AA^{-1}."""
        rows = ar[do]
        sl = slot[do]
        rd = torch.arange(rows.numel(), device=device)
        # The samples' inverses are copied out, updated and copied back (index_select and
        # index_copy_ are about 2x faster than indexing the batch in place).
        sub = st["ginv"].index_select(0, rows)
        g = sub[rd, sl]  # (d, cap) row (= column) of the dropped slot
        gpp = g[rd, sl]
        up = st["u"][rows, sl]
        # minus g gᵀ / g_pp, as h hᵀ with h = g / sqrt(g_pp) (g_pp > 0: a diagonal entry of the
        # inverse of a positive definite block), exactly symmetric
        h = g * gpp.rsqrt().unsqueeze(1)
        st["u"][rows] -= g * (up / gpp).unsqueeze(1)
        sub.addcmul_(h.unsqueeze(2), h.unsqueeze(1), value=-1.0)
        sub[rd, sl, :] = 0.0
        sub[rd, :, sl] = 0.0
        st["ginv"].index_copy_(0, rows, sub)
        st["u"][rows, sl] = 0.0
        at = st["idx"][rows, sl]
        st["drop_atom"][rows] = at
        st["drop_sign"][rows] = st["sgn"][rows, sl]
        st["valid"][rows, sl] = False
        st["sgn"][rows, sl] = 0.0
        st["beta"][rows, sl] = 0.0
        st["idx"][rows, sl] = 0
        st["blocked"][rows, at] = False

    def record(st: dict, op, keep: torch.Tensor, through_last: bool = False) -> None:
        """Write the codes of the samples ``keep`` (indices into the batch) at their current stage
        (and, with ``through_last``, at every later one too), recomputed exactly."""
        if keep.numel() == 0:
            return
        sub_op = op.subset(keep)
        ginv = st["ginv"][keep]
        idx = st["idx"][keep]
        valid = st["valid"][keep]
        sgn = st["sgn"][keep]
        c0 = st["c0"][keep]
        target = (c0.gather(1, idx) - st["lam"][keep].unsqueeze(1) * sgn) * valid
        w = _matvec_sym(ginv, target)
        dense = torch.zeros(keep.numel(), k, dtype=dtype, device=device)
        dense.scatter_add_(1, idx, w * valid)
        # One step of iterative refinement: G_AA w = target up to roundoff in G_AA^{-1}.
        resid = (target - sub_op.matvec(dense).gather(1, idx)) * valid
        w = w + _matvec_sym(ginv, resid)
        dense = torch.zeros(keep.numel(), k, dtype=dtype, device=device)
        dense.scatter_add_(1, idx, w * valid)
        rows, stage = st["row"][keep], st["stage"][keep]
        if not through_last:
            out[stage, rows] = dense
            return
        for s_ in range(n_stages):
            later = stage <= s_
            if bool(later.any()):
                out[s_, rows[later]] = dense[later]

    # First event: the most correlated atom joins at lambda_0 = max |c0|.
    first = st["c"].abs().argmax(dim=1)
    add(st, op, ar, torch.ones(m, dtype=torch.bool, device=device), first)
    st["iters"] += 1

    def buffers(m: int) -> list[torch.Tensor]:
        return [torch.empty(m, k, dtype=dtype, device=device) for _ in range(5)]

    udense, t1, t2, t3, t4 = buffers(m)
    while True:
        u = st["u"]
        udense.zero_().scatter_add_(1, st["idx"], u)  # padded slots point at atom 0 with u = 0
        a = op.matvec(udense)  # d c / d gamma = -a
        c, lam = st["c"], st["lam"]
        lam_ = lam.unsqueeze(1)
        # Joins: c - gamma a = +-(lambda - gamma), solved for gamma. A root whose denominator is
        # <= 0 has no crossing; clamping the denominator to `tiny` sends it past lambda, beyond
        # the stop at lambda - alpha, so it is never chosen. A numerator below zero (|c| above
        # lambda by roundoff) gives a negative root: that atom joins now (gamma clamped to 0).
        join = _compile.compiled("lars_join", _join_roots) if compiled and c.shape[0] >= _COMPILED_MIN_ROWS else None
        if join is not None:
            try:
                gamma_join, atom = join(c, a, lam, st["blocked"], st["drop_atom"], st["drop_sign"] > 0)
                st["drop_atom"].fill_(-1)
            except Exception as err:  # noqa: BLE001 - no working compiler: warn once, then eager
                _compile.failed(err, "LARS's join step", stacklevel=4)
                compiled, join = False, None
        if join is None:
            gamma_join, atom = _join_roots_in_place(c, a, lam_, st, ar, (t1, t2, t3, t4))
        gamma_join.clamp_min_(0.0)
        # Leaves: an active coefficient moving against its sign reaches zero. The test reads the
        # sign, not beta: an atom that joined at a tie (gamma = 0) still has beta = 0, and when
        # the next direction moves it against its sign it must leave at once (gamma = 0), where
        # beta * u < 0 missed it and let the coefficient grow with the wrong sign.
        beta = st["beta"]
        shrinking = st["valid"] & (st["sgn"] * u < 0)
        g_drop = torch.where(shrinking, (-beta / torch.where(shrinking, u, torch.ones_like(u))).clamp_min(0.0), inf)
        gamma_drop, slot = g_drop.min(dim=1)
        gamma_stop = lam - alphas[st["stage"].clamp_max(n_stages - 1)]
        frozen = st["frozen"]
        reached = ~frozen & (gamma_stop <= torch.minimum(gamma_join, gamma_drop))
        stop = reached | frozen
        is_drop = ~stop & (gamma_drop < gamma_join)
        is_join = ~stop & ~is_drop
        gamma = torch.where(reached, gamma_stop, torch.minimum(gamma_join, gamma_drop))
        gamma.masked_fill_(frozen, 0.0)
        # Move along the segment.
        beta.add_(u * gamma.unsqueeze(1))
        # Only inactive correlations are read again (active ones are lambda s by construction).
        c.addcmul_(a, gamma.unsqueeze(1), value=-1.0)
        lam.sub_(gamma)
        # the budget counts path events (joins and leaves), not the cuts at the alphas: a path
        # over many alphas would otherwise run out early and keep codes of a larger lambda
        st["iters"] += (is_join | is_drop).long()
        if bool(reached.any()):
            # The path reached the next alpha: cut it there exactly and record the codes; the
            # sample goes on towards the next alpha (no event happened, the direction stays).
            r = torch.nonzero(reached).squeeze(1)
            lam[r] = alphas[st["stage"][r]]
            record(st, op, r)
            st["stage"][r] += 1
        if bool(is_drop.any()):
            drop(st, ar, is_drop, slot)
        if bool(is_join.any()):
            add(st, op, ar, is_join, atom)
        exhausted = ~frozen & ~reached & (st["iters"] >= max_iter)
        n_exhausted = int(exhausted.sum())
        if n_exhausted:
            counts["max_iter"] += n_exhausted
            record(st, op, torch.nonzero(exhausted).squeeze(1), through_last=True)
            if finish_capped and skipped is not None:
                # the default cap guards against a path that cycles in floating point: its codes
                # are those of a larger lambda, and coordinate descent takes them to the lasso's
                skipped[st["row"][exhausted]] = True
                counts["capped_finished"] = counts.get("capped_finished", 0) + n_exhausted
        done = frozen | exhausted | (st["stage"] >= n_stages)
        n_done = int(done.sum())
        m = done.numel()
        if n_done == m:
            break
        if n_done * 8 >= m or (n_done and m - n_done < 64):
            # Compact: finished samples (already recorded) leave the batch.
            keep = torch.nonzero(~done).squeeze(1)
            ginv = st.pop("ginv")
            st = {name: t[keep] for name, t in st.items()}
            st["ginv"] = torch.index_select(ginv, 0, keep, out=slabs.spare((keep.numel(),) + ginv.shape[1:], ginv))
            slabs.swap()
            op = op.subset(keep)
            ar = torch.arange(keep.numel(), device=device)
            udense, t1, t2, t3, t4 = buffers(keep.numel())
        elif n_done:
            # Freeze them until the next compaction: no direction, no event.
            st["frozen"] = done
            st["u"][done] = 0.0
    bad = ~torch.isfinite(out).all(dim=2)
    if bool(bad.any()):
        counts["nonfinite"] += int(bad.sum())
        out[bad] = 0.0
    return out


def _check_alphas(alphas) -> list[float]:
    """A non-empty sequence of distinct alphas (each as :func:`_check_alpha`)."""
    if isinstance(alphas, torch.Tensor):
        alphas = alphas.reshape(-1).tolist()
    if isinstance(alphas, (int, float)) or not hasattr(alphas, "__len__"):
        raise ConfigError(f"alphas must be a sequence of floats, got {type(alphas).__name__}")
    values = [_check_alpha(a) for a in alphas]
    if not values:
        raise ConfigError("alphas must not be empty")
    if len(set(values)) != len(values):
        raise ConfigError(f"alphas must be distinct, got {values}")
    return values


def _run_chunks(
    c0: torch.Tensor, op, alphas: list[float], max_iter: int, chunk_size: int, where: str, counts: dict | None = None,
    compiled: bool = False, finish_capped: bool = False,
) -> torch.Tensor:
    """Run the core over chunks of samples and emit one counted warning for all of them (or,
    given ``counts``, add to it and leave the warning to the caller: :func:`_warn_counts`).
    ``compiled``, ``finish_capped``: as :func:`_lars_chunk` (``finish_capped``: ``max_iter`` is
    the default guard, not the caller's budget).

    Returns ``(S, N, K)``: the codes at ``alphas[s]``, in the order given."""
    own = counts is None
    counts = {"dependent": 0, "max_iter": 0, "nonfinite": 0} if own else counts
    n, k = c0.shape
    order = sorted(range(len(alphas)), key=lambda i: -alphas[i])  # the path runs down from lambda_0
    desc = torch.tensor([alphas[i] for i in order], dtype=c0.dtype, device=c0.device)
    out = torch.empty(len(alphas), n, k, dtype=c0.dtype, device=c0.device)
    where_in_out = torch.as_tensor(order, device=c0.device)
    slabs = _Slabs()
    for start in range(0, n, chunk_size):
        stop = min(start + chunk_size, n)
        rows = torch.arange(start, stop, device=c0.device)
        sub_op = op.subset(rows)
        skipped = torch.zeros(stop - start, dtype=torch.bool, device=c0.device)
        codes = _lars_chunk(c0[start:stop], sub_op, desc, max_iter, counts, slabs, skipped, compiled, finish_capped)
        if bool(skipped.any()):
            _finish_skipped(codes, c0[start:stop], sub_op, desc, skipped, counts)
        out[where_in_out, start:stop] = codes
    if own:
        _warn_counts(counts, max_iter, where, stacklevel=4)
    return out


def _kkt_violation(w: torch.Tensor, c0: torch.Tensor, op, alpha: float) -> torch.Tensor:
    """``(n,)`` largest violation of the lasso's optimality conditions by the codes ``w (n, K)``:
    with ``c = c0 - w G`` (the residual's correlations), ``|c_k - alpha sign(w_k)|`` on the
    support and ``|c_k| - alpha`` (if positive) off it."""
    c = c0 - op.matvec(w)
    on = w != 0
    off_excess = (c.abs() - alpha).clamp_min(0.0)
    on_excess = (c - alpha * torch.sign(w)).abs()
    return torch.where(on, on_excess, off_excess).amax(dim=1) if w.shape[1] else w.new_zeros(w.shape[0])


def _finish_skipped(
    codes: torch.Tensor, c0: torch.Tensor, op, alphas: torch.Tensor, skipped: torch.Tensor, counts: dict
) -> None:
    """Finish, in place, the codes ``(S, n, K)`` of the samples that skipped a dependent atom (or
    reached the default event cap: a path that cycles in floating point stops at a larger lambda).

    An atom skipped as linearly dependent on the active set keeps its correlation at ``lambda``
    while that set holds; after a later leave it may no longer be in the span of the new set, yet
    the homotopy cannot let it join again without cycling at the tie (exactly tied atoms, e.g. a
    dictionary with repeated or integer-combination atoms). Such a code can break the optimality
    conditions at the end of the path. Each sample that skipped an atom is checked at every alpha;
    those off the conditions by more than ``sqrt(eps) * lambda_0`` are finished by cyclic
    coordinate descent on the lasso (Friedman, Hastie, Hoefling, Tibshirani, "Pathwise coordinate
    optimization", 2007) from the LARS code, until the violation is below ``0.1 sqrt(eps) * lambda_0``
    or 2000 sweeps. Other samples are untouched."""
    rows = torch.nonzero(skipped).squeeze(1)
    sub_op = op.subset(rows)
    c0s = c0[rows]
    dtype = c0.dtype
    eps = torch.finfo(dtype).eps
    lam0 = c0s.abs().amax(dim=1) if c0s.shape[1] else c0s.new_zeros(rows.numel())
    k = c0.shape[1]
    full_idx = torch.arange(k, device=c0.device).expand(rows.numel(), k)
    for s_, alpha_t in enumerate(alphas.tolist()):
        w = codes[s_, rows]
        bad = _kkt_violation(w, c0s, sub_op, alpha_t) > math.sqrt(eps) * lam0
        if not bool(bad.any()):
            continue
        b = torch.nonzero(bad).squeeze(1)
        op_b = sub_op.subset(b)
        wb = w[b].clone()
        cb = c0s[b] - op_b.matvec(wb)
        target = 0.1 * math.sqrt(eps) * lam0[b]
        grams = []  # the rows G[j] of each sample, (nb, K) per atom, read once
        for j in range(k):
            jj = torch.full((b.numel(),), j, dtype=torch.long, device=c0.device)
            grams.append(op_b.column_at(jj, full_idx[: b.numel()]))
        converged = False
        for _ in range(2000):
            for j, (gj, gjj) in enumerate(grams):
                z = cb[:, j] + gjj * wb[:, j]
                new = torch.where(gjj > 0, torch.sign(z) * (z.abs() - alpha_t).clamp_min(0.0) / gjj.clamp_min(eps), 0.0)
                delta = new - wb[:, j]
                cb.sub_(delta.unsqueeze(1) * gj)
                wb[:, j] = new
            if bool((_kkt_violation(wb, c0s[b], op_b, alpha_t) <= target).all()):
                converged = True
                break
        counts["finished"] = counts.get("finished", 0) + b.numel()
        if not converged:
            viol = _kkt_violation(wb, c0s[b], op_b, alpha_t)
            counts["unfinished"] = counts.get("unfinished", 0) + int((viol > target).sum())
        codes[s_, rows[b]] = wb


def _warn_counts(counts: dict, max_iter: int, where: str, stacklevel: int = 3) -> None:
    """One :class:`NumericalWarning` with the counts of :func:`_run_chunks`, if any is non-zero."""
    notes = []
    if counts["dependent"]:
        notes.append(f"{counts['dependent']} joining atoms were linearly dependent on the active ones and skipped")
    if counts.get("finished"):
        note = (
            f"{counts['finished']} codes (sample and alpha) broke the optimality conditions after a skipped atom or "
            "at the event cap and were finished by coordinate descent"
        )
        if counts.get("unfinished"):
            note += f" ({counts['unfinished']} still off them after 2000 sweeps)"
        notes.append(note)
    capped = counts.get("capped_finished", 0)
    if capped:
        notes.append(f"{capped} samples reached the event cap max_iter={max_iter} before lambda = alpha (paths that cycle in "
                     "floating point); their codes were checked at each alpha and finished by coordinate descent where off")
    if counts["max_iter"] - capped:
        notes.append(f"{counts['max_iter'] - capped} samples reached max_iter={max_iter} before lambda = alpha (their codes "
                     "solve the lasso at a larger lambda)")
    if counts["nonfinite"]:
        notes.append(f"{counts['nonfinite']} samples gave non-finite codes and were set to zero")
    if notes:
        warnings.warn(f"{where}: " + "; ".join(notes), NumericalWarning, stacklevel=stacklevel)


def lars_lasso_gram(
    correlations: torch.Tensor, gram: torch.Tensor, alpha: float, *, max_iter: int | None = None, compile: bool | None = None
) -> torch.Tensor:
    """Exact LARS-lasso in Gram form (Efron et al. 2004), batched over samples.

    Solves ``min_w 0.5 w G wᵀ - w cᵀ + alpha ||w||_1`` per row ``c`` of ``correlations``, which is
    the lasso ``0.5 ||x - w D||^2 + alpha ||w||_1`` when ``c = x Dᵀ`` and ``G = D Dᵀ``.

    Args:
        correlations: ``(N, K)`` correlations ``x Dᵀ``, float32 or float64.
        gram: ``(K, K)`` Gram matrix ``D Dᵀ``, same dtype and device.
        alpha: the l1 weight, a finite float > 0.
        max_iter: largest number of path events (joins plus leaves) per sample, a budget: a
            sample that runs out keeps the codes of a larger lambda (counted in the warning).
            ``None``: ``4 K + 10``, a guard against a path that cycles in floating point; a
            sample that reaches it is finished by coordinate descent (counted).
        compile: as :func:`lasso_lars`.

    Returns:
        ``(N, K)`` codes, dtype of ``correlations``.

    Raises:
        ShapeError, DTypeError, DeviceError: bad tensors.
        ConfigError: ``alpha <= 0`` or not finite, ``max_iter < 1``.

    Warns:
        NumericalWarning: with counts, when joining atoms are linearly dependent on the active set
            (they are skipped; a code that then breaks the optimality conditions is finished by
            coordinate descent), when samples reach ``max_iter``, or when a code was non-finite
            (it is set to zero; NaN never leaves this function).
    """
    check_gram_input(correlations, gram)
    alpha = _check_alpha(alpha)
    finish = max_iter is None
    max_iter = _check_max_iter(max_iter, gram.shape[0])
    compiled = _compile.resolve(compile, gram.device)
    return _run_chunks(correlations, _SharedGram(gram), [alpha], max_iter, _CHUNK, "lars_lasso_gram", None, compiled, finish)[0]


def lasso_lars(x: torch.Tensor, dictionary: torch.Tensor, alpha: float, *, max_iter: int | None = None,
               compile: bool | None = None) -> torch.Tensor:
    """Lasso codes by LARS (Efron, Hastie, Johnstone, Tibshirani, "Least Angle Regression", 2004).

    For each row ``x_n`` returns the exact minimiser of

        0.5 * ||x_n - w D||_2^2 + alpha * ||w||_1,

    the solution of ``spams.lasso(X, D, lambda1=alpha, mode=2)`` and of scikit-learn's
    ``sparse_encode(X, D, algorithm="lasso_lars", alpha=alpha)``. Batched and device-agnostic;
    see the module docstring for the algorithm.

    Args:
        x: ``(N, P)`` patches, float32 or float64.
        dictionary: ``(K, P)`` atoms as rows (unit norm in this project, not required here).
        alpha: the l1 weight, a finite float > 0. ``alpha >= max_k |x_n d_kᵀ|`` gives the zero
            code for that sample. ``alpha = 0`` (least squares) is refused: it is ill-posed for an
            overcomplete dictionary.
        max_iter: largest number of path events (joins plus leaves) per sample, a budget: a
            sample that runs out keeps the codes of a larger lambda (counted in the warning).
            ``None``: ``4 K + 10``, a guard against a path that cycles in floating point; a
            sample that reaches it is finished by coordinate descent (counted).
        compile: find each step's joining atoms through ``torch.compile`` of one fused kernel
            (:func:`_join_roots`; :mod:`dlsr_torch._compile`): the same codes bit for bit, in
            0.8-0.95x the time on thousands of patches (BENCHMARKS.md, "core: sparse coding
            throughput"; steps of fewer than 512 samples stay eager), but the first call of a
            process compiles (seconds). None (default): for CPU tensors, inside
            :func:`~dlsr_torch._compile.compiling` (cross-validation and training runs over 8
            images or more) that context's choice, else on when the environment sets
            ``DLSR_COMPILE=1``. A failing compile warns once and runs eagerly.

    Returns:
        ``(N, K)`` codes, dtype and device of ``x``.

    Raises:
        ShapeError: ``x`` is not ``(N, P)``, ``dictionary`` not ``(K, P)`` with the same ``P``.
        DTypeError: not float32/float64, or the dtypes differ.
        DeviceError: the tensors are on different devices.
        ConfigError: ``alpha`` is not a finite float > 0, or ``max_iter`` is not an int >= 1.

    Warns:
        NumericalWarning: with counts, for linearly dependent atoms (skipped; codes that then
            break the optimality conditions are finished by coordinate descent), samples that
            reached ``max_iter``, and non-finite codes (set to zero).
    """
    return lasso_lars_path(x, dictionary, [alpha], max_iter=max_iter, compile=compile)[0]


def lasso_lars_path(x: torch.Tensor, dictionary: torch.Tensor, alphas, *, max_iter: int | None = None,
                    compile: bool | None = None) -> torch.Tensor:
    """Lasso codes at several ``alphas`` from one LARS homotopy per sample (Efron et al. 2004).

    The LARS-lasso path is piecewise linear in lambda and passes through the lasso solution of
    every lambda on its way down from ``max_k |x_n d_kᵀ|``, so one run to the smallest alpha gives
    them all: the path is cut exactly at each alpha and the codes recomputed there, as in
    :func:`lasso_lars`. This costs about as much as :func:`lasso_lars` at ``min(alphas)`` alone
    (the nested cross-validation codes its lambda grid this way).

    Args:
        x: ``(N, P)`` patches, float32 or float64.
        dictionary: ``(K, P)`` atoms as rows.
        alphas: ``S`` distinct l1 weights, each a finite float > 0, in any order.
        max_iter: largest number of path events per sample for the whole path (to the smallest
            alpha). A sample that runs out keeps its last codes for the alphas it did not reach
            (counted in the warning). ``None``: ``4 K + 10``, a guard against a path that cycles
            in floating point; such a sample's codes are finished by coordinate descent at each
            alpha where they are off the lasso's optimality conditions (counted).
        compile: as :func:`lasso_lars`.

    Returns:
        ``(S, N, K)`` codes; ``[s]`` is ``lasso_lars(x, dictionary, alphas[s])``.

    Raises:
        ShapeError, DTypeError, DeviceError: bad tensors, as :func:`lasso_lars`.
        ConfigError: an alpha that is not a finite float > 0, repeated alphas, no alphas, or a
            bad ``max_iter``.
    """
    check_codes_input(x, dictionary)
    alphas = _check_alphas(alphas)
    finish = max_iter is None
    max_iter = _check_max_iter(max_iter, dictionary.shape[0])
    correlations = x @ dictionary.T
    gram = dictionary @ dictionary.T
    compiled = _compile.resolve(compile, x.device)
    return _run_chunks(correlations, _SharedGram(gram, dictionary.shape[1]), alphas, max_iter, _CHUNK, "lasso_lars", None, compiled,
                       finish)


class LassoLARS(nn.Module):
    """Lasso coder by LARS: ``forward(x, dictionary)`` is :func:`lasso_lars`.

    Args:
        alpha: the l1 weight, a finite float > 0.
        max_iter: largest number of path events per sample, or ``None`` (``4 K + 10``).
    """

    def __init__(self, alpha: float, *, max_iter: int | None = None):
        super().__init__()
        self.alpha = _check_alpha(alpha)
        if max_iter is not None:
            _check_max_iter(max_iter, 1)
        self.max_iter = max_iter

    def forward(self, x: torch.Tensor, dictionary: torch.Tensor) -> torch.Tensor:
        """Codes ``(N, K)`` of ``x (N, P)`` against ``dictionary (K, P)``."""
        return lasso_lars(x, dictionary, self.alpha, max_iter=self.max_iter)

    def extra_repr(self) -> str:
        return f"alpha={self.alpha}, max_iter={self.max_iter}"
