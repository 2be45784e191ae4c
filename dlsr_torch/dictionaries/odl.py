"""Online dictionary learning (Mairal, Bach, Ponce, Sapiro, "Online Learning for Matrix
Factorization and Sparse Coding", JMLR 11, 2010; ICML 2009).

Objective (empirical form): ``min_D (1/N) sum_i min_a 0.5 ||x_i - a D||^2 + psi(a)`` over ``D``
``(K, P)`` with rows in the unit ball, where ``psi`` is

- ``sparsity="l0"`` (ODL-0): ``||a||_0 <= gamma`` (``n_nonzero_coefs``), coded by OMP;
- ``sparsity="l1"`` (ODL-1): ``alpha ||a||_1`` (``alpha`` = lambda), coded by LARS-Lasso.

One step of Algorithm 1 on a mini-batch ``X_t`` ``(eta, P)`` with codes ``C_t`` ``(eta, K)``:

    A_t = beta_t A_{t-1} + (1/eta) C_t^T C_t            (K, K)
    B_t = beta_t B_{t-1} + (1/eta) C_t^T X_t            (K, P)  (the paper's B transposed)
    D_t = Algorithm 2 (D_{t-1}, A_t, B_t)

Down-weighting of the past (Section 3.4, "Scaling the past data" and "Mini-batch extension"):
by default (``rho=None``) the mini-batch rule ``beta_t = (theta + 1 - eta) / (theta + 1)``
with ``theta = t eta`` if ``t < eta`` else ``eta^2 + t - eta`` (also scikit-learn's
``MiniBatchDictionaryLearning``); with a float ``rho``, ``beta_t = (1 - 1/t)^rho`` (t counts
mini-batches, 1-based). The ``1/eta`` averaging does not change ``D`` (Algorithm 2 is invariant
to scaling A and B together); it keeps A's scale independent of the batch size.

Algorithm 2 (block-coordinate descent, one pass per step by default), for j = 1..K:

    u_j = d_j + (b_j - a_j D) / A_jj,     d_j = u_j / max(||u_j||, 1)

i.e. projection onto the unit ball. After the pass every row is renormalised to unit norm, the
project's dictionary convention: for an atom in use the constraint is active at the optimum
(norm 1) so this changes little, and it keeps coders' l1 penalties comparable across atoms.

Dead atoms (``A_jj <= 1e-12 max_k A_kk``: never used since they were drawn) are re-drawn from
random samples of the current batch, with a counted :class:`~dlsr_torch.errors.NumericalWarning`.

Distributed: the per-step sums ``C^T C``, ``C^T X`` and the batch size are all-reduced, so every
rank applies the step of the global mini-batch (the union of the ranks' batches); re-drawn atoms
come from rank 0 (broadcast).
"""

from __future__ import annotations

from typing import Callable, Iterable

import torch

from dlsr_torch.dictionaries import _distributed as ddp
from dlsr_torch.dictionaries.base import DictionaryLearner, Seed, draw_rows, normalize_rows
from dlsr_torch.errors import ConfigError, ShapeError, check_float

__all__ = ["OnlineDictionaryLearning", "ODL0", "ODL1", "odl_dictionary_update", "odl_beta", "odl_step"]

CodeFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]

# An atom whose A_jj is below this fraction of the largest is treated as unused (exactly zero in
# practice: OMP / LARS codes are exactly 0 on atoms they never select).
_DEAD_REL = 1e-12


def odl_beta(t: int, eta: int, rho: float | None = None) -> float:
    """Weight of the past statistics at step ``t`` (1-based) with mini-batch size ``eta``.

    ``rho=None``: Mairal et al. 2010, Section 3.4.3 (mini-batch extension); a float: Section 3.4.2,
    ``(1 - 1/t)^rho``.
    """
    if rho is not None:
        return (1.0 - 1.0 / t) ** rho
    theta = t * eta if t < eta else eta * eta + t - eta
    return (theta + 1.0 - eta) / (theta + 1.0)


def odl_dictionary_update(
    dictionary: torch.Tensor, A: torch.Tensor, B: torch.Tensor, n_iter: int = 1
) -> tuple[torch.Tensor, torch.Tensor]:
    """Algorithm 2 of Mairal et al. 2010 (block-coordinate descent over atoms), then unit rows.

    Args:
        dictionary: ``(K, P)`` current atoms.
        A: ``(K, K)`` sum of ``a a^T``.
        B: ``(K, P)`` sum of ``a x^T`` (rows: atoms).
        n_iter: passes over the atoms.

    Returns:
        the updated ``(K, P)`` dictionary with unit rows (dead atoms left as they were) and the
        ``(K,)`` bool mask of dead atoms (``A_jj ~ 0``).
    """
    d = dictionary.clone()
    diag = torch.diagonal(A)
    dead = diag <= _DEAD_REL * diag.max().clamp_min(torch.finfo(A.dtype).tiny)
    live = torch.nonzero(~dead).flatten().tolist()
    # Sequential by nature: atom j's update uses the atoms updated before it. The loop is
    # dispatch-bound (a (K,) @ (K, P) product per atom), so it works on pre-cut row views with
    # out= / in-place ops: the same arithmetic as u = d_j + (b_j - a_j D) / A_jj, half the calls.
    d_rows, a_rows, b_rows, a_diag = d.unbind(0), A.unbind(0), B.unbind(0), diag.unbind(0)
    dt = d.T
    u = torch.empty_like(d[0])
    for _ in range(n_iter):
        for j in live:
            torch.sub(b_rows[j], torch.mv(dt, a_rows[j]), out=u)
            u.div_(a_diag[j]).add_(d_rows[j])
            torch.div(u, u.norm().clamp_min_(1.0), out=d_rows[j])
    norms = d.norm(dim=1, keepdim=True)
    d = torch.where(norms > 0, d / norms.clamp_min(torch.finfo(d.dtype).tiny), dictionary)
    return d, dead


def odl_step(
    x: torch.Tensor,
    codes: torch.Tensor,
    dictionary: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    t: int,
    rho: float | None = None,
    n_iter: int = 1,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step of Algorithm 1 given the batch's codes (single process).

    Args:
        x: ``(eta, P)`` batch; codes: ``(eta, K)``; dictionary: ``(K, P)``;
        A: ``(K, K)``; B: ``(K, P)``; t: 1-based step; rho, n_iter: see the module.

    Returns:
        new dictionary ``(K, P)``, A, B, dead mask ``(K,)``.
    """
    eta = x.shape[0]
    beta = odl_beta(t, eta, rho)
    A = beta * A + codes.T @ codes / eta
    B = beta * B + codes.T @ x / eta
    d, dead = odl_dictionary_update(dictionary, A, B, n_iter)
    return d, A, B, dead


class OnlineDictionaryLearning(DictionaryLearner):
    """Mairal et al. (2010) online dictionary learning with OMP (l0) or LARS (l1) codes.

    Args:
        n_components: K (300 in Trottier et al.).
        sparsity: ``"l0"`` (ODL-0, OMP with ``n_nonzero_coefs``) or ``"l1"`` (ODL-1, LARS with
            ``alpha``).
        n_nonzero_coefs: gamma for ``"l0"`` (default 5).
        alpha: lambda for ``"l1"``: ``0.5 ||x - a D||^2 + alpha ||a||_1`` (SPAMS' ``lambda1``;
            default 0.1).
        batch_size: eta, samples per mini-batch when ``X`` is a tensor (an iterable's batches are
            used as they come).
        max_iter: passes (epochs) over a tensor or replayable iterable.
        max_steps: optional cap on the total number of mini-batch steps.
        rho: None for the mini-batch down-weighting rule, or the exponent of ``(1 - 1/t)^rho``.
        n_update_iter: passes of Algorithm 2 per step.
        shuffle: shuffle a tensor's rows each epoch (seeded).
        dict_init: optional ``(K, P)`` initial dictionary; default: K random data samples.
        code_fn: optional coder ``(x (N, P), D (K, P)) -> (N, K)`` replacing OMP / LARS.
        seed: int or ``torch.Generator``.

    Attributes (buffers):
        components_ ``(K, P)`` unit rows; A_ ``(K, K)``; B_ ``(K, P)``; n_steps_; n_redrawn_.
    """

    def __init__(
        self,
        n_components: int = 300,
        sparsity: str = "l1",
        n_nonzero_coefs: int = 5,
        alpha: float = 0.1,
        batch_size: int = 256,
        max_iter: int = 1,
        max_steps: int | None = None,
        rho: float | None = None,
        n_update_iter: int = 1,
        shuffle: bool = True,
        dict_init: torch.Tensor | None = None,
        code_fn: CodeFn | None = None,
        seed: Seed = 0,
    ):
        super().__init__(n_components, seed)
        if sparsity not in ("l0", "l1"):
            raise ConfigError(f"sparsity must be 'l0' (OMP) or 'l1' (LARS), got {sparsity!r}")
        if isinstance(n_nonzero_coefs, bool) or not isinstance(n_nonzero_coefs, int) or n_nonzero_coefs <= 0:
            raise ConfigError(f"n_nonzero_coefs must be a positive int, got {n_nonzero_coefs!r}")
        if not isinstance(alpha, (int, float)) or not alpha > 0:
            raise ConfigError(f"alpha must be a float > 0, got {alpha!r}")
        for name, v in (("batch_size", batch_size), ("max_iter", max_iter), ("n_update_iter", n_update_iter)):
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise ConfigError(f"{name} must be a positive int, got {v!r}")
        if max_steps is not None and (not isinstance(max_steps, int) or max_steps <= 0):
            raise ConfigError(f"max_steps must be a positive int or None, got {max_steps!r}")
        if rho is not None and (not isinstance(rho, (int, float)) or rho < 0):
            raise ConfigError(f"rho must be None or a float >= 0, got {rho!r}")
        if dict_init is not None:
            if not isinstance(dict_init, torch.Tensor) or dict_init.dim() != 2 or dict_init.shape[0] != n_components:
                got = tuple(dict_init.shape) if isinstance(dict_init, torch.Tensor) else type(dict_init).__name__
                raise ShapeError(f"dict_init must have shape (n_components={n_components}, P), got {got}")
            check_float(("dict_init", dict_init))
        if code_fn is not None and not callable(code_fn):
            raise ConfigError(f"code_fn must be callable (x, dictionary) -> codes, got {type(code_fn).__name__}")
        self.sparsity = sparsity
        self.n_nonzero_coefs = n_nonzero_coefs
        self.alpha = float(alpha)
        self.batch_size = batch_size
        self.max_iter = max_iter
        self.max_steps = max_steps
        self.rho = None if rho is None else float(rho)
        self.n_update_iter = n_update_iter
        self.shuffle = shuffle
        self.dict_init = dict_init
        self.code_fn = code_fn
        for name in ("A_", "B_", "n_steps_", "n_redrawn_"):
            self.register_buffer(name, torch.empty(0))

    def codes(self, x: torch.Tensor, dictionary: torch.Tensor | None = None) -> torch.Tensor:
        """Sparse codes ``(N, K)`` of ``x`` ``(N, P)`` against ``dictionary`` (default: learned)."""
        if dictionary is None:
            self._check_fitted()
            x = self._check_batch(x, "x")
            dictionary = self.components_.to(x.dtype)
        if self.code_fn is not None:
            return self.code_fn(x, dictionary)
        try:  # lazy: the coders live downstream of the dictionaries
            from dlsr_torch.coding import lasso_lars, omp
        except ImportError:  # coding/__init__ not exporting them (yet): use the modules
            from dlsr_torch.coding.lars import lasso_lars
            from dlsr_torch.coding.omp import omp

        if self.sparsity == "l0":
            return omp(x, dictionary, min(self.n_nonzero_coefs, dictionary.shape[0], dictionary.shape[1]))
        return lasso_lars(x, dictionary, self.alpha)

    def _initialise(self, x: torch.Tensor) -> None:
        k = self.n_components
        if self.dict_init is not None:
            if self.dict_init.shape[1] != x.shape[1]:
                raise ShapeError(f"dict_init has P={self.dict_init.shape[1]} but the data has P={x.shape[1]}")
            d = self.dict_init.to(device=x.device, dtype=x.dtype)
        else:
            d = draw_rows(x, k, self._generator())
        d = ddp.broadcast(normalize_rows(d).contiguous())
        self._set_components(d)
        self._buffers["A_"] = torch.zeros(k, k, dtype=x.dtype, device=x.device)
        self._buffers["B_"] = torch.zeros(k, x.shape[1], dtype=x.dtype, device=x.device)
        self._buffers["n_steps_"] = torch.tensor(0)
        self._buffers["n_redrawn_"] = torch.tensor(0)

    def partial_fit(self, batch: torch.Tensor, y: None = None) -> "OnlineDictionaryLearning":
        """One step of Algorithm 1 on ``batch`` ``(eta, P)``; returns self."""
        x = self._check_batch(batch, "batch")
        if self.components_.dim() != 2:
            self._initialise(x)
        d = self.components_
        x = x.to(device=d.device, dtype=d.dtype)
        c = self.codes(x, d)
        cc, cx = c.T @ c, c.T @ x
        eta = torch.tensor(float(x.shape[0]), dtype=torch.float64, device=x.device)  # on cc's device: all_reduce_sum joins them
        ddp.all_reduce_sum(cc, cx, eta)
        t = int(self.n_steps_) + 1
        n = float(eta)
        beta = odl_beta(t, int(round(n)), self.rho)
        self.A_.mul_(beta).add_(cc / n)
        self.B_.mul_(beta).add_(cx / n)
        d, dead = odl_dictionary_update(d, self.A_, self.B_, self.n_update_iter)
        n_dead = int(dead.sum())
        if n_dead:
            d = d.clone()
            d[dead] = normalize_rows(draw_rows(x, n_dead, self._generator()))
            d = ddp.broadcast(d.contiguous())
            self._warn_redrawn("dead atoms (A_jj ~ 0)", n_dead, self.n_components)
            self._buffers["n_redrawn_"] = self.n_redrawn_ + n_dead
        self._buffers["components_"] = d
        self._buffers["n_steps_"] = torch.tensor(t)
        return self

    def fit(self, X: torch.Tensor | Iterable[torch.Tensor], y: None = None) -> "OnlineDictionaryLearning":
        """Epochs of mini-batch steps over a tensor or an iterable of batches; returns self."""
        self.reset()
        if isinstance(X, torch.Tensor):
            self._check_batch(X)
            gen = self._generator()

            def factory():
                order = torch.randperm(X.shape[0], generator=gen).to(X.device) if self.shuffle else None
                for i in range(0, X.shape[0], self.batch_size):
                    yield X[i : i + self.batch_size] if order is None else X[order[i : i + self.batch_size]]

            replay = True
        else:
            factory, replay = self._batches(X, self.batch_size)
        steps = 0
        for _ in range(self.max_iter if replay else 1):
            for batch in factory():
                self.partial_fit(batch)
                steps += 1
                if self.max_steps is not None and steps >= self.max_steps:
                    return self
        self._check_fitted()
        return self

    def extra_repr(self) -> str:
        sp = f"n_nonzero_coefs={self.n_nonzero_coefs}" if self.sparsity == "l0" else f"alpha={self.alpha}"
        return f"n_components={self.n_components}, sparsity={self.sparsity!r}, {sp}, batch_size={self.batch_size}"


class ODL0(OnlineDictionaryLearning):
    """ODL-0: :class:`OnlineDictionaryLearning` with ``sparsity="l0"`` (OMP, gamma)."""

    #: passed to the base class here, not an option of this learner (dictionaries.check_learner_kwargs)
    _fixed_base_options = ("sparsity",)

    def __init__(self, n_components: int = 300, n_nonzero_coefs: int = 5, **kwargs):
        super().__init__(n_components, sparsity="l0", n_nonzero_coefs=n_nonzero_coefs, **kwargs)


class ODL1(OnlineDictionaryLearning):
    """ODL-1: :class:`OnlineDictionaryLearning` with ``sparsity="l1"`` (LARS-Lasso, lambda)."""

    #: passed to the base class here, not an option of this learner (dictionaries.check_learner_kwargs)
    _fixed_base_options = ("sparsity",)

    def __init__(self, n_components: int = 300, alpha: float = 0.1, **kwargs):
        super().__init__(n_components, sparsity="l1", alpha=alpha, **kwargs)
