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

The ST, KMT and OMP paths use convs, elementwise ops, max-pooling, argmax and gathers only, with
no data-dependent control flow, so :class:`QuadrantScoreNet` exports to ONNX as it is
(:func:`dlsr_torch.export.export_onnx`); the generic path calls iterative solvers and does not.

Symbols: B blocks, C channels, p patch side, P = C p², K atoms, H x W samples per block, and
``h = H - p + 1``, ``w = W - p + 1`` positions.
"""

from __future__ import annotations

import contextlib
import functools
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from dlsr_torch.coding.natural import Coder
from dlsr_torch.errors import ConfigError, check_float, check_same_device, check_shape

__all__ = ["EXPORTABLE_CODERS", "PRECISIONS", "QuadrantScoreNet", "kmeans_triangle_maps", "matmul_precision", "quadrant_scores"]

#: coders whose per-position path is a fixed graph of standard ops (ONNX-exportable)
EXPORTABLE_CODERS = ("st", "kmt", "omp")

#: precisions of the folded matmul of :meth:`QuadrantScoreNet.score_rows`
PRECISIONS = ("auto", "float32", "mixed", "bf16")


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
    """``"auto"`` -> ``"mixed"`` on a CPU with AMX, else ``"float32"``; other values as given."""
    if precision not in PRECISIONS:
        raise ConfigError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision == "auto":
        return "mixed" if device.type == "cpu" and _has_bf16_matmul() else "float32"
    return precision


@contextlib.contextmanager
def matmul_precision(precision: str):
    """Run float32 CPU matmuls in ``precision``: ``"bf16"`` sets oneDNN's float32 math mode to
    bfloat16 (inputs rounded to bfloat16's 8-bit mantissa, products summed in float32; on
    AMX about 5x the float32 rate here), ``"float32"`` leaves them alone. Restored on exit."""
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
    ):
        super().__init__()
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
        self.n_atoms, self.n_channels, self.patch_size = k_atoms, n_ch, p
        self.register_buffer("weight", weight)
        self.register_buffer("bias", bias)
        self.register_buffer("quad_weights", quad_weights)
        self.register_buffer("quad_bias", quad_bias)
        self.register_buffer("channel_mean", channel_mean)
        self.register_buffer("dictionary", dictionary)
        self.register_buffer("atom_sq", dictionary.square().sum(dim=1))
        self.register_buffer("gram", dictionary @ dictionary.T)
        # the same folded weights as rows of a matmul: patch entries in conv order (c, i, j)
        self.register_buffer("weight_rows", weight.reshape(weight.shape[0], -1).T.contiguous(), persistent=False)
        self.register_buffer("quad_pos", quad_weights[:, :k_atoms].T.contiguous(), persistent=False)  # (K, 4)
        self.register_buffer("quad_neg", quad_weights[:, k_atoms:].T.contiguous(), persistent=False)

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
        )

    @property
    def exportable(self) -> bool:
        """True when the coder's path is a fixed graph (``EXPORTABLE_CODERS``)."""
        return self.coder.name in EXPORTABLE_CODERS

    def flops(self, n_positions: int) -> float:
        """Multiply-adds x 2 run for ``n_positions`` output positions (the iterative solvers of
        the generic path are not counted)."""
        k, n = self.n_atoms, float(n_positions)
        fl = 2.0 * self.weight[0].numel() * self.weight.shape[0] * n  # the folded conv
        name = self.coder.name
        if name == "st":
            fl += 2.0 * k * n
        elif name == "omp":
            # per step: argmax and correlation update over K, Cholesky growth over j atoms
            fl += n * sum(4.0 * k * (j + 1) + 2.0 * j * j for j in range(self.coder.n_nonzero_coefs))
        elif name == "kmt":
            fl += 2.0 * (self.weight.shape[0] - k) * n + 6.0 * k * n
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
        both = F.conv2d(x, self.weight, self.bias)  # (B, K [+ P], h, w): the folded conv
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
    def score_rows(self, rows: torch.Tensor, any_valid: torch.Tensor, *, precision: str = "float32", chunk: int = 2048) -> torch.Tensor:
        """Quadrant scores of positions given as patch rows: the same numbers as :meth:`forward`
        (up to rounding), computed as one matmul per chunk of positions, with the coder's
        elementwise steps done in place on the chunk while it is in cache.

        Args:
            rows: ``(N, P)`` raw patches, entries in conv order ``(c, i, j)``, invalid samples
                already set to the channel mean.
            any_valid: ``(N,)`` 1 where the patch has a valid sample, else 0.
            precision: ``"float32"``, ``"bf16"`` (see :func:`matmul_precision`) or
                ``"mixed"``: KMT's correlations in float32 and its ``‖y‖²`` columns in bf16
                (other coders: float32).
            chunk: positions per matmul.

        Returns:
            ``(N, 4)`` scores. Only for the ST, KMT and OMP coders.
        """
        name, k = self.coder.name, self.n_atoms
        if name not in EXPORTABLE_CODERS:
            raise ConfigError(f"score_rows runs the st, kmt and omp coders, not {name!r}")
        out = torch.empty(rows.shape[0], 4, dtype=rows.dtype, device=rows.device)
        for c0 in range(0, rows.shape[0], chunk):
            r = rows[c0 : c0 + chunk]
            if precision == "mixed" and name == "kmt":
                # correlations in float32; the whitened patch, needed only for ||y||^2 (a shift
                # common to all K distances, which mean(z) - z_k mostly cancels), in bf16
                both = torch.empty(r.shape[0], self.weight_rows.shape[1], dtype=r.dtype, device=r.device)
                torch.addmm(self.bias[:k], r, self.weight_rows[:, :k], out=both[:, :k])
                with matmul_precision("bf16"):
                    both[:, k:] = torch.addmm(self.bias[k:], r, self.weight_rows[:, k:])
            else:
                with matmul_precision("bf16" if precision == "bf16" else "float32"):
                    both = torch.addmm(self.bias, r, self.weight_rows)  # (n, K [+ P])
            corr = both[:, :k]
            if name == "st":
                tau = self.coder.tau
                pos = (corr - tau).clamp_min_(0.0)
                neg = corr.neg_().sub_(tau).clamp_min_(0.0)
                s = pos @ self.quad_pos + neg @ self.quad_neg
            elif name == "kmt":
                y = both[:, k:]
                z = corr.mul_(-2.0).add_(y.square().sum(dim=1, keepdim=True)).add_(self.atom_sq).clamp_min_(0.0).sqrt_()
                w = z.sub_(z.mean(dim=1, keepdim=True)).neg_().clamp_min_(0.0)  # mean(z) - z_k, >= 0
                s = w @ self.quad_pos
            else:
                from dlsr_torch.coding.unrolled_omp import _unrolled

                codes = _unrolled(corr.T[None, :, :, None], self.gram, self.coder.n_nonzero_coefs)[0, :, :, 0].T
                s = codes.clamp_min(0.0) @ self.quad_pos + (-codes).clamp_min(0.0) @ self.quad_neg
            out[c0 : c0 + chunk] = s * any_valid[c0 : c0 + chunk, None]
        return out

    def score_block(self, samples: torch.Tensor, valid: torch.Tensor, *, step: int = 1, precision: str = "float32") -> torch.Tensor:
        """:meth:`forward` for one block through :meth:`score_rows`, at every ``step``-th position.

        Args:
            samples: ``(1, C, H, W)`` raw channel values.
            valid: ``(1, 1, H, W)`` float, 1 = valid.
            step: position step along both axes (1 = every position, as :meth:`forward`).
            precision: see :func:`matmul_precision`.

        Returns:
            ``(4, h', w')`` scores of positions ``(step i, step j)``,
            ``h' = ceil((H - p + 1) / step)``.
        """
        p = self.patch_size
        v = valid.to(samples.dtype)
        x = torch.where(v > 0.5, samples, self.channel_mean[None, :, None, None])[0]
        patches = x.unfold(1, p, step).unfold(2, p, step)  # (C, h', w', p, p): views, no im2col kernel
        hh, ww = patches.shape[1], patches.shape[2]
        rows = patches.permute(1, 2, 0, 3, 4).reshape(hh * ww, -1)
        any_valid = F.max_pool2d(v, p, stride=step)[0, 0].reshape(-1)
        return self.score_rows(rows, any_valid, precision=precision).T.reshape(4, hh, ww)

    def extra_repr(self) -> str:
        return (
            f"coder={self.coder.extra_repr()}, n_atoms={self.n_atoms}, n_channels={self.n_channels}, "
            f"patch_size={self.patch_size}, exportable={self.exportable}"
        )
