"""Orthogonal matching pursuit, batched over samples (Batch-OMP with a progressive Cholesky).

Objective (Pati, Rezaiifar, Krishnaprasad 1993), for every sample ``x_n`` independently::

    min_w ‖x_n − w D‖²   subject to   ‖w‖₀ ≤ γ

solved greedily: pick the atom most correlated with the residual, refit the coefficients of all
chosen atoms by least squares, repeat γ times. The implementation is Batch-OMP (Rubinstein,
Zibulevsky, Elad 2008, "Efficient implementation of the K-SVD algorithm using Batch Orthogonal
Matching Pursuit"): it never forms a residual in pixel space but works from the correlations
``α⁰ = x Dᵀ`` and the Gram matrix ``G = D Dᵀ`` alone, with a Cholesky factor ``L Lᵀ = G_II`` of
the active Gram that grows by one row per step.

All samples advance one atom per step together. Per step, with ``k`` the new atom, the Cholesky
row is ``[w, l]`` with ``w = L⁻¹ G_I,k`` and ``l = sqrt(G_kk − ‖w‖²)``. The kernel keeps the
rows ``V = L⁻¹ G_I,:`` (γ × K per sample, the Gram-space images of the orthonormalised chosen
atoms), so that ``w`` is simply column ``k`` of ``V`` (a gather, no triangular solve), the new row
is ``v = (G_k,: − w V) / l``, and the residual correlations follow by a rank-one update
``α ← α − y v`` with ``y = α_k / l`` (the new entry of ``L⁻¹ α⁰_I``). After γ steps the
coefficients are ``c = L⁻ᵀ y`` (one back substitution). This is algebraically the Batch-OMP
recursion of Rubinstein et al. (their ``α = α⁰ − G_I (G_II)⁻¹ α⁰_I``) with the triangular solves
moved out of the loop; the squared residual norm drops by ``y²`` per step, which gives the ``tol``
stop for free. Under ``torch.compile`` the kernel is written without ``V``
(:func:`_omp_residual_kernel`): each step's residual correlations are recomputed from ``α⁰`` and
the chosen atoms' Gram rows inside the reduction that picks the next atom, so no ``(N, K)`` rows
are written per step.
"""

from __future__ import annotations

import warnings
from typing import Callable

import torch
from torch import nn

from dlsr_torch import _compile
from dlsr_torch._linalg import linear
from dlsr_torch.coding._checks import check_codes_input, check_gram_input, check_n_nonzero_coefs
from dlsr_torch.errors import ConfigError, NumericalWarning

__all__ = ["omp", "omp_gram", "OMP"]

#: Default number of samples coded together; the working set is ``chunk_size × γ × K`` values.
DEFAULT_CHUNK_SIZE = 2048


def _row_max(score: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``score.max(dim=1)``: each row's largest value and the first index of it, ``(N,)`` each.

    Traced by ``torch.compile`` (not by ``torch.export``) it is one or two plain reductions, which
    inductor vectorizes along the row, where its ``argmax`` runs element by element (2026-12-24,
    2 threads, (4096, 300) float32: 0.36 against 0.76 ms with two reductions):

    * float32: one ``amax`` over int64 keys, the value's bits in the high half (mapped so that
      signed-integer order is float order) and ``K - 1 - index`` in the low half, so the largest
      value wins and, among equal ones, the first index. A single reduction also lets inductor
      fuse the expression that makes ``score`` into it (OMP's residual correlations,
      :func:`_omp_residual_kernel`), where two reductions read it twice: that kernel took 0.38x the
      time (median of 12 in-process alternating pairs, 8,192 samples in 1,024-row blocks,
      K = 300, γ = 5, 2 threads, 2026-12-25). ``-0.0`` orders below ``+0.0`` (the callers pass
      absolute values).
    * other dtypes: the row maximum, then the smallest index whose entry equals it.

    The same index as ``max``, as ties resolve to the first; for finite rows only (the callers'
    inputs are checked finite), a row with a NaN still gives an index inside the row. Eagerly, and
    for ONNX, ``max``: the keys or the mask and second pass would cost 2.8x there."""
    if not torch.compiler.is_compiling() or torch.compiler.is_exporting():
        return score.max(dim=1)
    k = score.shape[1]
    idx = torch.arange(k, device=score.device)
    if score.dtype == torch.float32:
        bits = score.view(torch.int32)
        bits = bits ^ ((bits >> 31) & 0x7FFFFFFF)  # negative floats: their magnitude bits flipped
        best = ((bits.to(torch.int64) << 32) | (k - 1 - idx)).amax(dim=1)
        top = (best >> 32).to(torch.int32)
        top = top ^ ((top >> 31) & 0x7FFFFFFF)
        return top.view(torch.float32), (k - 1) - (best & 0xFFFFFFFF)
    top = score.amax(dim=1, keepdim=True)
    return top.squeeze(1), torch.where(score == top, idx, k).amin(dim=1).clamp_max(k - 1)


def _step_stops(a_abs: torch.Tensor, alpha0_sq: torch.Tensor, l_sq: torch.Tensor, g_kk: torch.Tensor, res_sq: torch.Tensor | None,
                tol: float | None, active: torch.Tensor, dependent: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step's stop rules, the same in both kernels: a sample stops when its largest residual
    correlation fell to ``sqrt(eps)`` of its first one (``|a_k|² <= eps |a_0|²``) or its squared
    residual norm to ``tol``, and stops as dependent when the new atom's squared distance to the
    span of the chosen ones, ``G_kk − ‖w‖² = l²``, is below ``eps G_kk``. Returns the new
    ``active`` and ``dependent`` masks ``(N,)`` and ``l`` (1 where a sample stopped)."""
    eps = torch.finfo(l_sq.dtype).eps
    done = a_abs.square() <= eps * alpha0_sq
    if res_sq is not None and tol is not None:
        done = done | (res_sq <= tol)
    dep = (l_sq <= eps * g_kk) & ~done
    dependent = dependent | (dep & active)
    active = active & ~done & ~dep
    return active, dependent, torch.sqrt(torch.where(active, l_sq, torch.ones_like(l_sq)))


def _omp_kernel(
    alpha: torch.Tensor,
    gram_rows: Callable[[torch.Tensor, torch.Tensor | None], torch.Tensor],
    n_steps: int,
    *,
    norms_sq: torch.Tensor | None = None,
    tol: float | None = None,
    early_exit: bool = True,
    buffer: torch.Tensor | None = None,
    proj_sq: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Run ``n_steps`` Batch-OMP steps on a block of samples (no input checks).

    Written with ops that export to ONNX (argmax, gather, elementwise, small matmuls) and without
    data-dependent control flow unless ``early_exit`` (which only skips steps once every sample
    has stopped, so it does not change the result).

    Args:
        alpha: ``(N, K)`` correlations ``x Dᵀ``; not modified.
        gram_rows: ``gram_rows(k, out)`` maps atom indices ``(N,)`` to the rows ``G_k,:``
            ``(N, K)`` of each sample's Gram matrix (``G[k]`` for plain OMP, ``(D_k ⊙ m_n) Dᵀ``
            for masked OMP), written into ``out`` when it is a tensor; the result is modified.
        n_steps: γ.
        norms_sq: ``(N,)`` squared norms ``‖x‖²``, needed with ``tol``.
        tol: stop a sample once its squared residual norm is ``<= tol``.
        early_exit: leave the loop when every sample has stopped; also selects the fast path
            that writes V into ``buffer`` instead of a list of fresh tensors.
        buffer: ``(γ, ≥N, K)`` scratch reused across chunks (fresh memory costs page faults).
        proj_sq: ``(N, K)`` squared atom norms ``G_kk`` to select by ORMP (largest decrease of
            the residual, ``α_k² / ‖P⊥ d_k‖²``) instead of OMP (largest ``|α_k|``); modified.

    Returns:
        ``(index, coef, n_dependent, n_steps_done)``: atom indices ``(N, γ)`` and coefficients
        ``(N, γ)`` (zero where a sample stopped early), the number of samples stopped by a
        linearly dependent atom (0-dim tensor) and the number of steps run (0-dim tensor).
    """
    n = alpha.shape[0]
    eps = torch.finfo(alpha.dtype).eps
    alpha = alpha.clone()
    # A sample whose largest residual correlation fell to sqrt(eps) of its first one (squares
    # are compared: |a_k|² <= eps |a_0|²; 3.4e-4 in float32, 1.5e-8 in float64) is
    # represented exactly; picking another atom would only fit round-off (scikit-learn stops on
    # the same condition, in absolute terms). The residual correlations of the chosen atoms are
    # zero up to round-off (the residual is orthogonal to them), so they are never picked again
    # before this stop triggers; no "already selected" mask is needed.
    alpha0_sq = alpha.abs().amax(dim=1).square()
    gram_diag = proj_sq.clone() if proj_sq is not None else None
    active = torch.ones(n, dtype=torch.bool, device=alpha.device)
    res_sq = norms_sq.clone() if norms_sq is not None else None
    dependent = torch.zeros(n, dtype=torch.bool, device=alpha.device)
    # V = L⁻¹ G_I,: one (N, K) row per step. The fast path writes the rows into one buffer
    # (no allocation per step); the ONNX path (early_exit=False) keeps a list of fresh tensors.
    rows_v: torch.Tensor | list[torch.Tensor]
    if early_exit:
        if buffer is None:
            buffer = alpha.new_empty(n_steps, n, alpha.shape[1])
        rows_v = buffer[:, :n]
    else:
        rows_v = []
    rows_l: list[torch.Tensor] = []  # Cholesky rows [w, l] as (N, step+1)
    ys: list[torch.Tensor] = []  # y = L⁻¹ α⁰_I, one (N,) entry per step
    index: list[torch.Tensor] = []
    zero = torch.zeros((), dtype=alpha.dtype, device=alpha.device)
    steps_done = 0
    for step in range(n_steps):
        if proj_sq is None:
            a_abs, k = _row_max(alpha.abs())
            k1 = k.unsqueeze(1)
            alpha_k = alpha.gather(1, k1).squeeze(1)
        else:
            # ‖P⊥ d_k‖² ~ 0 for chosen and dependent atoms: never pick those.
            gain = torch.where(proj_sq > eps * gram_diag, alpha.square() / proj_sq, zero)
            k = gain.argmax(dim=1)
            k1 = k.unsqueeze(1)
            alpha_k = alpha.gather(1, k1).squeeze(1)
            a_abs = alpha_k.abs()
        v = gram_rows(k, rows_v[step] if early_exit else None)  # G_k,: (N, K), finished in place
        g_kk = v.gather(1, k1).squeeze(1)
        w_cols = [rows_v[j].gather(1, k1) for j in range(step)]  # w = column k of V, (N, 1) each
        l_sq = g_kk
        for w_j in w_cols:
            l_sq = l_sq - w_j.squeeze(1).square()
        active, dependent, l = _step_stops(a_abs, alpha0_sq, l_sq, g_kk, res_sq, tol, active, dependent)
        # inv_l = 0 on stopped samples zeroes their new V row and y at no extra pass.
        inv_l = torch.where(active, 1.0 / l, zero).unsqueeze(1)
        w_cols = [torch.where(active.unsqueeze(1), w_j, zero) for w_j in w_cols]
        for j, w_j in enumerate(w_cols):
            v = v.addcmul_(rows_v[j], w_j, value=-1.0)
        v = v.mul_(inv_l)
        y = alpha_k.unsqueeze(1) * inv_l
        alpha = alpha.addcmul_(v, y, value=-1.0)
        if proj_sq is not None:
            proj_sq = proj_sq.addcmul_(v, v, value=-1.0)
        if res_sq is not None:
            res_sq = res_sq - y.squeeze(1).square()
        if not early_exit:
            rows_v.append(v)  # type: ignore[union-attr]
        rows_l.append(torch.cat(w_cols + [l.unsqueeze(1)], dim=1))
        ys.append(y.squeeze(1))
        index.append(k)
        steps_done = step + 1
        if early_exit and not bool(active.any()):
            break
    coef = _back_substitute(rows_l, ys)
    return (
        torch.stack(index, dim=1),
        coef,
        dependent.sum(),
        torch.tensor(steps_done),
    )


def _omp_residual_kernel(
    alpha: torch.Tensor,
    gram: torch.Tensor,
    n_steps: int,
    *,
    norms_sq: torch.Tensor | None = None,
    tol: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`_omp_kernel`'s export form for a shared Gram, written for ``torch.compile``: the same
    steps, stops and results (to rounding), without the rows ``V``.

    Each step's residual correlations are recomputed from the correlations and the chosen atoms'
    Gram rows, ``α = α⁰ − Σ_i c_i G_{k_i,:}`` with the current coefficients ``c`` (Rubinstein,
    Zibulevsky, Elad 2008, the form before their rank-one rewrite), inside the argmax that reads
    them: inductor fuses that sum into the reduction's loop, so no ``(N, K)`` tensor is written
    per step, and the Gram (``K x K``) stays in cache. ``w = L⁻¹ G_I,k`` is then a forward
    substitution over at most γ entries, and ``c = L⁻ᵀ y`` a back substitution after every step.
    Compiled, against :func:`_omp_kernel`'s export form compiled (2026-12-25, 2 threads, in-process
    alternating runs on a noisy host, ODL-0-N's dictionary, K = 300, γ = 5): :func:`omp` on 8,192
    samples in chunks of 2,048 took a median 0.79x the time (8 pairs), and fast detections of 4
    Cornell images, whose OMP runs on 1,024-row blocks, 0.92x (10 pairs, 9 of them below 1), with
    the same top-5 rectangles; with the atom pick as one reduction (:func:`_row_max`), 0.94x
    again (8 pairs, the same scores) and :func:`omp`'s codes 0.59x (12 pairs, against the
    rank-one kernel's). Eagerly each step would write ``j + 1`` fresh ``(N, K)`` tensors, so the
    eager paths keep :func:`_omp_kernel`.

    Args:
        alpha: ``(N, K)`` correlations ``x Dᵀ``; not modified.
        gram: ``(K, K)`` the Gram matrix ``D Dᵀ``.
        n_steps: γ.
        norms_sq, tol: as :func:`_omp_kernel` (the ``tol`` stop needs ``norms_sq``).

    Returns:
        ``(index, coef, n_dependent)`` as :func:`_omp_kernel`: atom indices and coefficients
        ``(N, γ)`` (zero after a sample stopped) and the count of samples stopped by a linearly
        dependent atom (0-dim).
    """
    n = alpha.shape[0]
    zero = torch.zeros((), dtype=alpha.dtype, device=alpha.device)
    alpha0_sq = alpha.abs().amax(dim=1).square()
    active = torch.ones(n, dtype=torch.bool, device=alpha.device)
    dependent = torch.zeros(n, dtype=torch.bool, device=alpha.device)
    res_sq = norms_sq.clone() if norms_sq is not None else None
    index: list[torch.Tensor] = []
    rows_l: list[torch.Tensor] = []  # Cholesky rows [w, l] as (N, step + 1)
    ys: list[torch.Tensor] = []  # y = L⁻¹ α⁰_I
    coef: list[torch.Tensor] = []  # c = L⁻ᵀ y after the latest step
    for step in range(n_steps):
        resid = alpha
        for i in range(step):  # fused into the reductions below: never written out
            resid = resid - gram[index[i]] * coef[i].unsqueeze(1)
        a_abs, k = _row_max(resid.abs())
        g_kk = gram[k, k]
        # w = L⁻¹ G_I,k by forward substitution (a stopped step's row is [0 .. 0, 1])
        w: list[torch.Tensor] = []
        for i in range(step):
            acc = gram[index[i], k]
            for m in range(i):
                acc = acc - rows_l[i][:, m] * w[m]
            w.append(acc / rows_l[i][:, i])
        l_sq = g_kk
        for w_i in w:
            l_sq = l_sq - w_i.square()
        active, dependent, l = _step_stops(a_abs, alpha0_sq, l_sq, g_kk, res_sq, tol, active, dependent)
        w = [torch.where(active, w_i, zero) for w_i in w]
        # the new entry of L⁻¹ α⁰_I (α_k / l of the rank-one form); 0 once a sample has stopped
        acc = alpha.gather(1, k.unsqueeze(1)).squeeze(1)
        for i in range(step):
            acc = acc - w[i] * ys[i]
        y = torch.where(active, acc / l, zero)
        if res_sq is not None:
            res_sq = res_sq - y.square()
        rows_l.append(torch.stack(w + [l], dim=1))
        ys.append(y)
        index.append(k)
        coef = list(_back_substitute(rows_l, ys).unbind(1))
    return torch.stack(index, dim=1), torch.stack(coef, dim=1), dependent.sum()


def _back_substitute(rows_l: list[torch.Tensor], ys: list[torch.Tensor]) -> torch.Tensor:
    """Solve ``Lᵀ c = y`` for lower-triangular ``L`` given by its rows; batched over samples.

    Written with elementwise ops so that it exports to ONNX and runs inside an unrolled network.

    Args:
        rows_l: γ tensors; entry ``i`` is row ``i`` of ``L``, shape ``(N, i + 1)``.
        ys: γ tensors ``(N,)``, the right-hand side.

    Returns:
        ``(N, γ)`` solution ``c``.
    """
    gamma = len(ys)
    coef: list[torch.Tensor] = [ys[0]] * gamma
    for j in range(gamma - 1, -1, -1):
        acc = ys[j]
        for i in range(j + 1, gamma):
            acc = acc - rows_l[i][:, j] * coef[i]
        coef[j] = acc / rows_l[j][:, j]
    return torch.stack(coef, dim=1)


def _warn_dependent(n_dependent: int, n_total: int) -> None:
    if n_dependent:
        warnings.warn(
            f"OMP stopped early for {n_dependent} of {n_total} samples: the next atom was linearly "
            "dependent on the chosen ones (their codes have fewer than n_nonzero_coefs entries)",
            NumericalWarning,
            stacklevel=3,
        )


def _check_tol(tol: float | None) -> None:
    if tol is not None and (not isinstance(tol, (int, float)) or isinstance(tol, bool) or tol < 0):
        raise ConfigError(f"tol must be a float >= 0 (a squared residual norm) or None, got {tol!r}")


def _check_selection(selection: str) -> bool:
    """Return True for ORMP, False for OMP."""
    if selection not in ("omp", "ormp"):
        raise ConfigError(f"selection must be 'omp' (Pati 1993, scikit-learn) or 'ormp' (SPAMS's forward selection), got {selection!r}")
    return selection == "ormp"


def _check_chunk_size(chunk_size: int | None) -> int:
    if chunk_size is None:
        return DEFAULT_CHUNK_SIZE
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise ConfigError(f"chunk_size must be a positive int or None, got {chunk_size!r}")
    return chunk_size


def _gram_rows(gram: torch.Tensor) -> Callable[[torch.Tensor, torch.Tensor | None], torch.Tensor]:
    """Rows of a shared Gram matrix: ``G[k]`` ``(N, K)`` for atom indices ``k`` ``(N,)``."""

    def rows(k: torch.Tensor, out: torch.Tensor | None) -> torch.Tensor:
        if out is None:
            return gram.index_select(0, k)
        return torch.index_select(gram, 0, k, out=out)

    return rows


def _omp_codes(alpha: torch.Tensor, gram: torch.Tensor, n_steps: int, norms_sq: torch.Tensor | None, tol: float | None,
               proj_sq: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(index, coef, n_dependent)`` with a shared Gram, every step run and no data-dependent
    branch: what ``torch.compile`` traces whole. OMP runs :func:`_omp_residual_kernel`, ORMP
    (``proj_sq``, whose gains need the rows ``V``) :func:`_omp_kernel`'s export form."""
    if proj_sq is None:
        return _omp_residual_kernel(alpha, gram, n_steps, norms_sq=norms_sq, tol=tol)
    index, coef, dep, _ = _omp_kernel(alpha, _gram_rows(gram), n_steps, norms_sq=norms_sq, tol=tol, early_exit=False, proj_sq=proj_sq)
    return index, coef, dep


def _chunk_codes(alpha, gram, n_steps, norms_sq, tol, buffer, proj_sq, compiled: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One chunk's ``(index, coef, n_dependent)``: through the compiled kernel
    (:func:`_omp_codes`, :func:`dlsr_torch._compile.compiled`) when ``compiled``, else the eager
    one into ``buffer``. A chunk of fewer than 2 rows runs eagerly (torch.compile specializes
    sizes 0 and 1), and so does every chunk once compiling has failed (warned once)."""
    fn = _compile.compiled("omp_codes", _omp_codes) if compiled and alpha.shape[0] >= _compile.MIN_ROWS else None
    if fn is not None:
        try:
            return fn(alpha, gram, n_steps, norms_sq, tol, proj_sq)
        except Exception as err:  # noqa: BLE001 - no working compiler: warn once, then eager
            _compile.failed(err, "batched OMP", stacklevel=3)  # the warning names omp()'s caller
            if proj_sq is not None:  # the failed call may have run some steps on it
                proj_sq = gram.diagonal().expand(alpha.shape[0], -1).clone()
    index, coef, dep, _ = _omp_kernel(alpha, _gram_rows(gram), n_steps, norms_sq=norms_sq, tol=tol, buffer=buffer, proj_sq=proj_sq)
    return index, coef, dep


def _scatter_codes(index: torch.Tensor, coef: torch.Tensor, n_atoms: int) -> torch.Tensor:
    codes = coef.new_zeros(coef.shape[0], n_atoms)
    return codes.scatter_add_(1, index, coef)


def omp_gram(
    correlations: torch.Tensor,
    gram: torch.Tensor,
    n_nonzero_coefs: int,
    norms_sq: torch.Tensor | None = None,
    *,
    tol: float | None = None,
    chunk_size: int | None = None,
    selection: str = "omp",
    compile: bool | None = None,
) -> torch.Tensor:
    """Batch-OMP from the correlations ``α⁰ = x Dᵀ`` and the Gram matrix ``G = D Dᵀ`` only.

    Same objective and algorithm as :func:`omp` (Rubinstein, Zibulevsky, Elad 2008); useful when
    the correlations come from elsewhere, e.g. a convolution of an image with the dictionary.

    Args:
        correlations: ``(N, K)`` correlations ``x Dᵀ``, float32 or float64.
        gram: ``(K, K)`` Gram matrix ``D Dᵀ``, same dtype and device.
        n_nonzero_coefs: γ, the largest number of non-zero coefficients per sample, ``1 <= γ <= K``.
        norms_sq: ``(N,)`` squared norms ``‖x‖²``; required with ``tol``.
        tol: stop a sample once its squared residual norm ``‖x − w D‖²`` is ``<= tol``
            (scikit-learn's and SPAMS's convention); γ still caps the number of atoms.
        chunk_size: samples coded together (memory ``chunk_size × γ × K``); default 2048.
        selection: ``"omp"`` (default): pick the atom most correlated with the residual,
            ``argmax |α_k|`` (Pati 1993; scikit-learn's ``orthogonal_mp``). ``"ormp"``: pick the
            atom whose addition lowers the residual most, ``argmax α_k² / ‖P⊥ d_k‖²`` (order
            recursive MP / forward selection, which is what SPAMS's ``spams.omp`` computes).
        compile: run each chunk through ``torch.compile`` of the kernel (its export form, every
            step fused; :mod:`dlsr_torch._compile`): the same codes to float rounding, faster
            (BENCHMARKS.md, "core: sparse coding throughput"), but the first call of a process
            compiles (seconds). None (default): for CPU tensors, inside
            :func:`~dlsr_torch._compile.compiling` (the exact detector runs in it) that
            context's choice, else on when the environment sets ``DLSR_COMPILE=1``; off on
            other devices. A failing compile warns once and runs eagerly.

    Returns:
        ``(N, K)`` codes, at most γ non-zeros per row, dtype of ``correlations``.

    Raises:
        ShapeError, DTypeError, DeviceError: bad tensors (see :func:`check_gram_input`).
        ConfigError: γ out of range, negative ``tol``, ``tol`` without ``norms_sq``, bad ``chunk_size``
            or ``compile``.

    Warns:
        NumericalWarning: with the count of samples that stopped early on a linearly dependent atom.
    """
    check_gram_input(correlations, gram, norms_sq)
    check_n_nonzero_coefs(n_nonzero_coefs, gram.shape[0])
    _check_tol(tol)
    if tol is not None and norms_sq is None:
        raise ConfigError("tol needs norms_sq (the squared norms ‖x‖² of the samples) in omp_gram")
    chunk = _check_chunk_size(chunk_size)
    ormp = _check_selection(selection)
    return _omp_gram_chunks(correlations, gram, n_nonzero_coefs, norms_sq, tol, chunk, ormp, _compile.resolve(compile, gram.device))


def _omp_gram_chunks(correlations, gram, n_nonzero_coefs, norms_sq, tol, chunk, ormp, compiled=False) -> torch.Tensor:
    n, k_atoms = correlations.shape
    out = correlations.new_zeros(n, k_atoms)
    buffer = correlations.new_empty(n_nonzero_coefs, min(chunk, n), k_atoms)
    n_dependent = 0
    for start in range(0, n, chunk):
        sl = slice(start, start + chunk)
        index, coef, dep = _chunk_codes(
            correlations[sl], gram, n_nonzero_coefs, None if norms_sq is None else norms_sq[sl], tol, buffer,
            gram.diagonal().expand(correlations[sl].shape[0], -1).clone() if ormp else None, compiled,
        )
        out[sl].scatter_add_(1, index, coef)
        n_dependent += int(dep)
    _warn_dependent(n_dependent, n)
    return out


def omp(
    x: torch.Tensor,
    dictionary: torch.Tensor,
    n_nonzero_coefs: int,
    *,
    tol: float | None = None,
    chunk_size: int | None = None,
    selection: str = "omp",
    compile: bool | None = None,
) -> torch.Tensor:
    """Orthogonal matching pursuit of every patch against the dictionary (Batch-OMP).

    Objective (Pati et al. 1993), per sample: ``min_w ‖x_n − w D‖²`` s.t. ``‖w‖₀ ≤ γ``, solved
    greedily by Batch-OMP (Rubinstein, Zibulevsky, Elad 2008) with ``G = D Dᵀ`` computed once and a
    progressive Cholesky; see the module docstring. A sample stops early when its residual is
    zero (to round-off), when its squared residual norm reaches ``tol``, or when the next atom
    would be linearly dependent on the chosen ones (counted in a :class:`NumericalWarning`).
    Atoms need not have unit norm, but selection is by raw correlation ``|r d_kᵀ|``, as in
    scikit-learn and SPAMS, so unit-norm rows are what makes it the textbook OMP.

    Args:
        x: ``(N, P)`` patches, float32 or float64.
        dictionary: ``(K, P)`` atoms as rows (unit norm), same dtype and device as ``x``.
        n_nonzero_coefs: γ, the largest number of non-zero coefficients, ``1 <= γ <= min(K, P)``.
        tol: optional stop on the squared residual norm ``‖x_n − w D‖² <= tol`` (scikit-learn's
            and SPAMS's convention); γ still caps the number of atoms.
        chunk_size: samples coded together (memory ``chunk_size × γ × K``); default 2048.
        selection: ``"omp"`` (default): pick the atom most correlated with the residual,
            ``argmax |α_k|`` (Pati 1993; scikit-learn's ``orthogonal_mp``). ``"ormp"``: pick the
            atom whose addition lowers the residual most, ``argmax α_k² / ‖P⊥ d_k‖²`` (order
            recursive MP / forward selection, which is what SPAMS's ``spams.omp`` computes).
        compile: run each chunk through ``torch.compile`` of the kernel (its export form, every
            step fused; :mod:`dlsr_torch._compile`): the same codes to float rounding, faster
            (BENCHMARKS.md, "core: sparse coding throughput"), but the first call of a process
            compiles (seconds). None (default): for CPU tensors, inside
            :func:`~dlsr_torch._compile.compiling` (the exact detector runs in it) that
            context's choice, else on when the environment sets ``DLSR_COMPILE=1``; off on
            other devices. A failing compile warns once and runs eagerly.

    Returns:
        ``(N, K)`` codes with at most γ non-zeros per row, dtype of ``x``.

    Raises:
        ShapeError: ``x`` not ``(N, P)``, ``dictionary`` not ``(K, P)`` with the same ``P``.
        DTypeError: not float32/float64, or mixed dtypes.
        DeviceError: ``x`` and ``dictionary`` on different devices.
        ConfigError: γ not an int in ``[1, min(K, P)]``, negative ``tol``, bad ``chunk_size``,
            ``selection`` or ``compile``.

    Warns:
        NumericalWarning: with the count of samples that stopped early on a linearly dependent atom.

    Example:
        >>> d = torch.nn.functional.normalize(torch.randn(300, 288, dtype=torch.float64), dim=1)
        >>> codes = omp(torch.randn(10, 288, dtype=torch.float64), d, 5)
        >>> codes.shape, int((codes != 0).sum(1).max())
        (torch.Size([10, 300]), 5)
    """
    check_codes_input(x, dictionary)
    check_n_nonzero_coefs(n_nonzero_coefs, dictionary.shape[0], dictionary.shape[1])
    _check_tol(tol)
    chunk = _check_chunk_size(chunk_size)
    ormp = _check_selection(selection)
    compiled = _compile.resolve(compile, x.device)
    gram = dictionary @ dictionary.T
    n, k_atoms = x.shape[0], dictionary.shape[0]
    out = x.new_zeros(n, k_atoms)
    buffer = x.new_empty(n_nonzero_coefs, min(chunk, n), k_atoms)
    n_dependent = 0
    for start in range(0, n, chunk):
        xs = x[start : start + chunk]
        norms_sq = xs.square().sum(dim=1) if tol is not None else None
        index, coef, dep = _chunk_codes(
            linear(xs, dictionary), gram, n_nonzero_coefs, norms_sq, tol, buffer,
            gram.diagonal().expand(xs.shape[0], -1).clone() if ormp else None, compiled,
        )
        out[start : start + chunk].scatter_add_(1, index, coef)
        n_dependent += int(dep)
    _warn_dependent(n_dependent, n)
    return out


class OMP(nn.Module):
    """Orthogonal matching pursuit as a module: ``forward(x, dictionary)`` is :func:`omp`.

    Args:
        n_nonzero_coefs: γ, the largest number of non-zero coefficients per sample.
        tol: optional squared-residual-norm stop, see :func:`omp`.
        chunk_size: samples coded together, see :func:`omp`.
        selection: ``"omp"`` or ``"ormp"``, see :func:`omp`.
    """

    def __init__(
        self, n_nonzero_coefs: int, *, tol: float | None = None, chunk_size: int | None = None, selection: str = "omp"
    ):
        super().__init__()
        if isinstance(n_nonzero_coefs, bool) or not isinstance(n_nonzero_coefs, int) or n_nonzero_coefs < 1:
            raise ConfigError(f"n_nonzero_coefs must be a positive int, got {n_nonzero_coefs!r}")
        _check_tol(tol)
        _check_chunk_size(chunk_size)
        _check_selection(selection)
        self.n_nonzero_coefs = n_nonzero_coefs
        self.tol = tol
        self.chunk_size = chunk_size
        self.selection = selection

    def forward(self, x: torch.Tensor, dictionary: torch.Tensor) -> torch.Tensor:
        """Code ``x (N, P)`` against ``dictionary (K, P)``; returns ``(N, K)``."""
        return omp(x, dictionary, self.n_nonzero_coefs, tol=self.tol, chunk_size=self.chunk_size, selection=self.selection)

    def extra_repr(self) -> str:
        return (
            f"n_nonzero_coefs={self.n_nonzero_coefs}, tol={self.tol}, chunk_size={self.chunk_size}, "
            f"selection={self.selection!r}"
        )
