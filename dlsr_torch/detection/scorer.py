r"""Per-position quadrant scores: the fast detector's model, one ``nn.Module`` that exports.

:class:`~dlsr_torch.detection.fast.FastDetector` samples each ``(θ, L)`` map on a lattice
(``grid_sample``) and sums per-position scores over candidate windows (summed-area tables);
between the two, every map position ``(i, j)`` gets four quadrant scores from the ``p x p``
block of samples whose top-left sample is ``(i, j)``:

1. invalid samples are set to the standardizer's channel mean ``μ_c`` (they standardize to 0,
   exactly as masked entries of the exact pipeline do);
2. the folded conv (:func:`~dlsr_torch.detection.folding.whitened_conv`) gives the correlations
   ``a = y Dᵀ`` of the whitened patch ``y`` with the ``K`` atoms (and, for KMT and the generic
   path, ``y`` itself from :func:`~dlsr_torch.detection.folding.whitening_conv`);
3. the coder: ST ``w = sign(a) max(|a| - τ, 0)`` (Coates & Ng 2011); KMT
   ``w_k = max(0, mean(z) - z_k)``, ``z_k = sqrt(‖y‖² - 2 a_k + ‖d_k‖²)`` (Coates, Lee, Ng 2011);
   OMP by :func:`~dlsr_torch.coding.unrolled_omp` from ``a`` and the Gram ``D Dᵀ``
   (Rubinstein et al. 2008); LARS, masked LARS and masked OMP by the library coder on every
   position's whitened patch (and entry mask): the *generic path*;
4. the polarity split ``[max(w, 0), max(-w, 0)]`` and the SVM folded into per-quadrant weights
   (:func:`~dlsr_torch.detection.folding.svm_quadrant_weights`): ``s_q = ω_q · split(w)``;
5. ``s_q`` times the any-valid map: a patch with no valid sample contributes nothing, as the
   exact pooling skips such patches.

For a model with a ``patch_norm`` (each standardized patch normalized per channel over its
valid entries, :func:`dlsr_torch.patches.normalize_patches`) the folded conv holds the centring
``Π`` (:func:`~dlsr_torch.detection.folding.folded_affine`). With ``"center"`` that is exact on
patches whose samples are all valid; a patch with ``0 < n < p²`` valid samples needs the mean
``ν`` over its ``n`` valid samples (per channel, of the centred samples ``x̃ = x - μ``), and its
output is the conv's minus ``Σ_c ν_c · (W_c ⋆ valid)`` (``W_c`` the weights of channel ``c``,
correlated with the validity map). ``"standardize"`` also divides channel ``c`` of each patch by
``s_c = sqrt(v_c / σ_c² + ε)`` (``v_c`` the variance of its valid samples, ``σ_c`` the global
standard deviation): the output is ``Σ_c ((W_c ⋆ x̃) - ν_c (W_c ⋆ valid)) / s_c`` plus the bias.
``forward`` computes these with per-channel convs and box means (the correction vanishes where
all samples are valid); :meth:`QuadrantScoreNet.score_positions` rebuilds the rows of the
partial patches as the normalized patch ``valid ⊙ (x̃ - ν) / s`` before its matmul, and with
``"standardize"`` divides the gathered rows of the others by their ``s``
(:func:`standardized_rows`).

The ST, KMT and OMP paths use convs, elementwise ops, max-pooling, argmax and gathers only, with
no data-dependent control flow, so :class:`QuadrantScoreNet` exports to ONNX as it is
(:func:`dlsr_torch.export.export_onnx`); the generic path calls iterative solvers and does not.

Symbols: B blocks, C channels, p patch side, P = C p², K atoms, H x W samples per block, and
``h = H - p + 1``, ``w = W - p + 1`` positions.
"""

from __future__ import annotations

import contextlib
import functools
from typing import Any, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from dlsr_torch import _compile
from dlsr_torch._compile import COMPILE_MIN_IMAGES, compile_enabled, default_compile  # noqa: F401 - the detectors' switch, from here too
from dlsr_torch._linalg import float32_matmul, linear
from dlsr_torch.channels.rgbd import BT601
from dlsr_torch.coding.natural import Coder
from dlsr_torch.detection.integral import box_count, box_sum, integral_image
from dlsr_torch.errors import ConfigError, DTypeError, check_float, check_same_device, check_shape
from dlsr_torch.patches.standardize import check_patch_norm

__all__ = ["EXPORTABLE_CODERS", "PRECISIONS", "QuadrantScoreNet", "kmeans_triangle_maps", "matmul_precision", "quadrant_scores"]

#: coders whose per-position path is a fixed graph of standard ops (ONNX-exportable)
EXPORTABLE_CODERS = ("st", "kmt", "omp")

#: row counts of the matmul path's chunks are rounded up to a multiple of this
_ROW_QUANTUM = 128

#: precisions of the folded matmul of :meth:`QuadrantScoreNet.score_positions`
PRECISIONS = ("auto", "float32", "bf16x3", "mixed", "bf16")

#: bfloat16 terms of each row entry per precision: bf16x3's ``[hi, hi, lo]``, bf16's ``hi``;
#: precisions not listed multiply rows in their own dtype
_BF16_TERMS = {"bf16x3": 3, "bf16": 1}


def bf16_terms(precision: str) -> int:
    """How many bfloat16 terms each row entry of :meth:`QuadrantScoreNet.score_positions`'s
    matmul has for ``precision``: 3 (``"bf16x3"``), 1 (``"bf16"``) or 0 (rows in their dtype)."""
    return _BF16_TERMS.get(precision, 0)


def _bf16_split(d: torch.Tensor, terms: int, dim: int) -> torch.Tensor:
    """``d`` as bfloat16 terms along ``dim``: ``[hi, hi, lo]`` (``terms = 3``, ``lo = bf16(d -
    hi)``), ``hi`` (1) or ``d`` itself (0)."""
    if not terms:
        return d
    top = d.to(torch.bfloat16)
    if terms == 1:
        return top
    return torch.cat([top, top, (d - top.to(d.dtype)).to(torch.bfloat16)], dim=dim)


#: channel 3 (gray) of the paper's 8 channels is this mix of channels 0-2 (R, G, B)
_GRAY_WEIGHTS = BT601


@functools.lru_cache(maxsize=1)
def _has_bf16_matmul() -> bool:
    """True when oneDNN can run float32 matmuls on bfloat16 hardware (x86 AMX tiles): torch's
    own AMX probe where the build has it, else the CPU flags of ``/proc/cpuinfo``."""
    if not torch.backends.mkldnn.is_available():
        return False
    probe = getattr(torch._C._cpu, "_init_amx", None)
    if probe is not None:
        try:
            return bool(probe())
        except RuntimeError:
            return False
    try:
        with open("/proc/cpuinfo") as fh:
            return "amx_bf16" in fh.read()
    except OSError:
        return False


def resolve_precision(precision: str, device: torch.device) -> str:
    """``"auto"`` -> ``"bf16x3"`` on a CPU with AMX, else ``"float32"``; other values as given."""
    if precision not in PRECISIONS:
        raise ConfigError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision == "auto":
        return "bf16x3" if device.type == "cpu" and _has_bf16_matmul() else "float32"
    return precision


@contextlib.contextmanager
def matmul_precision(precision: str):
    """Run float32 CPU matmuls in ``precision``: ``"bf16"`` sets oneDNN's float32 math mode to
    bfloat16 (inputs rounded to bfloat16's 8-bit mantissa, products summed in float32; on
    AMX about 5x the float32 rate here), ``"float32"`` leaves them alone. Restored on exit.
    ``"mixed"`` runs KMT's norm columns so; ``"bf16"`` multiplies bfloat16 tensors itself."""
    mk = getattr(torch.backends.mkldnn, "matmul", None)
    if precision != "bf16" or mk is None or not hasattr(mk, "fp32_precision"):
        yield
        return
    previous = mk.fp32_precision
    mk.fp32_precision = "bf16"
    try:
        yield
    finally:
        mk.fp32_precision = previous


def kmeans_triangle_maps(corr: torch.Tensor, y_sq: torch.Tensor, atom_sq: torch.Tensor) -> torch.Tensor:
    """K-means triangle codes (Coates, Lee, Ng 2011) at every position, from correlation maps.

    ``w_k = max(0, mean_k(z) - z_k)`` with ``z_k = ‖y - d_k‖ = sqrt(max(‖y‖² - 2 a_k + ‖d_k‖², 0))``:
    the same codes as :func:`dlsr_torch.coding.kmeans_triangle` on the positions' patches.

    Args:
        corr: ``(B, K, h, w)`` correlations ``a_k = y · d_k``.
        y_sq: ``(B, 1, h, w)`` squared norms ``‖y‖²`` of the whitened patches.
        atom_sq: ``(K,)`` squared atom norms ``‖d_k‖²``.

    Returns:
        ``(B, K, h, w)`` non-negative codes, dtype of ``corr``.
    """
    z = (y_sq - 2.0 * corr + atom_sq[None, :, None, None]).clamp_min(0.0).sqrt()
    return (z.mean(dim=1, keepdim=True) - z).clamp_min(0.0)


def quadrant_scores(codes: torch.Tensor, any_valid: torch.Tensor, quad_weights: torch.Tensor) -> torch.Tensor:
    """Per-quadrant SVM scores ``s_q = ω_q · [max(w, 0), max(-w, 0)]`` of every position's code.

    Args:
        codes: ``(B, K, h, w)`` codes ``w``.
        any_valid: ``(B, 1, h, w)``, 1 where the position's patch has a valid sample, else 0.
        quad_weights: ``(4, 2K)`` per-quadrant weights (top-left, top-right, bottom-left,
            bottom-right) of the polarity-split codes.

    Returns:
        ``(B, 4, h, w)`` scores, 0 where ``any_valid`` is 0.
    """
    split = torch.cat([codes.clamp_min(0.0), (-codes).clamp_min(0.0)], dim=1)  # polarity split (B, 2K, h, w)
    return F.conv2d(split, quad_weights[:, :, None, None]) * any_valid


def _biased_block(both: torch.Tensor, bias: torch.Tensor, lo: int, hi: int) -> torch.Tensor:
    """Columns ``lo:hi`` of a chunk's folded product with the bias: for the bfloat16 product of
    bf16x3 and bf16, ``float32(both) + bias`` (a fresh tensor); otherwise the biased view itself."""
    if both.dtype == torch.bfloat16:
        return both[:, lo:hi].float().add_(bias[lo:hi])
    return both[:, lo:hi]


def _coder_scores(
    both: torch.Tensor, bias: torch.Tensor, quad_pos: torch.Tensor, quad_neg: torch.Tensor, name: str, k: int, tau: float,
    *norm_parts: torch.Tensor,
) -> torch.Tensor:
    """ST or KMT scores ``(n, 4)`` of one chunk's folded product (:meth:`QuadrantScoreNet._folded`).

    ``both`` ``(n, K [+ P] + pad)``: float32/64 with the bias added, or (bf16x3, bf16) the bfloat16
    product, whose bias is added block by block here as it is converted to float32. ``bias``
    ``(K [+ P] + pad)``; ``quad_pos``, ``quad_neg`` ``(K, 4)``. For KMT the first ``K`` columns
    hold ``‖d_k‖² - 2 a_k``; ``norm_parts`` ``(n, e)`` each (bfloat16 for bf16): the norm columns
    multiplied apart (:meth:`QuadrantScoreNet._folded`), whose squares add to ``‖y‖²``. The steps
    run in place on fresh tensors (eager); :func:`_coder_scores_functional` is the same math for
    ``torch.compile``.
    """
    # ``both[:, :k]`` is a strided view (the rows are K [+ P] + padding wide): each step below
    # writes a fresh contiguous (n, K) first, because in-place unary ops such as ``sqrt_`` on
    # a strided view take a slow path (7x slower on 2 CPU threads, K = 300)
    fresh = both.dtype == torch.bfloat16  # bf16x3, bf16: add the bias block by block, in float32
    corr = _biased_block(both, bias, 0, k)
    if name == "st":
        pos = (corr - tau).clamp_min_(0.0)
        neg = torch.neg(corr).sub_(tau).clamp_min_(0.0)
        return pos @ quad_pos + neg @ quad_neg
    y = _biased_block(both, bias, k, both.shape[1])
    y_sq = torch.linalg.vector_norm(y, dim=1, keepdim=True).square_()
    for part in norm_parts:
        y_sq.add_((part.float() if part.dtype == torch.bfloat16 else part).square().sum(dim=1, keepdim=True))
    # corr holds ||d||^2 - 2a: z = ||y - d_k||
    z = (corr.add_(y_sq) if fresh else torch.add(corr, y_sq)).clamp_min_(0.0).sqrt_()
    w = torch.sub(z.mean(dim=1, keepdim=True), z, out=z).clamp_min_(0.0)  # mean(z) - z_k, >= 0
    return w @ quad_pos


#: KMT's triangular norm columns (:func:`_triangular_norm`) are multiplied in this many blocks of
#: columns, each from the first row entry it reads (:meth:`QuadrantScoreNet._folded`): 5/8 of the
#: square factor's flops for them, 0.82x the folded matmul's for K = 300, P = 288
NORM_BLOCKS = 4


def _triangular_norm(w: torch.Tensor, bias: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """KMT's whitened-patch columns as a lower-triangular factor: the same ``‖y‖²``, half of it zeros.

    KMT reads the whitened patch ``y = x W_y + b_y`` only through
    ``‖y‖² = ‖x W_y‖² + 2 x W_y b_yᵀ + ‖b_y‖²``. The thin QR ``W_yᵀ = Q R`` (in float64) gives
    ``‖x W_y‖² = ‖x Rᵀ‖²`` with ``Rᵀ`` ``(D, D')`` lower triangular, ``D' = min(D, P)``: output
    ``j`` reads only the row entries ``i >= j``, and :meth:`QuadrantScoreNet._folded` skips the
    others block by block (:data:`NORM_BLOCKS`). The linear and constant terms move into the
    correlation columns, which hold ``‖d_k‖² - 2 a_k`` and to which ``‖y‖²`` is added, so the new
    columns have no bias, and one bias serves a patch and its turned copy (whose factor is its
    own). When the rows are shorter than ``y`` (``D < P``: the gray channel folded onto R, G, B)
    there are also fewer columns.

    Args:
        w: ``(D, K + P)`` weights, rows in the order of the matmul's rows (for KMT: the first
            ``K`` columns the correlations, the rest ``W_y``).
        bias: ``(K + P,)``.
        k: ``K``.

    Returns:
        ``(D, K + D')`` weights and ``(K + D',)`` bias, in the dtypes given.
    """
    w_y, b_y = w[:, k:].double(), bias[k:].double()  # (D, P), (P,)
    _, r = torch.linalg.qr(w_y.T)  # (D', D), upper triangular (trapezoidal when P < D)
    corr = w[:, :k].double() + 2.0 * (w_y @ b_y)[:, None]  # + 2 x W_y b_y
    corr_bias = bias[:k].double() + b_y.square().sum()  # + ||b_y||^2
    weights = torch.cat([corr, r.T], dim=1).to(w.dtype)
    return weights, torch.cat([corr_bias, torch.zeros(r.shape[0], dtype=torch.float64, device=bias.device)]).to(bias.dtype)


def norm_block_edges(d: int, cpix: int, blocks: int = NORM_BLOCKS) -> list[int]:
    """First columns of the blocks of :func:`_triangular_norm`'s ``d`` norm columns, on pixel
    boundaries (multiples of ``cpix``, a pixel's row entries): block ``b`` reads the row entries
    from ``edges[b]`` on."""
    pixels = d // cpix
    return sorted({(b * pixels // blocks) * cpix for b in range(blocks)})


def _coder_scores_functional(
    both: torch.Tensor, bias: torch.Tensor, quad_pos: torch.Tensor, quad_neg: torch.Tensor, name: str, k: int, tau: float,
    *norm_parts: torch.Tensor,
) -> torch.Tensor:
    """:func:`_coder_scores` written without in-place ops or ``out=``, the form
    ``torch.compile`` fuses best (the in-place one compiles to about half the gain).

    The four quadrant scores are four weighted row sums, not a product with the ``(K, 4)``
    weights: inductor then fuses them into the loop that makes the codes, and the ``(n, K)``
    codes are never written out. A product this thin is a slow matmul that reads them back
    (2026-12-17, 1 thread, 8192 rows, K = 300: KMT 2.5 against 3.1 ms on a quiet core, 2.9
    against 7.9 ms beside two other jobs).

    The float32 product comes with its bias (``addmm``): adding it here instead, after a plain
    ``mm``, was slower on an AVX2 CPU (2 threads, 4096 rows: 21.9 against 20.3 ms for matmul
    and coder together), as ``mm`` ran slower than ``addmm`` into the same buffer."""
    f = both.float() + bias if both.dtype == torch.bfloat16 else both
    corr = f[:, :k]
    quads = range(quad_pos.shape[1])
    if name == "st":
        pos, neg = (corr - tau).clamp_min(0.0), (-corr - tau).clamp_min(0.0)
        return torch.stack([(pos * quad_pos[:, q] + neg * quad_neg[:, q]).sum(dim=1) for q in quads], dim=1)
    y_sq = f[:, k:].square().sum(dim=1, keepdim=True)
    for part in norm_parts:  # fused into the same loop over the rows
        y_sq = y_sq + (part.float() if part.dtype == torch.bfloat16 else part).square().sum(dim=1, keepdim=True)
    z = (corr + y_sq).clamp_min(0.0).sqrt()
    w = (z.mean(dim=1, keepdim=True) - z).clamp_min(0.0)
    return torch.stack([(w * quad_pos[:, q]).sum(dim=1) for q in quads], dim=1)


#: the fewest rows a compiled kernel is called with (smaller calls are padded)
_MIN_COMPILED_ROWS = _compile.MIN_ROWS


#: per compiled kernel, its positional arguments whose first dimension is the row count (the
#: symbol of the kernel: :func:`dlsr_torch._compile.compiled`; the coder's from 7 on are its
#: norm parts, one per norm block after the first); their other sizes, and every size of the
#: other arguments (the model's weights), are constants
_ROW_ARGS = {"fn": (0, *range(7, 7 + NORM_BLOCKS - 1)), "omp": (0,), "rows": (0, 1, 2), "rows_kept": (0, 1, 2, 8), "std_rows": (0,)}


def _compiled(key: str, fn):
    """:func:`dlsr_torch._compile.compiled`: ``fn`` through ``torch.compile``, built on first use,
    its row count dynamic (:data:`_ROW_ARGS`); None once compiling has failed in this process
    (the switch and the fallback are shared with batched OMP, :mod:`dlsr_torch._compile`)."""
    return _compile.compiled(key, fn, rows=_ROW_ARGS[key.split(":")[0]])


def compiled_coder_scores(name: str = "kmt", dtype: torch.dtype = torch.float32):
    """:func:`_coder_scores_functional` through ``torch.compile`` (inductor, the row count
    dynamic and the columns fixed: one kernel per coder, dtype and model width, not per chunk
    size; :func:`dlsr_torch._compile.compiled`), built on first use; None once compiling has failed.
    Kept per coder ``name`` (``"st"``, ``"kmt"``) and ``dtype`` of the product (float32,
    bfloat16), each with dynamo's build budget of its own.

    The elementwise steps (bias, ‖y‖², distances, square roots, mean, clamps) fuse into a few
    loops over the chunk instead of a dozen passes: on 2 CPU threads the ST/KMT post-matmul work
    takes about half the time (0.84 against 1.8 ms per 4096 rows, K = 300) and a Cornell
    detection 10-15 % less. The sums are reordered, so scores move at float32 rounding
    level (~1e-6 relative)."""
    return _compiled(f"fn:{name}:{dtype}", _coder_scores_functional)


#: rows per OMP kernel call on the matmul path. The kernel keeps γ rows ``V`` of ``(rows, K)``
#: beside the correlations; 1024 rows keep them in cache: a detector chunk's 8192 rows (4096
#: positions, two orientations) in one call took about twice the time per row (2026-12-24,
#: 2 threads, K = 300, γ = 5)
_OMP_ROWS = 1024


def _omp_quadrant_scores(corr: torch.Tensor, gram: torch.Tensor, quad_pos: torch.Tensor, quad_neg: torch.Tensor, gamma: int,
                         buffer: torch.Tensor | None = None) -> torch.Tensor:
    """OMP's quadrant scores ``(n, 4)`` from correlations ``corr`` ``(n, K)`` and the Gram
    ``(K, K)``: the γ chosen atoms' quadrant weights, gathered, so no dense ``(n, K)`` codes. A
    sample's atoms are distinct, and the coefficients of steps after it stopped are 0, so this
    equals ``split(codes) @ [quad_pos; quad_neg]``. With ``buffer`` ``(γ, >= n, K)`` the kernel's
    fast path writes into it (eager); without, :func:`~dlsr_torch.coding.omp._omp_residual_kernel`
    (every step run, no data-dependent branch, no ``V`` rows: what ``torch.compile`` traces
    whole, :func:`compiled_omp_scores`)."""
    from dlsr_torch.coding.omp import _gram_rows, _omp_kernel, _omp_residual_kernel

    if buffer is None:
        index, coef, _ = _omp_residual_kernel(corr, gram, gamma)
    else:
        index, coef, _, _ = _omp_kernel(corr, _gram_rows(gram), gamma, buffer=buffer)
    return (coef.clamp_min(0.0)[:, :, None] * quad_pos[index]).sum(1) + ((-coef).clamp_min(0.0)[:, :, None] * quad_neg[index]).sum(1)


def compiled_omp_scores():
    """:func:`_omp_quadrant_scores` (its export form) through ``torch.compile`` (the row count
    dynamic, :func:`dlsr_torch._compile.compiled`; one graph per γ), built on first use; None once compiling has failed."""
    return _compiled("omp", _omp_quadrant_scores)


def _patch_offsets(p: int, width: int, device: torch.device) -> torch.Tensor:
    """``(p²,)`` flat offsets, row-major, of a ``p x p`` patch's samples in a map ``width`` wide."""
    return (torch.arange(p, device=device)[:, None] * width + torch.arange(p, device=device)[None, :]).reshape(-1)


def _mask_variants(entry_mask: torch.Tensor, mask_index: torch.Tensor | None, n: int, p: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The distinct masks ``(V, p²)`` bool of :meth:`QuadrantScoreNet.score_positions`'s
    ``entry_mask`` and each position's ``(N,)`` index into them: given (``mask_index``), or found
    by reading each ``(N, p, p)`` mask as the integer of its ``p²`` bits (``unique`` over rows,
    ``dim=0``, is ~50x slower, and is what ``p > 8`` takes: 81 or more bits do not fit an int64)."""
    if entry_mask.dtype != torch.bool:
        raise DTypeError(f"entry_mask must be bool, got {entry_mask.dtype}")
    if mask_index is None:
        check_shape(entry_mask, "entry_mask", (n, p, p))
        if p * p > 64:  # more entries than an int64 has bits: compare the masks row by row
            masks, mask_id = torch.unique(entry_mask.reshape(-1, p * p), dim=0, return_inverse=True)
            return masks, mask_id
        bits = entry_mask.reshape(-1, p * p).long() << torch.arange(p * p, device=entry_mask.device)
        codes, mask_id = torch.unique(bits.sum(dim=1), return_inverse=True)
        return (codes[:, None] >> torch.arange(p * p, device=entry_mask.device)) & 1 == 1, mask_id
    check_shape(entry_mask, "entry_mask", ("V", p, p))
    check_shape(mask_index, "mask_index", (n,))
    if mask_index.dtype != torch.int64:
        raise DTypeError(f"mask_index must be int64, got {mask_index.dtype}")
    if n and (int(mask_index.min()) < 0 or int(mask_index.max()) >= entry_mask.shape[0]):
        raise ConfigError(f"mask_index must lie in [0, {entry_mask.shape[0]}), got [{int(mask_index.min())}, {int(mask_index.max())}]")
    return entry_mask.reshape(-1, p * p), mask_index


def _mask_block(m: torch.Tensor) -> tuple[int, int, int, int] | None:
    """``(i0, i1, j0, j1)`` when the kept entries of the ``(p, p)`` mask ``m`` are exactly the block
    ``m[i0:i1, j0:j1]``, else None (a mask that keeps nothing included)."""
    li, lj = m.any(dim=1).nonzero().flatten(), m.any(dim=0).nonzero().flatten()
    if li.numel() and int(m.sum()) == li.numel() * lj.numel() and bool(m[li[0] : li[-1] + 1, lj[0] : lj[-1] + 1].all()):
        return int(li[0]), int(li[-1]) + 1, int(lj[0]), int(lj[-1]) + 1
    return None


def _kept_valid_count(valid: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor, mask_id: torch.Tensor, keep: torch.Tensor,
                      blocks: list, p: int) -> torch.Tensor:
    """``(N,)`` the valid samples among each patch's kept entries: for masks that keep a block,
    four reads of the validity's summed-area table (an ``(N, p²)`` gather of the samples took
    ~1 s per million positions on 1 thread); for the others, that gather.

    Args:
        valid: ``(H, W)`` bool.
        rows, cols: ``(N,)`` top-left samples.
        mask_id: ``(N,)`` each position's mask.
        keep: ``(N, p²)`` bool, each position's kept entries.
        blocks: per mask, :func:`_mask_block`.
        p: patch side.

    Returns:
        ``(N,)`` int32.
    """
    w = valid.shape[1]
    box = torch.tensor([b if b is not None else (0, 0, 0, 0) for b in blocks], dtype=torch.int64, device=rows.device).reshape(-1, 4)
    i0, i1, j0, j1 = box[mask_id].unbind(1)
    table = integral_image(valid[None, None].double())  # counts, exact in float64
    count = box_sum(table, rows + i0, cols + j0, rows + i1, cols + j1)[:, 0].round().to(torch.int32)
    other = torch.tensor([b is None for b in blocks], dtype=torch.bool, device=rows.device)[mask_id].nonzero().squeeze(1)
    if other.numel():
        offsets = _patch_offsets(p, w, rows.device)
        gathered = valid.reshape(-1)[(rows[other] * w + cols[other])[:, None] + offsets] & keep[other]
        count[other] = gathered.sum(dim=1, dtype=torch.int32)
    return count


def normalized_rows(xs: torch.Tensor, vs: torch.Tensor, base: torch.Tensor, offsets: torch.Tensor, inv_var: torch.Tensor,
                    eps: float, standardize: bool, split: int, keep: torch.Tensor | None = None) -> torch.Tensor:
    """The matmul rows of patches normalized per channel over their valid samples (``patch_norm``).

    Row ``r`` is the patch whose samples are the pixels ``base[r] + offsets`` of the channel-last
    map ``xs``: ``valid ⊙ (x̃ - ν)``, divided by ``sqrt(v / σ² + eps)`` with ``standardize``
    (``ν``, ``v`` the per-channel mean and variance of its valid samples; see the module
    docstring): one gather and a few reductions. ``torch.compile`` (:func:`_compiled`) only
    partly fuses them: 7.3 ms per 4096 rows on 1 thread, against 9.5 ms eager and 0.74 ms for
    the plain models' gather (2026-12-17, scratch microbenchmark). The matmul path therefore
    runs it only on patches with invalid samples, and :func:`standardized_rows` on the others.

    Args:
        xs: ``(H W, C)`` centred samples ``x - μ`` (invalid ones 0), channel-last.
        vs: ``(H W,)`` validity, 1.0 = valid.
        base: ``(n,)`` flat offset of each patch's top-left sample.
        offsets: ``(p²,)`` flat offsets of the patch's samples, row-major.
        inv_var: ``(C,)`` ``1 / σ²``.
        eps: the variance regularizer.
        standardize: divide by the spread (else only centre).
        split: bfloat16 terms per sample (:func:`bf16_terms`): 3, rows ``[hi, hi, lo]``
            (bf16x3); 1, ``hi`` (bf16); 0, rows in ``xs``'s dtype.
        keep: ``(n, p²)`` float, 1.0 for the entries each patch keeps: the others count as
            invalid (the padding band of :meth:`QuadrantScoreNet.score_positions`'s
            ``entry_mask``); None: all.

    Returns:
        ``(n, p² C)`` (``split`` > 0: ``(n, split p² C)`` bfloat16), entry order ``(i, j, c)``.
    """
    idx = base[:, None] + offsets[None, :]  # (n, p p)
    patch = xs[idx]  # (n, p p, C)
    valid = (vs[idx] if keep is None else vs[idx] * keep).unsqueeze(2)
    if keep is not None:
        patch = patch * valid  # dropped entries hold image values (invalid ones are 0 already)
    n_valid = valid.sum(dim=1, keepdim=True).clamp_min(1.0)
    d = (patch - patch.sum(dim=1, keepdim=True) / n_valid) * valid
    if standardize:
        d = d * (d.square().sum(dim=1, keepdim=True) / n_valid * inv_var + eps).rsqrt()
    return _bf16_split(d, split, 2).reshape(d.shape[0], -1)


def standardized_rows(rows: torch.Tensor, inv_var: torch.Tensor, eps: float, split: int) -> torch.Tensor:
    """:func:`normalized_rows` with ``standardize`` for patches whose samples are all valid, from
    their gathered rows: each channel minus its patch mean, divided by
    ``sqrt(v / σ² + eps)``.

    With every sample valid there is no mask to gather or apply, and the rows come from the
    same contiguous slab gather as a plain model's: about half the time of
    :func:`normalized_rows` (2026-12-17, 1 thread beside two other jobs, 4096 rows, compiled:
    4.8-8.8 against 9.4-12.5 ms).

    Args:
        rows: ``(n, p² C)`` centred samples ``x - μ``, entry order ``(i, j, c)``.
        inv_var: ``(C,)`` ``1 / σ²``.
        eps: the variance regularizer.
        split: bfloat16 terms per sample, as :func:`normalized_rows`.

    Returns:
        ``(n, p² C)`` (``split`` > 0: ``(n, split p² C)`` bfloat16), entry order ``(i, j, c)``.
    """
    r = rows.reshape(rows.shape[0], -1, inv_var.shape[0])  # (n, p p, C)
    d = r - r.mean(dim=1, keepdim=True)
    d = d * (d.square().mean(dim=1, keepdim=True) * inv_var + eps).rsqrt()
    return _bf16_split(d, split, 2).reshape(d.shape[0], -1)


def _call(key: str, fn, compiled: bool, *args):
    """``fn(*args)``, through ``torch.compile`` (:func:`_compiled` under ``key``) when
    ``compiled``; eager when it is not, or once compiling has failed (with one warning)."""
    cfn = _compiled(key, fn) if compiled else None
    if cfn is not None:
        try:
            return cfn(*args)
        except Exception as err:  # noqa: BLE001 - no working compiler: warn once, then eager
            _compile_failed(err)
    return fn(*args)


def _compile_failed(err: Exception) -> None:
    _compile.failed(err, "the fast detector's coder", stacklevel=3)


class QuadrantScoreNet(nn.Module):
    """Samples of a block ``(B, C, H, W)`` and their validity to quadrant score maps
    ``(B, 4, H - p + 1, W - p + 1)`` (see the module docstring for the five steps).

    Build it from a fitted recognizer with :meth:`from_recognizer`. A candidate whose window of
    ``S - p + 1`` positions starts at ``(i, j)`` scores ``quad_bias`` plus the quadrant-weighted
    sums of these maps over its window (what :class:`~dlsr_torch.detection.fast.FastDetector`
    does with summed-area tables); ``quad_bias`` is a buffer here but is not used by ``forward``.

    Args:
        weight: ``(K [+ P], C, p, p)`` folded conv weight: the correlations, then (for KMT and the
            generic path) the whitened patch.
        bias: ``(K [+ P],)`` folded conv bias.
        quad_weights: ``(4, 2K)`` SVM weights per quadrant.
        quad_bias: ``()`` the SVM's folded intercept ``β``.
        channel_mean: ``(C,)`` the fill value of invalid samples.
        dictionary: ``(K, P)`` atoms, for ``‖d_k‖²``, the Gram and the generic path.
        coder: the recognizer's :class:`~dlsr_torch.coding.natural.Coder`.
        patch_norm: the model's per-patch normalization (``"none"``, ``"center"``,
            ``"standardize"``; module docstring); ``weight`` then holds the centring ``Π``.
        patch_eps: the variance regularizer of ``"standardize"``.
        channel_std: ``(C,)`` the standardizer's per-channel std ``σ`` (``"standardize"`` only).

    Raises:
        ConfigError: ``weight`` has the wrong number of outputs for the coder.
        ShapeError, DTypeError: inconsistent buffers.
    """

    def __init__(
        self,
        weight: torch.Tensor,
        bias: torch.Tensor,
        quad_weights: torch.Tensor,
        quad_bias: torch.Tensor,
        channel_mean: torch.Tensor,
        dictionary: torch.Tensor,
        coder: Coder,
        patch_norm: str = "none",
        patch_eps: float = 0.1,
        channel_std: torch.Tensor | None = None,
    ):
        super().__init__()
        check_patch_norm(patch_norm, patch_eps)
        check_shape(dictionary, "dictionary", ("K", "P"))
        k_atoms, n_feat = dictionary.shape
        check_shape(weight, "weight", (None, None, "p", "p"))
        n_ch, p = weight.shape[1], weight.shape[2]
        if n_ch * p * p != n_feat:
            raise ConfigError(f"weight (*, {n_ch}, {p}, {p}) does not fit dictionary atoms of length P = {n_feat} (expected C p² = P)")
        check_shape(bias, "bias", (weight.shape[0],))
        check_shape(quad_weights, "quad_weights", (4, 2 * k_atoms))
        check_shape(quad_bias, "quad_bias", ())
        check_shape(channel_mean, "channel_mean", (n_ch,))
        check_float(("weight", weight), ("bias", bias), ("quad_weights", quad_weights), ("quad_bias", quad_bias),
                    ("channel_mean", channel_mean), ("dictionary", dictionary))
        check_same_device(("weight", weight), ("bias", bias), ("quad_weights", quad_weights), ("dictionary", dictionary))
        needs_patch = coder.name not in ("st", "omp")
        want = k_atoms + (n_feat if needs_patch else 0)
        if weight.shape[0] != want:
            raise ConfigError(
                f"weight has {weight.shape[0]} output channels; coder {coder.name!r} needs {want} "
                f"(K = {k_atoms} correlations{' + P = %d whitened-patch entries' % n_feat if needs_patch else ''})"
            )
        if coder.name == "omp" and coder.n_nonzero_coefs > k_atoms:
            raise ConfigError(f"coder omp has n_nonzero_coefs = {coder.n_nonzero_coefs} > K = {k_atoms} atoms")
        self.coder = coder
        self.patch_norm, self.patch_eps = patch_norm, float(patch_eps)
        if channel_std is None:
            if patch_norm == "standardize":
                raise ConfigError("patch_norm='standardize' needs channel_std, the standardizer's per-channel std (C,)")
            channel_std = torch.ones_like(channel_mean)
        check_shape(channel_std, "channel_std", (n_ch,))
        self.n_atoms, self.n_channels, self.patch_size = k_atoms, n_ch, p
        self.register_buffer("weight", weight)
        self.register_buffer("bias", bias)
        self.register_buffer("quad_weights", quad_weights)
        self.register_buffer("quad_bias", quad_bias)
        self.register_buffer("channel_mean", channel_mean)
        self.register_buffer("channel_std", channel_std.to(channel_mean), persistent=False)
        self.register_buffer("dictionary", dictionary)
        self.register_buffer("atom_sq", dictionary.square().sum(dim=1))
        self.register_buffer("gram", dictionary @ dictionary.T)

    @classmethod
    def from_recognizer(cls, model: Any, dtype: torch.dtype = torch.float32) -> "QuadrantScoreNet":
        """The net of a fitted :class:`~dlsr_torch.pipeline.GraspRecognizer` (folding done in
        float64, buffers in ``dtype``).

        Raises:
            NotFittedError: the model is not fitted.
        """
        from dlsr_torch.detection.folding import svm_quadrant_weights, whitened_conv, whitening_conv

        w, b = svm_quadrant_weights(model)  # checks that the model is fitted
        feats = model.features
        coder = Coder(feats.coder.name, alpha=feats.coder.alpha, n_nonzero_coefs=feats.coder.n_nonzero_coefs, tau=feats.coder.tau)
        convs = [whitened_conv(feats, dtype)]
        if coder.name not in ("st", "omp"):
            convs.append(whitening_conv(feats, dtype))
        return cls(
            torch.cat([cv.weight for cv in convs]),
            torch.cat([cv.bias for cv in convs]),
            w.to(dtype),
            b.to(dtype),
            feats.standardizer.mean_.to(w.device, dtype),
            feats.dictionary.to(w.device, dtype),
            coder,
            patch_norm=getattr(feats.standardizer, "patch_norm", "none"),
            patch_eps=getattr(feats.standardizer, "patch_eps", 0.1),
            channel_std=feats.standardizer.std_.to(w.device, dtype),
        )

    @property
    def exportable(self) -> bool:
        """True when the coder's path is a fixed graph (``EXPORTABLE_CODERS``)."""
        return self.coder.name in EXPORTABLE_CODERS

    def flops(self, n_positions: int, *, depth: int | None = None, gray: bool = False, blocked: bool = False) -> float:
        """Multiply-adds x 2 run for ``n_positions`` output positions (the iterative solvers of
        the generic path are not counted).

        ``depth``: entries per patch the folded matmul multiplies; None: all ``P = C p²`` (the
        conv of :meth:`forward`). ``gray``: the rows leave the gray channel out
        (:meth:`_gray_folds`), so KMT's norm columns shrink to ``min(P, (C - 1) p²)``
        (:func:`_triangular_norm`); ``depth`` then defaults to ``(C - 1) p²``. A masked patch of
        :meth:`score_positions` (``entry_mask``) multiplies only its kept entries: ``depth``
        is their count. ``blocked``: KMT's norm columns multiplied block by block, each from
        the first entry it reads (:meth:`_norm_plan`; whole patches only). :meth:`score_positions`
        counts what it runs this way (``stats``)."""
        k, n = self.n_atoms, float(n_positions)
        name = self.coder.name
        n_in = self.weight[0].numel()  # P
        if gray:
            n_in = (self.n_channels - 1) * self.patch_size**2
        outputs = self.weight.shape[0]  # K (+ P for KMT)
        if gray and name == "kmt":
            outputs = k + min(outputs - k, n_in)
        if blocked and name == "kmt":
            d = outputs - k
            edges = norm_block_edges(d, n_in // self.patch_size**2) + [d]
            fl = 2.0 * n * (n_in * k + sum((n_in - e0) * (e1 - e0) for e0, e1 in zip(edges[:-1], edges[1:])))
        else:
            fl = 2.0 * (n_in if depth is None else depth) * outputs * n  # the folded conv
        if name == "st":
            fl += 2.0 * k * n
        elif name == "omp":
            # per step: argmax and correlation update over K, Cholesky growth over j atoms
            fl += n * sum(4.0 * k * (j + 1) + 2.0 * j * j for j in range(self.coder.n_nonzero_coefs))
        elif name == "kmt":
            fl += 2.0 * (outputs - k) * n + 6.0 * k * n
        return fl + 2.0 * 4 * 2 * k * n

    def _generic_codes(self, y: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """The library coder on every position's whitened patch ``y (B, P, h, w)``."""
        b, n_feat, h, w = y.shape
        rows = y.permute(0, 2, 3, 1).reshape(-1, n_feat)  # (B h w, P), positions row-major
        mask = None
        if self.coder.uses_mask:
            m = F.unfold(valid.expand(-1, self.n_channels, -1, -1), self.patch_size)  # (B, P, h w), conv order
            mask = m.transpose(1, 2).reshape(-1, n_feat) > 0.5
        codes = self.coder(rows, self.dictionary, mask)
        return codes.reshape(b, h, w, self.n_atoms).permute(0, 3, 1, 2)

    def _normalized_conv(self, centred: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """The folded conv ``(B, K [+ P], h, w)`` of every position's normalized patch (see the
        module docstring), from ``centred`` ``(B, C, H, W)`` samples ``x - μ`` (invalid ones 0)
        and the validity ``v`` ``(B, 1, H, W)``: per-channel convs of the samples and of the
        validity map (memory ``2 C (K [+ P])`` values per position) and box means."""
        c, p = self.n_channels, self.patch_size
        out = self.weight.shape[0]
        per_channel = self.weight.transpose(0, 1).reshape(c * out, 1, p, p)  # (C K', 1, p, p), W_c
        count = F.avg_pool2d(v, p, stride=1).clamp_min(1.0 / (p * p))  # (B, 1, h, w) valid fraction
        nu = F.avg_pool2d(centred, p, stride=1) / count  # (B, C, h, w) mean of the valid samples
        b, h, w = v.shape[0], nu.shape[2], nu.shape[3]
        g = F.conv2d(v, per_channel).reshape(b, c, out, h, w)  # W_c ⋆ valid
        if self.patch_norm == "center":
            return F.conv2d(centred, self.weight, self.bias) - (nu[:, :, None] * g).sum(dim=1)
        var = (F.avg_pool2d(centred.square(), p, stride=1) / count - nu.square()).clamp_min(0.0)
        inv = (var / self.channel_std[None, :, None, None].square() + self.patch_eps).rsqrt()  # 1 / s_c
        per = F.conv2d(centred, per_channel, groups=c).reshape(b, c, out, h, w)  # W_c ⋆ x̃
        return ((per - nu[:, :, None] * g) * inv[:, :, None]).sum(dim=1) + self.bias[None, :, None, None]

    def forward(self, samples: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Quadrant score maps of a block of samples.

        Args:
            samples: ``(B, C, H, W)`` raw channel values (those of
                :func:`dlsr_torch.channels.rgbd_to_channels`); invalid ones may hold anything.
            valid: ``(B, 1, H, W)`` bool, or float with 1 = valid and 0 = invalid.

        Returns:
            ``(B, 4, H - p + 1, W - p + 1)`` scores, dtype of the buffers.
        """
        v = valid.to(samples.dtype)
        x = torch.where(v > 0.5, samples, self.channel_mean[None, :, None, None])
        if self.patch_norm == "none":
            both = F.conv2d(x, self.weight, self.bias)  # (B, K [+ P], h, w): the folded conv
        else:
            both = self._normalized_conv(x - self.channel_mean[None, :, None, None], v)
        k = self.n_atoms
        corr = both[:, :k]
        name = self.coder.name
        if name == "st":
            codes = F.softshrink(corr, self.coder.tau) if self.coder.tau > 0 else corr
        elif name == "omp":
            from dlsr_torch.coding.unrolled_omp import _unrolled

            codes = _unrolled(corr, self.gram, self.coder.n_nonzero_coefs)
        elif name == "kmt":
            y = both[:, k:]
            codes = kmeans_triangle_maps(corr, y.square().sum(dim=1, keepdim=True), self.atom_sq)
        else:
            codes = self._generic_codes(both[:, k:], v)
        any_valid = F.max_pool2d(v, self.patch_size, stride=1)  # (B, 1, h, w)
        return quadrant_scores(codes, any_valid, self.quad_weights)

    # -- the matmul path ----------------------------------------------------------------------
    def _gray_folds(self, x: torch.Tensor) -> bool:
        """True when the gray channel of the centred samples ``x`` ``(C, H, W)`` is the BT.601
        mix of their R, G, B channels to ``x``'s rounding, as it is for the samples of
        :func:`dlsr_torch.channels.rgbd_to_channels`: the matmul can then drop that channel and
        add its weights to those of R, G and B (:meth:`_row_weights` with ``gray``), one eighth
        less depth for the same product. Samples that break the identity (other channels, or
        rounding worse than 16 ulp of the largest value) keep all of them."""
        if self.n_channels != 8 or x.shape[0] != 8 or self.patch_norm == "standardize":
            return False  # a standardized patch divides each channel by its own spread: no mix
        g = _GRAY_WEIGHTS
        gap = (x[3] - (g[0] * x[0] + g[1] * x[1] + g[2] * x[2])).abs().max()
        tol = 16 * torch.finfo(x.dtype).eps * max(1.0, float(x[:4].abs().max()))
        return bool(gap <= tol)

    def _row_weights(self, precision: str, turned: bool = False, gray: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Bias and weights ``(P', K [+ P])`` of the folded matmul for patch rows gathered from a
        centred, channel-last map (entry order ``(i, j, c)``): ``a = (x - μ) W + (b + μ W)``,
        and the quadrant weights of the positive and negative codes ``(K, 4)`` each.

        Centred samples are small (invalid ones are exactly 0), so rounding them to bfloat16 keeps
        their detail (a raw depth of 0.7 m in bfloat16 is only good to 2 mm). For ``"bf16x3"`` the
        rows hold ``[x_hi, x_hi, x_lo]`` per pixel (``3C`` channels) and the weights
        ``[W_hi, W_lo, W_hi]``, ``P' = 3P``; for ``"bf16"`` ``x_hi`` and ``W_hi``; otherwise
        ``P' = P``. For KMT the correlation
        columns give ``‖d_k‖² - 2 a_k`` directly (weights scaled by -2, ``‖d_k‖²`` in the bias),
        so the distances need one add of ``‖y‖²``.

        ``turned``: the weights (and bias) twice side by side, ``[W | W_t]``, ``W_t`` the weights
        of the patch turned a quarter turn (:meth:`score_positions`): ``W_t[i, j] = W[j, p-1-i]``.

        ``gray``: for rows without the gray channel (channel 3; :meth:`_gray_folds`): its
        weights are added to R, G and B's times the BT.601 weights, ``C - 1`` channels left.

        For KMT the ``P`` columns of the whitened patch are a lower-triangular factor of each
        orientation's own (:func:`_triangular_norm`, ``min(P, D)`` columns for rows of ``D``
        entries), which :meth:`_folded` multiplies block by block (:meth:`_norm_plan`).

        Derived from the buffers on first use and again whenever one of them changed
        (``load_state_dict``, ``.to``)."""
        cache = self._weight_cache()
        terms = bf16_terms(precision)
        key = (terms, turned, gray)
        if key not in cache:
            c, p, k = self.n_channels, self.patch_size, self.n_atoms
            w = self.weight.reshape(self.weight.shape[0], -1).T.clone()  # (P, K'), conv order (c, i, j)
            bias = self.bias + self.channel_mean.repeat_interleave(p * p) @ w
            if self.coder.name == "kmt":
                w[:, :k] *= -2.0
                bias[:k] = self.atom_sq - 2.0 * bias[:k]
            w = w.reshape(c, p, p, -1)
            if gray:  # x_gray = Σ g_c x_c: its weights move onto R, G, B
                w = torch.cat([w[:3] + torch.tensor(_GRAY_WEIGHTS, dtype=w.dtype, device=w.device)[:, None, None, None] * w[3], w[4:]])
            w = w.permute(1, 2, 0, 3)  # (p, p, C', K'): entry order (i, j, c)
            halves = [w, w.flip(1).transpose(0, 1)] if turned else [w]  # [W | W_t]
            if self.coder.name == "kmt":  # each orientation's own factor; one bias for both
                factored = [_triangular_norm(h.reshape(-1, h.shape[-1]), bias, k) for h in halves]
                bias = factored[0][1]
                halves = [f.reshape(p, p, -1, f.shape[-1]) for f, _ in factored]
            if terms:
                # zero columns up to a multiple of 32 outputs: AMX tiles are 32 bf16 wide, and
                # ragged widths run ~1.3x slower (zero outputs add nothing to ||y||^2)
                pad = -halves[0].shape[-1] % 32
                bias = F.pad(bias, (0, pad))
                split = []
                for h in halves:
                    h = F.pad(h, (0, pad))
                    hi = h.to(torch.bfloat16)
                    if terms == 3:
                        lo = (h - hi.to(h.dtype)).to(torch.bfloat16)
                        hi = torch.cat([hi, lo, hi], dim=2)  # (p, p, 3C', K'): channels [x_hi | x_hi | x_lo]
                    split.append(hi)
                halves = split
            w = torch.cat(halves, dim=-1)
            bias = torch.cat([bias] * len(halves))
            quad = self.quad_weights
            cache[key] = (bias, w.reshape(-1, w.shape[-1]).contiguous(), quad[:, :k].T.contiguous(), quad[:, k:].T.contiguous())
        return cache[key]

    def _weight_cache(self) -> dict:
        """The cache of the matmul path's derived weights, emptied when a buffer they come from changed."""
        sources = (self.weight, self.bias, self.quad_weights, self.channel_mean, self.atom_sq)
        version = tuple((t.data_ptr(), t._version, t.dtype, t.device) for t in sources)
        cache = self.__dict__.setdefault("_row_weight_cache", {})
        if cache.get("version") != version:
            cache.clear()
            cache["version"] = version
        return cache

    def _norm_plan(self, turned: bool, gray: bool, precision: str = "float32") -> tuple[torch.Tensor, torch.Tensor, list[tuple[int, torch.Tensor]]] | None:
        """KMT's float matmul in blocks of norm columns (:func:`norm_block_edges`), each from the
        first row entry it reads (the others' weights are 0: :func:`_triangular_norm`).

        Returns ``(w₁, b₁, blocks)``: ``w₁`` ``(D, O (K + e₁))`` and ``b₁`` the correlations and
        the first block of norm columns of each of the ``O`` orientations (1, or 2 with
        ``turned``), side by side as :meth:`_row_weights` has them (the coder reads each
        orientation's ``K + e₁`` columns as its ``[corr | y]``); ``blocks`` the further blocks,
        ``(e_b, w_b)`` with ``w_b`` ``(D - e_b, O (e_{b+1} - e_b))`` for row entries ``e_b:``,
        both orientations' columns in one matmul, no bias. None for the other coders.

        ``precision``: ``"bf16"`` gives the same plan with bfloat16 weights (its rows have the
        float32 rows' layout, one term per entry), ``"float32"`` the weights in their dtype."""
        if self.coder.name != "kmt":
            return None
        cache = self._weight_cache()
        if precision == "bf16":
            key = ("plan_bf16", turned, gray)
            if key not in cache:
                w1, b1, blocks = self._norm_plan(turned, gray)
                cache[key] = (w1.to(torch.bfloat16), b1, [(e0, wb.to(torch.bfloat16)) for e0, wb in blocks])
            return cache[key]
        key = ("plan", turned, gray)
        if key not in cache:
            bias, w, _, _ = self._row_weights("float32", turned, gray)
            k, d = self.n_atoms, w.shape[0]
            half = w.shape[1] // (2 if turned else 1)
            edges = norm_block_edges(half - k, d // self.patch_size**2) + [half - k]
            offs = range(0, w.shape[1], half)
            first = torch.cat([torch.arange(o, o + k + edges[1]) for o in offs]).to(w.device)
            blocks = [(e0, torch.cat([w[e0:, o + k + e0 : o + k + e1] for o in offs], dim=1).contiguous())
                      for e0, e1 in zip(edges[1:-1], edges[2:])]
            cache[key] = (w[:, first].contiguous(), bias[first].contiguous(), blocks)
        return cache[key]

    def _kept_weights(self, precision: str, turned: bool, gray: bool, kept: torch.Tensor) -> torch.Tensor:
        """The rows ``kept`` of :meth:`_row_weights`'s weights: the matmul of rows that hold only
        the kept entries of their patches (their other entries are 0), cached per ``kept``."""
        w = self._row_weights(precision, turned, gray)[1]
        cache = self.__dict__["_row_weight_cache"]  # cleared with the weights (_row_weights)
        key = ("kept", bf16_terms(precision), turned, gray, tuple(kept.tolist()))
        if key not in cache:
            cache[key] = w[kept].contiguous()
        return cache[key]

    def _product(self, rows: torch.Tensor, w: torch.Tensor, bias: torch.Tensor | None, out: torch.Tensor | None) -> torch.Tensor:
        """``rows @ w (+ bias)`` of float rows: through oneDNN where it is the float32 CPU backend
        (:mod:`dlsr_torch._linalg`; 2.3x torch's ``addmm`` on an AMD CPU), with ``w``'s transpose
        cached beside the weights; otherwise ``addmm``/``mm``, into ``out`` when given."""
        if rows.dtype == torch.float32 and rows.device.type == "cpu" and float32_matmul() == "onednn":
            cache = self._weight_cache()
            entry = cache.get(("t", id(w)))
            if entry is None or entry[0] is not w:  # holding w keeps its id its own
                entry = cache[("t", id(w))] = (w, w.T.contiguous())
            return linear(rows, entry[1], bias)
        if bias is None:
            return torch.mm(rows, w, out=out) if out is not None else rows @ w
        return torch.addmm(bias, rows, w, out=out) if out is not None else torch.addmm(bias, rows, w)

    def _folded(self, rows: torch.Tensor, precision: str, turned: bool = False, gray: bool = False,
                out: torch.Tensor | None = None, kept: torch.Tensor | None = None) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        """``(x W + b, ())``: ``(n, K [+ P])`` (``turned``: ``(n, 2 (K [+ P]))``, the patch then
        the patch turned), float32/64, of gathered rows (see :meth:`_row_weights`); for
        ``"bf16x3"`` and ``"bf16"`` the bfloat16 product ``x W`` alone: :meth:`_scores_of` adds
        ``b`` to the column blocks it reads as it converts them to float32 (one pass each).

        ``out``: a buffer of the product's shape and dtype to write it into (``"mixed"`` ignores
        it), which :meth:`score_positions` reuses for all its chunks. A plain ``mm`` (bfloat16)
        pages in a fresh output of several MB itself: into a reused buffer it took 0.87-0.94x
        the time (float32 shapes of the path, AVX2, 2 threads); ``addmm`` pages its output in
        while it copies the bias there.

        ``kept``: the entries (row-layout indices) the rows hold; the weights' other rows are
        left out (:meth:`_kept_weights`). Otherwise KMT's float product runs in blocks of columns
        (:meth:`_norm_plan`), 0.82x the flops for K = 300, P = 288: the first item is then each
        orientation's correlations and first block of norm columns ``(n, O (K + e₁))``, and the
        second the further blocks' products ``(n, O (e_{b+1} - e_b))`` each, the orientations
        side by side (as ``(O n, e_{b+1} - e_b)`` their rows are in the order of
        ``first.reshape(O n, -1)``), which the coder squares and adds to ``‖y‖²`` in its own
        loop (:func:`_coder_scores_functional`; eager passes of their own took about 10 % of a
        Cornell detection's wall time, 2026-12-25, py-spy); for bf16 all in bfloat16, without
        the bias (the coder adds it). bf16x3 and ``"mixed"`` multiply the triangular factor
        whole."""
        bias, w, _, _ = self._row_weights(precision, turned, gray)
        if kept is not None:
            w = self._kept_weights(precision, turned, gray, kept)
        k = self.n_atoms
        terms = bf16_terms(precision)
        if precision == "mixed" and self.coder.name == "kmt":
            # correlations in float32; the whitened patch, needed only for ||y||^2 (a shift
            # common to all K distances, which mean(z) - z_k mostly cancels), in bf16
            both = torch.empty(rows.shape[0], w.shape[1], dtype=rows.dtype, device=rows.device)
            width = w.shape[1] // 2 if turned else w.shape[1]
            for lo in range(0, w.shape[1], width):
                corr, y = slice(lo, lo + k), slice(lo + k, lo + width)
                torch.addmm(bias[corr], rows, w[:, corr], out=both[:, corr])
                with matmul_precision("bf16"):
                    both[:, y] = torch.addmm(bias[y], rows, w[:, y])
            return both, ()
        plan = self._norm_plan(turned, gray, precision) if kept is None and terms != 3 else None
        if plan is None:
            if terms:
                return (torch.mm(rows, w, out=out) if out is not None else rows @ w), ()
            return self._product(rows, w, bias, out), ()
        # KMT: the triangular norm columns block by block, each from the first entry it
        # reads; the blocks after the first are squared by the coder
        w1, b1, blocks = plan
        n = rows.shape[0]
        flat = out.view(-1) if out is not None else torch.empty(n * w.shape[1], dtype=rows.dtype, device=rows.device)
        first = flat[: n * w1.shape[1]].view(n, w1.shape[1])
        both = torch.mm(rows, w1, out=first) if terms else self._product(rows, w1, b1, first)
        parts, at = [], n * w1.shape[1]
        for e0, wb in blocks:
            parts.append(self._product(rows[:, e0:], wb, None, flat[at : at + n * wb.shape[1]].view(n, wb.shape[1])))
            at += n * wb.shape[1]
        return both, tuple(parts)  # empty: one block (p = 1)

    def _scores_of(self, both: torch.Tensor, precision: str, compiled: bool = False, turned: bool = False,
                   gray: bool = False, parts: Sequence[torch.Tensor] = ()) -> torch.Tensor:
        """Coder, polarity split and quadrant weights on the :meth:`_folded` output ``(both,
        parts)`` (of rows with ``gray`` folded or not): ``(n, 4)`` (``turned``: ``(n, 8)``, one
        half of the columns after the other); ST and KMT through :func:`_coder_scores` (compiled
        when ``compiled``, see :func:`compiled_coder_scores`)."""
        bias = self._row_weights(precision, False, gray)[0]
        if turned:
            # each row is [patch | turned patch] with the same bias: as (2 n, K [+ P]) rows, one
            # contiguous pass (two strided halves run ~20 % slower)
            n = both.shape[0]
            parts = tuple(part.reshape(2 * n, -1) for part in parts)
            return self._orientation_scores(both.reshape(2 * n, -1), bias, precision, compiled, parts).reshape(n, 8)
        return self._orientation_scores(both, bias, precision, compiled, parts)

    def _orientation_scores(self, both: torch.Tensor, bias: torch.Tensor, precision: str, compiled: bool,
                            parts: Sequence[torch.Tensor] = ()) -> torch.Tensor:
        """:meth:`_scores_of` of rows of one patch orientation each: ``both`` ``(n, K [+ P] + pad)``
        (or fewer norm columns, with the others in ``parts`` ``(n, e)`` each) and its
        ``bias``."""
        name, k = self.coder.name, self.n_atoms
        _, _, quad_pos, quad_neg = self._row_weights(precision)
        if both.dtype == torch.bfloat16 and bias.shape[0] > both.shape[1]:
            bias = bias[: both.shape[1]]  # bf16's blocked KMT product: the first block's columns (their bias is 0)
        if name in ("st", "kmt"):
            fn = compiled_coder_scores(name, both.dtype) if compiled else None
            if fn is not None:
                try:
                    return fn(both, bias, quad_pos, quad_neg, name, k, float(self.coder.tau), *parts)
                except Exception as err:  # noqa: BLE001 - no working compiler: warn once, then eager
                    _compile_failed(err)
            return _coder_scores(both, bias, quad_pos, quad_neg, name, k, float(self.coder.tau), *parts)
        return self._omp_scores(_biased_block(both, bias, 0, k), quad_pos, quad_neg, compiled)

    def _omp_scores(self, corr: torch.Tensor, quad_pos: torch.Tensor, quad_neg: torch.Tensor, compiled: bool) -> torch.Tensor:
        """OMP scores ``(n, 4)`` of correlations ``corr`` ``(n, K)``, :data:`_OMP_ROWS` rows per
        kernel call (:func:`_omp_quadrant_scores`; compiled with ``compiled``), into one buffer of
        the kernel's rows ``V`` reused across calls in eager mode."""
        n, gamma = corr.shape[0], self.coder.n_nonzero_coefs
        out = torch.empty(n, quad_pos.shape[1], dtype=corr.dtype, device=corr.device)
        fn = compiled_omp_scores() if compiled else None
        buffer = None
        for lo in range(0, n, _OMP_ROWS):
            block = corr[lo : lo + _OMP_ROWS]
            m = block.shape[0]
            if fn is not None:
                if m < _MIN_COMPILED_ROWS:  # sizes 0 and 1 would build kernels of their own
                    block = torch.cat([block, block[:1].expand(_MIN_COMPILED_ROWS - m, -1)])
                try:
                    out[lo : lo + m] = fn(block, self.gram, quad_pos, quad_neg, gamma)[:m]
                    continue
                except Exception as err:  # noqa: BLE001 - no working compiler: warn once, then eager
                    _compile_failed(err)
                    fn = None
            if buffer is None:
                buffer = self._omp_buffer(gamma, corr)
            out[lo : lo + m] = _omp_quadrant_scores(block[:m], self.gram, quad_pos, quad_neg, gamma, buffer)
        return out

    def _omp_buffer(self, gamma: int, like: torch.Tensor) -> torch.Tensor:
        """The eager OMP kernel's scratch ``(γ, _OMP_ROWS, K)``, kept across calls (a fresh one
        per chunk is paged in each time)."""
        shape = (gamma, _OMP_ROWS, like.shape[1])
        buf = self.__dict__.get("_omp_scratch")
        if buf is None or buf.shape != shape or buf.dtype != like.dtype or buf.device != like.device:
            buf = self.__dict__["_omp_scratch"] = like.new_empty(shape)
        return buf

    def score_positions(
        self,
        samples: torch.Tensor,
        valid: torch.Tensor,
        rows: torch.Tensor,
        cols: torch.Tensor,
        *,
        precision: str = "float32",
        chunk: int = 4096,
        compiled: bool = False,
        turned: bool = False,
        entry_mask: torch.Tensor | None = None,
        mask_index: torch.Tensor | None = None,
        stats: dict | None = None,
    ) -> torch.Tensor:
        """Quadrant scores of chosen positions of a block: ``forward(samples, valid)[0, :, rows, cols].T``
        (up to rounding), coding only those positions: the fast detector's matmul path.

        With ``turned``, each patch is also scored turned a quarter turn: the patch whose entry
        ``(i, j)`` is this one's entry ``(p - 1 - j, i)``, from the same gathered rows and one
        matmul with the weights ``[W | W_t]``. A ``(θ, L)`` map and the ``(θ - 90°, L)`` map
        sample the same lattice points, and this is how each of their patches reads the other's
        (:class:`~dlsr_torch.detection.fast.FastDetector` scores the two maps from one set of
        samples).

        The samples are filled (invalid -> ``μ_c``), centred (``- μ_c``), stripped of the gray
        channel when it is the BT.601 mix of R, G, B to their rounding (:meth:`_gray_folds`;
        its weights then act through R, G, B: one eighth less matmul depth, about 3 % of a
        Cornell detection) and made channel-last once per block, so each patch is ``p``
        contiguous runs of ``p C`` values, gathered straight into the rows of a chunk; the rows go through one folded matmul per ``chunk``
        and the coder's elementwise steps run in place on it while it is in cache.

        ``precision``:

        * ``"float32"``: float32 matmul;
        * ``"bf16x3"``: the map is split once into bfloat16 ``hi`` and ``lo = bf16(x - hi)``, the
          weights likewise, and the product ``x_hi W_hi + x_hi W_lo + x_lo W_hi`` is one bfloat16
          matmul of three times the depth, products exact and summed in float32, the result
          rounded to bfloat16 once: on AMX CPUs about 3x the float32 rate, window sums within
          ~1e-3 of float64 on Cornell models (2.7e-4 to 8e-4 of the largest measured, most of it
          that output rounding; plain bfloat16: ~1e-3 to 1e-2, because the whitened filters'
          large weights cancel and their rounding does not);
        * ``"bf16"``: one bfloat16 matmul of ``x_hi W_hi`` (the map and the weights rounded to
          bfloat16 once, products summed in float32, the result rounded to bfloat16): a third of
          bf16x3's depth, so about 4x the float32 rate on CPUs with native bfloat16 dot products
          (AVX-512 BF16 or AMX), with scores off by ~1e-2 of their spread on Cornell models;
        * ``"mixed"``: KMT's correlations in float32 and its ``‖y‖²`` columns in bf16 (other
          coders: float32).

        Args:
            samples: ``(1, C, H, W)`` raw channel values.
            valid: ``(1, 1, H, W)`` float or bool, 1 = valid.
            rows, cols: ``(N,)`` int64 top-left sample of each position, ``0 <= rows <= H - p``,
                ``0 <= cols <= W - p``.
            precision: see above (``"auto"`` is resolved by the detector).
            compiled: run the ST / KMT steps after the matmul (:func:`compiled_coder_scores`),
                and OMP's kernel (:func:`compiled_omp_scores`), through ``torch.compile``; falls
                back to eager with a warning when compiling fails.
            turned: also score every patch turned a quarter turn (see above).
            entry_mask: ``(N, p, p)`` bool, the entries of each patch that count; the others
                are treated as invalid samples (set to ``μ_c``, left out of a ``patch_norm``'s
                statistics and of the any-valid rule). The fast detector scores the patches that
                straddle the edge of a candidate's padding band this way, as the exact crop
                masks the band. None: every entry.
            mask_index: ``(N,)`` int64: ``entry_mask`` is then ``(V, p, p)``, one mask per
                variant, and position ``i`` keeps the entries of ``entry_mask[mask_index[i]]``.
                The same as passing ``entry_mask[mask_index]``, without sorting the ``N`` masks
                into variants first (about 1 s per million positions); positions sorted by
                ``mask_index`` need no reordering either.
            chunk: positions per matmul. 4096: on 2 threads the bf16x3 matmul runs at about
                half its rate with 1024 rows (1.4 against 2.8 TFLOP/s here), and a detection
                took 18 % less time (2026-12-16, 4 Cornell images).
            stats: a dict to which ``"flops"`` (:meth:`flops` of the rows as multiplied: without
                the gray channel when it folds, only the kept entries of a masked patch, both
                orientations with ``turned``) and ``"positions"`` (patches coded, a turned one
                counting apart) are added; None: not counted.

        Returns:
            ``(N, 4)`` scores in the dtype of ``samples`` (0 where the patch has no valid
            sample); ``turned``: ``(N, 8)``, the patches' scores then the turned patches'.

        Raises:
            ConfigError: a coder other than ST, KMT, OMP, or an unknown precision.
            ValueError: a position whose patch is not inside the block.
        """
        if self.coder.name not in EXPORTABLE_CODERS:
            raise ConfigError(f"the matmul path runs the st, kmt and omp coders, not {self.coder.name!r}")
        if precision not in PRECISIONS or precision == "auto":
            raise ConfigError(f"precision must be one of {', '.join(q for q in PRECISIONS if q != 'auto')}, got {precision!r}")
        p = self.patch_size
        h, w = samples.shape[2], samples.shape[3]
        check_shape(rows, "rows", ("N",))
        check_shape(cols, "cols", (rows.shape[0],))
        if rows.numel() and (int(rows.min()) < 0 or int(cols.min()) < 0 or int(rows.max()) > h - p or int(cols.max()) > w - p):
            # a negative index would read a patch wrapped onto the previous row, not fail
            raise ValueError(f"positions must have 0 <= rows <= {h - p} and 0 <= cols <= {w - p} (a {h} x {w} block, p = {p}), got rows "
                             f"[{int(rows.min())}, {int(rows.max())}] and cols [{int(cols.min())}, {int(cols.max())}]")
        v = valid.to(samples.dtype)
        mean = self.channel_mean.to(samples.dtype)[:, None, None]
        x = torch.where(v[0] > 0.5, samples[0], mean).sub_(mean)  # (C, H, W), centred; invalid -> 0
        n_all = rows.shape[0]
        groups = [(0, n_all, None)]  # (start, end, kept block (i0, i1, j0, j1) or None)
        order = None
        if entry_mask is None and mask_index is not None:
            raise ConfigError("mask_index picks rows of an entry_mask (V, p, p); entry_mask is None")
        if entry_mask is None:
            count = box_count(v[0, 0] > 0.5, p, p)[rows, cols]  # valid samples per patch
            keep = None
        else:
            masks, mask_id = _mask_variants(entry_mask, mask_index, n_all, p)
            # positions sorted by their mask: each run of one mask whose kept entries form a
            # block of lines and columns multiplies only those entries by their weights' rows
            if n_all > 1 and not bool((mask_id[1:] >= mask_id[:-1]).all()):
                order = torch.argsort(mask_id, stable=True)
                rows, cols, mask_id = rows[order], cols[order], mask_id[order]
            ends = torch.bincount(mask_id, minlength=masks.shape[0]).cumsum(0).tolist()
            blocks = [_mask_block(m.reshape(p, p)) for m in masks]
            groups = [(g0, g1, blocks[g]) for g, (g0, g1) in enumerate(zip([0] + ends[:-1], ends)) if g1 > g0]
            keep = masks[mask_id]  # (N, p²)
            count = _kept_valid_count(v[0, 0] > 0.5, rows, cols, mask_id, keep, blocks, p)
        gray = self._gray_folds(x)
        if gray:
            x = torch.cat([x[:3], x[4:]])  # the gray channel's weights are on R, G, B (_row_weights)
        c_in = x.shape[0]  # channels the matmul multiplies (before any bf16x3 split)
        rebuild = partial = None
        if self.patch_norm != "none":
            # patches with 0 < count < p² valid samples: the rows rebuild() writes, and how many
            # of them precede each position
            some = (count > 0) & (count < p * p)
            rebuild = self._row_builder(x, some.nonzero().squeeze(1), v, p, compiled, keep)
            partial = F.pad(some.cumsum(0), (1, 0))
        split = bf16_terms(precision)  # bfloat16 terms per entry: 3 (bf16x3), 1 (bf16) or 0
        # "standardize" gathers full-precision rows and standardizes them per row (each row its
        # own scale, so the bfloat16 split comes after); the others gather rows ready for the matmul
        standardize = self.patch_norm == "standardize"
        c3 = split * x.shape[0] if split and not standardize else x.shape[0]  # map channels: [hi | hi | lo] for bf16x3
        row_dtype = torch.bfloat16 if split else x.dtype
        run = p * c3  # one patch row: p pixels x C' channels, contiguous
        std_rows = self._std_rows(compiled) if standardize else None
        if split and not standardize:
            x = _bf16_split(x, split, 0)  # (split C, H, W)
        flat = x.permute(1, 2, 0).contiguous().reshape(-1)  # channel-last (H, W, C')
        n_start = (h - p) * w + (w - p) + 1  # flat offsets r W + c of possible top-left samples
        slabs = [flat[i * w * c3 :].as_strided((n_start, run), (c3, 1)) for i in range(p)]  # overlapping views
        base = rows * w + cols
        # any valid sample in the p x p patch: a box count (two running sums), read at the positions
        any_valid = (count > 0).to(samples.dtype)
        out = torch.empty(rows.shape[0], 8 if turned else 4, dtype=samples.dtype, device=samples.device)
        # one rows buffer and one product buffer for all chunks (the first chunk is the largest)
        n_max = -(-min(chunk, rows.shape[0]) // _ROW_QUANTUM) * _ROW_QUANTUM
        rows_all = torch.empty(n_max, p * run, dtype=x.dtype if standardize else row_dtype, device=x.device)
        width = self._row_weights(precision, turned, gray)[1].shape[1]
        prod_all = None if precision == "mixed" else torch.empty(n_max, width, dtype=row_dtype, device=x.device)
        for g0, g1, block in groups:
            kept = sub = None
            if block is not None:
                i0, i1, j0, j1 = block
                # the block's entries in the final row layout (cpix values per pixel), and for
                # rows gathered ready for the matmul, the sub-runs of its lines
                cpix = split * c3 if split and standardize else c3
                pix = (torch.arange(i0, i1, device=x.device)[:, None] * p + torch.arange(j0, j1, device=x.device)[None, :]).reshape(-1)
                kept = (pix[:, None] * cpix + torch.arange(cpix, device=x.device)[None, :]).reshape(-1)
                if rebuild is None and not standardize:
                    sub = [flat[i * w * c3 + j0 * c3 :].as_strided((n_start, (j1 - j0) * c3), (c3, 1)) for i in range(i0, i1)]
            for c0 in range(g0, g1, chunk):
                b = base[c0 : min(c0 + chunk, g1)]
                n = b.shape[0]
                # rows padded to a multiple of _ROW_QUANTUM (repeating the first position): oneDNN
                # compiles a kernel per matmul shape (~10 ms each), so few distinct shapes, once each
                n_pad = -(-n // _ROW_QUANTUM) * _ROW_QUANTUM
                if n_pad > n:
                    b = torch.cat([b, b[:1].expand(n_pad - n)])
                if sub is not None:  # only the kept entries: no zeros to multiply
                    run_k = sub[0].shape[1]
                    buf = rows_all.view(-1)[: n_pad * run_k * len(sub)].view(n_pad, run_k * len(sub))
                    for i, slab in enumerate(sub):
                        torch.index_select(slab, 0, b, out=buf[:, i * run_k : (i + 1) * run_k])
                    both, parts = self._folded(buf, precision, turned, gray, out=None if prod_all is None else prod_all[:n_pad], kept=kept)
                else:
                    buf = rows_all[:n_pad]
                    if rebuild is not None and int(partial[c0 + n] - partial[c0]) == n:
                        # rebuild() writes every row of this chunk (patches with some entry
                        # invalid or dropped, as on a band's edge): nothing to gather first
                        if standardize and split:  # the rows std_rows() would have made: bfloat16 terms
                            buf = torch.zeros(n_pad, split * buf.shape[1], dtype=torch.bfloat16, device=buf.device)
                        else:
                            buf.zero_()
                    else:
                        for i, slab in enumerate(slabs):
                            torch.index_select(slab, 0, b, out=buf[:, i * run : (i + 1) * run])
                        if keep is not None:  # the dropped entries as invalid samples: 0 once centred
                            buf[:n].view(n, p * p, -1).mul_(keep[c0 : c0 + n, :, None].to(buf.dtype))
                        if standardize:
                            buf = std_rows(buf, split)  # exact for fully valid patches; rebuild() redoes the others
                    if rebuild is not None:
                        rebuild(buf, b, c0, n, split)
                    if kept is not None:
                        buf = buf[:, kept]  # the rebuilt rows are 0 off the block
                    both, parts = self._folded(buf, precision, turned, gray, out=None if prod_all is None else prod_all[:n_pad], kept=kept)
                scores = self._scores_of(both, precision, compiled, turned, gray, parts)
                out[c0 : c0 + n] = scores[:n].to(out.dtype) * any_valid[c0 : c0 + n, None]
                if stats is not None:
                    n_code = n * (2 if turned else 1)
                    depth = c_in * (p * p if block is None else (block[1] - block[0]) * (block[3] - block[2]))
                    # _folded ran KMT's norm columns in blocks (_norm_plan) when it returned the further blocks
                    stats["flops"] = stats.get("flops", 0.0) + self.flops(n_code, depth=depth, gray=gray, blocked=bool(parts))
                    stats["positions"] = stats.get("positions", 0) + n_code
        if order is not None:
            out = torch.empty_like(out).index_copy_(0, order, out)
        return out

    def _row_builder(self, x: torch.Tensor, todo: torch.Tensor, v: torch.Tensor, p: int, compiled: bool,
                     keep: torch.Tensor | None = None):
        """For a ``patch_norm``: a function ``build(buf, base, c0, n, split)`` that writes the
        rows of a chunk's patches as the normalized patch ``valid ⊙ (x̃ - ν) / s`` (module
        docstring; ``s = 1`` for ``"center"``; :func:`normalized_rows`, compiled with
        ``compiled``), which the ``Π``-folded weights map exactly: the rows ``todo`` (sorted
        positions), the patches with ``0 < n < p²`` valid samples. The others are exact as
        gathered (``"center"``) or as :meth:`_std_rows` made them (``"standardize"``); a patch
        with no valid sample scores 0 whatever its row. ``x`` ``(C, H, W)`` centred samples
        (invalid 0), ``v`` ``(1, 1, H, W)`` validity, ``keep`` ``(N, p²)`` bool the entries each
        position keeps (``entry_mask``) or None. ``split``: write rows of that many bfloat16
        terms (:func:`bf16_terms`)."""
        c, h, w = x.shape
        xs = x.permute(1, 2, 0).reshape(h * w, c).contiguous()  # channel-last, full precision
        vs = (v[0, 0] > 0.5).to(x.dtype).reshape(-1).contiguous()
        offsets = _patch_offsets(p, w, x.device)
        standardize = self.patch_norm == "standardize"
        inv_var = self.channel_std.to(x.dtype).square().reciprocal()
        eps = self.patch_eps

        def rows_of(b: torch.Tensor, split: int, kp: torch.Tensor | None) -> torch.Tensor:
            m = b.shape[0]
            if compiled and m < _MIN_COMPILED_ROWS:
                # torch.compile specializes sizes 0 and 1 even with dynamic shapes: a chunk with a
                # single such patch would build a kernel of its own (seconds, inside a detection)
                b = torch.cat([b, b[:1].expand(_MIN_COMPILED_ROWS - m)])
                kp = None if kp is None else torch.cat([kp, kp[:1].expand(_MIN_COMPILED_ROWS - m, -1)])
            if kp is None:
                out = _call("rows", normalized_rows, compiled, xs, vs, b, offsets, inv_var, eps, standardize, split)
            else:
                out = _call("rows_kept", normalized_rows, compiled, xs, vs, b, offsets, inv_var, eps, standardize, split, kp)
            return out[:m]

        def build(buf: torch.Tensor, base: torch.Tensor, c0: int, n: int, split: int) -> None:
            lo, hi = torch.searchsorted(todo, torch.tensor([c0, c0 + n], device=todo.device)).tolist()
            if hi > lo:
                local = todo[lo:hi] - c0  # rows of this chunk
                kp = None if keep is None else keep[todo[lo:hi]].to(x.dtype)
                buf[local] = rows_of(base[local], split, kp).to(buf.dtype)

        return build

    def _std_rows(self, compiled: bool):
        """``rows_of(rows, split)``: :func:`standardized_rows` of a chunk's gathered rows with this
        model's ``σ`` and ``eps`` (compiled with ``compiled``, eager once compiling failed)."""
        inv_var = self.channel_std.square().reciprocal()
        eps = self.patch_eps

        def rows_of(rows: torch.Tensor, split: int) -> torch.Tensor:
            return _call("std_rows", standardized_rows, compiled, rows, inv_var.to(rows.dtype), eps, split)

        return rows_of

    @torch.no_grad()
    def warm_up(self, precision: str = "float32", turned: Sequence[bool] = (False, True)) -> None:
        """Builds the compiled kernels :meth:`score_positions` may run with ``compiled=True``
        (:func:`_compiled`: the coder's steps, with and without KMT's further norm blocks, and
        for a ``patch_norm`` the rows of fully and partly valid patches, with and without entry
        masks), on a small synthetic block, so that no later call pays torch.compile's build
        (seconds each). Which kernels a call runs depends on its data: a detection whose every
        patch is fully valid builds only some of them, and the next image with a depth hole
        built the others while it was timed (2026-12-24, 1 thread: 4.5 s).

        The block's channels are drawn around the model's channel means, with the gray channel
        the BT.601 mix of R, G, B as :func:`dlsr_torch.channels.rgbd_to_channels` makes it (so
        the matmul's gray fold, :meth:`_gray_folds`, is as on real samples), and a corner of
        invalid samples: positions with no, some and every sample valid.

        Args:
            precision: as :meth:`score_positions` will be called with.
            turned: the ``turned`` values it will be called with.
        """
        p, c = self.patch_size, self.n_channels
        dtype, dev = self.channel_mean.dtype, self.channel_mean.device
        # not square, and no two sizes alike: torch.compile's first trace would otherwise assume
        # the equality ("duck sizing") and build again for the first block that breaks it
        height, width = p + 14, p + 19
        g = torch.Generator().manual_seed(0)
        noise = torch.randn(c, height, width, generator=g, dtype=dtype)
        x = self.channel_mean.cpu()[:, None, None] + self.channel_std.cpu()[:, None, None] * noise  # (C, H, W)
        if c == 8:
            w = _GRAY_WEIGHTS
            x[3] = w[0] * x[0] + w[1] * x[1] + w[2] * x[2]
        valid = torch.ones(1, 1, height, width, dtype=dtype)
        valid[..., : p + 1, : p + 1] = 0.0  # a hole: patches with no, some and all samples valid
        x, valid = x[None].to(dev), valid.to(dev)
        n_r, n_c = height - p + 1, width - p + 1
        pos = torch.arange(n_r * n_c, device=dev)
        rows, cols = pos // n_c, pos % n_c
        # 300 positions in chunks of 256: a chunk that fills the product buffer and one that
        # does not (the compiled coder's first trace tells the two apart)
        chunk = 2 * _ROW_QUANTUM
        for t in turned:
            self.score_positions(x, valid, rows, cols, precision=precision, chunk=chunk, compiled=True, turned=bool(t))
        # a padding band's edge: patches with their first line or last column masked, in runs of
        # 100 and 200 positions (again one short chunk and one full)
        masks = torch.ones(2, p, p, dtype=torch.bool, device=dev)
        masks[0, 0, :] = False
        masks[1, :, -1] = False
        self.score_positions(x, valid, rows, cols, precision=precision, chunk=chunk, compiled=True, entry_mask=masks,
                             mask_index=(pos % 3 != 0).long())

    def score_block(self, samples: torch.Tensor, valid: torch.Tensor, *, step: int = 1, precision: str = "float32") -> torch.Tensor:
        """:meth:`forward` for one block through the matmul path, at every ``step``-th position.

        Args:
            samples: ``(1, C, H, W)`` raw channel values.
            valid: ``(1, 1, H, W)`` float, 1 = valid.
            step: position step along both axes (1 = every position, as :meth:`forward`).
            precision: see :meth:`score_positions`.

        Returns:
            ``(4, h', w')`` scores of positions ``(step i, step j)``,
            ``h' = ceil((H - p + 1) / step)``.
        """
        p = self.patch_size
        r = torch.arange(0, samples.shape[2] - p + 1, step, device=samples.device)
        c = torch.arange(0, samples.shape[3] - p + 1, step, device=samples.device)
        rr, cc = torch.meshgrid(r, c, indexing="ij")
        s = self.score_positions(samples, valid, rr.reshape(-1), cc.reshape(-1), precision=precision)
        return s.T.reshape(4, r.shape[0], c.shape[0])

    def extra_repr(self) -> str:
        return (
            f"coder={self.coder.extra_repr()}, n_atoms={self.n_atoms}, n_channels={self.n_channels}, "
            f"patch_size={self.patch_size}, exportable={self.exportable}"
        )
