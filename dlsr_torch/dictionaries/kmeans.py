"""Normalized k-means dictionaries (Coates, Lee, Ng, AISTATS 2011, Section 3.2.1).

Coates, Lee and Ng learn centroids by k-means on whitened patches and use them, normalized, as a
dictionary. Lloyd's algorithm minimises

    sum_i min_j || x_i - c_j ||^2

by alternating assignments (distances through one matmul, ``||c||^2 - 2 x c^T``) and centroid
updates (per-cluster sums / counts). The same assign / accumulate / update engine, shared with
gain-shape VQ (:mod:`dlsr_torch.dictionaries.gsvq`), streams: a replayable ``X`` (a tensor, a list
of batches, a DataLoader) gets exact Lloyd passes with sums accumulated over batches; a one-shot
iterator and ``partial_fit`` get mini-batch k-means (Sculley, WWW 2010), whose per-centre
learning rate ``1 / count`` is the running mean of every sample ever assigned.

Under ``torch.distributed`` the per-pass (or per-step) sums and counts are all-reduced, so every
rank holds the clustering of the global data.
"""

from __future__ import annotations

import math
from typing import Iterable

import torch

from dlsr_torch._linalg import linear
from dlsr_torch.dictionaries import _distributed as ddp
from dlsr_torch.dictionaries.base import BottomK, DictionaryLearner, Seed, TopK, index_keys
from dlsr_torch.errors import ConfigError, ShapeError, check_float

__all__ = ["NormalizedKMeans", "kmeans_assign", "kmeans_plusplus"]


def _distances_less_norm(x: torch.Tensor, centers: torch.Tensor) -> torch.Tensor:
    """``(N, K)`` squared distances less ``‖x‖²``: ``‖c‖² - 2 x cᵀ``, one product with the
    centres scaled by -2 (exact in floating point) and their squared norms as its bias, through
    :func:`dlsr_torch._linalg.linear` (oneDNN for float32 on CPUs where it beats torch's BLAS
    call: on the AMD EPYC host, 2 threads, 2.25-2.35x the rate of ``addmm`` for 8192 x 288 @ 288 x 300,
    2026-12-24; Lloyd passes over 200,000 patches, K = 300, in 0.54-0.77x the time)."""
    return linear(x, -2.0 * centers, (centers * centers).sum(1))


def kmeans_assign(x: torch.Tensor, centers: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest centre of every sample.

    Args:
        x: ``(N, P)``.
        centers: ``(K, P)``.

    Returns:
        labels ``(N,)`` int64 and squared distances ``(N,)`` to the assigned centre (dtype of x).
    """
    best, labels = _distances_less_norm(x, centers).min(dim=1)
    return labels, (best + (x * x).sum(1)).clamp_min(0.0)


def kmeans_plusplus(x: torch.Tensor, k: int, generator: torch.Generator, n_local_trials: int | None = None) -> torch.Tensor:
    """Greedy k-means++ seeding (Arthur & Vassilvitskii 2007; scikit-learn's greedy variant).

    Each new centre is the best of ``2 + log(k)`` candidates drawn with probability proportional
    to the squared distance to the closest centre so far.

    Args:
        x: ``(M, P)`` samples, ``M >= k``.
        k: number of centres.
        generator: CPU generator.
        n_local_trials: candidates per centre (default ``2 + int(log(k))``).

    Returns:
        ``(k, P)`` rows of ``x``.
    """
    m = x.shape[0]
    trials = n_local_trials or 2 + int(math.log(k))
    xx = (x * x).sum(1)
    xt = x.T.contiguous()  # (P, M): the per-step (trials, P) @ (P, M) product runs twice as fast
    chosen = [int(torch.randint(0, m, (1,), generator=generator))]
    closest = (xx - 2.0 * (x @ x[chosen[0]]) + xx[chosen[0]]).clamp_min(0.0)
    for _ in range(1, k):
        total = closest.sum()
        probs = closest / total if float(total) > 0 else torch.full_like(closest, 1.0 / m)
        cand = torch.multinomial(probs.double().cpu(), trials, replacement=True, generator=generator).to(x.device)
        d = (xx[None, :] - 2.0 * (x[cand] @ xt) + xx[cand][:, None]).clamp_min(0.0)
        d = torch.minimum(d, closest[None, :])
        best = int(d.sum(1).argmin())
        chosen.append(int(cand[best]))
        closest = d[best]
    return x[torch.tensor(chosen, device=x.device)].clone()


class _AssignUpdateLearner(DictionaryLearner):
    """Assign / accumulate / update engine shared by k-means and gain-shape VQ.

    Subclasses define ``_assign(x, state) -> (labels, weights, partial)`` (per-sample cluster,
    weight of the sample in its cluster's sum, and ``partial``: how badly the sample is
    represented minus ``||x||^2``, so that ``(partial + ||x||^2).clamp_min(0)`` is its badness,
    the re-draw score, and ``sum(partial) + sum ||x||^2`` the inertia without a per-sample
    ``||x||^2``), ``_update(sums, counts) -> (state, empty)`` and ``_shift(old, new) -> float``.
    """

    _state_name = "components_"
    _inits: tuple[str, ...] = ("data",)

    def __init__(
        self,
        n_components: int,
        init: str | torch.Tensor = "data",
        max_iter: int = 100,
        tol: float = 1e-4,
        batch_size: int = 8192,
        init_size: int | None = None,
        seed: Seed = 0,
    ):
        super().__init__(n_components, seed)
        if isinstance(init, torch.Tensor):
            if init.dim() != 2 or init.shape[0] != n_components:
                raise ShapeError(f"init must have shape (n_components={n_components}, P), got {tuple(init.shape)}")
            check_float(("init", init))
        elif init not in self._inits:
            raise ConfigError(f"init must be one of {list(self._inits)} or a (K, P) tensor, got {init!r}")
        if not isinstance(max_iter, int) or max_iter <= 0:
            raise ConfigError(f"max_iter must be a positive int, got {max_iter!r}")
        if not isinstance(tol, (int, float)) or tol < 0:
            raise ConfigError(f"tol must be a float >= 0, got {tol!r}")
        if not isinstance(batch_size, int) or batch_size <= 0:
            raise ConfigError(f"batch_size must be a positive int, got {batch_size!r}")
        if init_size is not None and (not isinstance(init_size, int) or init_size < n_components):
            raise ConfigError(f"init_size must be an int >= n_components={n_components}, got {init_size!r}")
        self.init = init
        self.max_iter = max_iter
        self.tol = float(tol)
        self.batch_size = batch_size
        # k-means++ runs on a uniform subsample: 10 K points (3000 for K = 300) keep its
        # O(K^2 M log K) cost to seconds while covering every cluster of a 300-cluster problem.
        self.init_size = init_size or 10 * n_components
        for name in ("sums_", "counts_", "n_iter_", "inertia_"):
            self.register_buffer(name, torch.empty(0))

    # --- hooks --------------------------------------------------------------------------------
    def _assign(self, x: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
        raise NotImplementedError

    def _update(self, sums: torch.Tensor, counts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def _shift(self, old: torch.Tensor, new: torch.Tensor) -> float:
        raise NotImplementedError

    def _from_samples(self, rows: torch.Tensor) -> torch.Tensor:
        return rows

    def _state(self) -> torch.Tensor:
        return getattr(self, self._state_name)

    def _set_state(self, state: torch.Tensor) -> None:
        self._buffers[self._state_name] = state

    # --- initialisation -----------------------------------------------------------------------
    def _init_from_sample(self, sample: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        k = self.n_components
        if isinstance(self.init, torch.Tensor):
            return self.init.to(device=sample.device, dtype=sample.dtype).clone()
        if sample.shape[0] < k:
            raise ConfigError(
                f"{type(self).__name__} needs at least n_components={k} samples to initialise, got {sample.shape[0]}"
            )
        if self.init == "k-means++":
            return kmeans_plusplus(sample, k, gen)
        return self._from_samples(sample[:k].clone())

    def _broadcast_init(self, state: torch.Tensor) -> torch.Tensor:
        # Under DDP every rank must start from the same centres: rank 0's.
        return ddp.broadcast(state.contiguous())

    # --- one accumulation -------------------------------------------------------------------
    def _accumulate(self, x: torch.Tensor, state: torch.Tensor, sums: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
        """Add a batch's per-cluster sums and counts; returns the float64 sum of ``partial``."""
        labels, weights, partial = self._assign(x, state)
        n = x.shape[0]
        # Per-cluster sums as a sparse one-hot (K, n) times x: a sorted segment sum, several
        # times faster on CPU than index_add_ (a scatter over a (n, P) index) and, in float64,
        # the same additions in the same order. A float32 batch's sums (a few ulp over one
        # batch) go into the float64 total.
        onehot = torch.sparse_coo_tensor(
            torch.stack([labels, torch.arange(n, device=x.device)]),
            torch.ones(n, dtype=x.dtype, device=x.device) if weights is None else weights,
            (self.n_components, n),
            check_invariants=False,  # indices are in range by construction
        )
        sums += torch.sparse.mm(onehot, x)
        counts += torch.bincount(labels, minlength=self.n_components)
        return partial.sum(dtype=torch.float64)

    def _badness(self, x: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return (self._assign(x, state)[2] + (x * x).sum(1)).clamp_min(0.0)

    def _candidates(self, batches: Iterable[torch.Tensor], state: torch.Tensor) -> TopK:
        """The ``K`` worst-represented samples (re-draw candidates), merged over ranks.

        Only needed when a cluster is empty, so ``fit`` replays the pass for it instead of
        tracking them in every pass.
        """
        cand = TopK(self.n_components)
        for batch in batches:
            cand.update(self._badness(batch, state), batch)
        cand.gather()
        return cand

    def _redraw(self, state: torch.Tensor, empty: torch.Tensor, cand: TopK) -> torch.Tensor:
        n_empty = int(empty.sum())
        if n_empty == 0 or cand.rows is None:
            return state
        idx = torch.nonzero(empty).flatten()[: cand.rows.shape[0]]
        state = state.clone()
        state[idx] = self._from_samples(cand.rows[: idx.numel()].to(state.dtype))
        self._warn_redrawn("empty clusters", int(idx.numel()), self.n_components)
        return state

    # --- public -------------------------------------------------------------------------------
    def fit(self, X: torch.Tensor | Iterable[torch.Tensor], y: None = None) -> "_AssignUpdateLearner":
        """Fit on an ``(N, P)`` tensor or an iterable of ``(n, P)`` batches; returns self.

        A tensor or a replayable iterable gets full Lloyd passes (exact, order-insensitive up to
        float64 summation); a one-shot iterator gets one pass of mini-batch updates.
        """
        self.reset()
        factory, replay = self._batches(X, self.batch_size)
        if not replay:
            for batch in factory():
                self.partial_fit(batch)
            self._check_fitted()
            return self
        gen = self._generator()
        seed = self._int_seed()
        m = self.n_components if self.init == "data" else self.init_size
        sample, offset = BottomK(m), 0
        fsum = fsq = None
        for batch in factory():
            keys = index_keys(torch.arange(offset, offset + batch.shape[0]), seed).to(batch.device)
            sample.update(keys, batch)
            offset += batch.shape[0]
            # float64 sums without a float64 copy of the batch (squares rounded to x's dtype).
            bs, bq = batch.sum(0, dtype=torch.float64), (batch * batch).sum(0, dtype=torch.float64)
            fsum = bs if fsum is None else fsum + bs
            fsq = bq if fsq is None else fsq + bq
        n = torch.tensor(float(offset), dtype=torch.float64, device=fsum.device)
        ddp.all_reduce_sum(fsum, fsq, n)
        sq_norms = fsq.sum()  # sum_i ||x_i||^2, the part of the inertia no pass changes
        var = (fsq / n - (fsum / n) ** 2).clamp_min(0.0)
        tol = self._tol_scale(var) * self.tol
        state = self._broadcast_init(self._init_from_sample(sample.rows, gen))
        k, p = self.n_components, state.shape[1]
        for it in range(self.max_iter):
            sums = torch.zeros(k, p, dtype=torch.float64, device=state.device)
            counts = torch.zeros(k, dtype=torch.float64, device=state.device)
            partial = torch.zeros((), dtype=torch.float64, device=state.device)
            for batch in factory():
                partial += self._accumulate(batch, state, sums, counts)
            ddp.all_reduce_sum(sums, counts, partial)
            new, empty = self._update(sums, counts)
            new = torch.where(empty[:, None], state, new.to(state.dtype))
            if bool(empty.any()):  # same decision on every rank: counts are all-reduced
                new = self._redraw(new, empty, self._candidates(factory(), state))
            shift = self._shift(state, new)
            state = new
            if shift <= tol:
                break
        self._set_state(state)
        self._buffers["sums_"], self._buffers["counts_"] = sums, counts
        self._buffers["n_iter_"] = torch.tensor(it + 1)
        self._buffers["inertia_"] = (partial + sq_norms).clamp_min(0.0)
        self._finish()
        return self

    def _tol_scale(self, var: torch.Tensor) -> float:
        return 1.0

    def partial_fit(self, batch: torch.Tensor, y: None = None) -> "_AssignUpdateLearner":
        """One mini-batch step (Sculley 2010): running per-cluster sums and counts; returns self."""
        x = self._check_batch(batch, "batch")
        if self._state().dim() != 2:
            state = self._broadcast_init(self._init_from_sample(x[torch.randperm(x.shape[0], generator=self._generator()).to(x.device)], self._generator()))
            k, p = state.shape
            self._buffers["sums_"] = torch.zeros(k, p, dtype=torch.float64, device=x.device)
            self._buffers["counts_"] = torch.zeros(k, dtype=torch.float64, device=x.device)
            self._buffers["n_iter_"] = torch.tensor(0)
            self._set_state(state)
        state = self._state()
        sums = torch.zeros_like(self.sums_)
        counts = torch.zeros_like(self.counts_)
        x = x.to(state.dtype)
        inertia = self._accumulate(x, state, sums, counts) + (x * x).sum(dtype=torch.float64)
        ddp.all_reduce_sum(sums, counts, inertia)
        self.sums_ += sums
        self.counts_ += counts
        new, empty = self._update(self.sums_, self.counts_)
        new = torch.where(empty[:, None], state, new.to(state.dtype))
        if bool(empty.any()):
            new = self._redraw(new, empty, self._candidates([x], state))
        self._set_state(new)
        self._buffers["n_iter_"] = self.n_iter_ + 1
        self._buffers["inertia_"] = inertia.clamp_min(0.0)
        self._finish()
        return self

    def _finish(self) -> None:
        pass

    def extra_repr(self) -> str:
        init = "tensor" if isinstance(self.init, torch.Tensor) else repr(self.init)
        return f"n_components={self.n_components}, init={init}, max_iter={self.max_iter}, tol={self.tol}"


class NormalizedKMeans(_AssignUpdateLearner):
    """K-means on whitened patches; the dictionary is the normalized centroids.

    Coates, Lee, Ng (AISTATS 2011), Section 3.2.1: ``components_ = c_j / ||c_j||``.
    Empty clusters are re-drawn from the samples farthest from their centre (scikit-learn's
    rule) with a counted :class:`~dlsr_torch.errors.NumericalWarning`.

    Args:
        n_components: K.
        init: ``"k-means++"`` (greedy, on a uniform ``init_size`` subsample), ``"data"``
            (K uniformly drawn samples, chunk-invariant) or a ``(K, P)`` tensor.
        max_iter: Lloyd passes (full data) for ``fit``.
        tol: stop when the total squared centre shift is ``<= tol * mean feature variance``
            (scikit-learn's convention).
        batch_size: rows per matmul when ``X`` is a tensor.
        init_size: subsample size for k-means++ (default ``10 K``).
        seed: int or ``torch.Generator``.

    Attributes (buffers):
        cluster_centers_: ``(K, P)`` raw centroids; components_: ``(K, P)`` unit-norm;
        counts_ ``(K,)``, sums_ ``(K, P)`` float64; n_iter_; inertia_ (sum of squared distances
        of the last pass or step).
    """

    _state_name = "cluster_centers_"
    _inits = ("k-means++", "data")

    def __init__(
        self,
        n_components: int = 300,
        init: str | torch.Tensor = "k-means++",
        max_iter: int = 100,
        tol: float = 1e-4,
        batch_size: int = 8192,
        init_size: int | None = None,
        seed: Seed = 0,
    ):
        super().__init__(n_components, init, max_iter, tol, batch_size, init_size, seed)
        self.register_buffer("cluster_centers_", torch.empty(0))

    def _assign(self, x, state):
        # argmin of ||c||^2 - 2 x c^T: ||x||^2 is added only where a distance is needed.
        best, labels = _distances_less_norm(x, state).min(dim=1)
        return labels, None, best

    def _update(self, sums, counts):
        empty = counts <= 0
        return sums / counts.clamp_min(1.0)[:, None], empty

    def _shift(self, old, new):
        return float(((new - old).double() ** 2).sum())

    def _tol_scale(self, var):
        return float(var.mean())

    def _finish(self) -> None:
        self._set_components(self.cluster_centers_)

    def predict(self, x: torch.Tensor) -> torch.Tensor:
        """Index ``(N,)`` of the nearest raw centroid of each row of ``x`` ``(N, P)``."""
        self._check_fitted()
        x = self._check_batch(x, "x")
        return kmeans_assign(x, self.cluster_centers_.to(x.dtype))[0]
