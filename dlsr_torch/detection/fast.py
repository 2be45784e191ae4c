r"""The fast grasp detector: the trained recognition model run as convolutions over shared maps.

Trottier, Giguère, Chaib-draa (WACV 2017) detect grasps by scoring every candidate rectangle of
a search grid with the recognition model (:class:`dlsr_torch.detection.exact.ExactDetector`):
one crop, 361 patches and 361 sparse codes per candidate, minutes per image. Candidates overlap
heavily, so almost all that work is repeated. This detector does it once per map:

1. For each angle ``θ`` and long side ``L = max(w, h)`` of the grid, the 8 channels and the mask
   of the search region are resampled (bilinear ``grid_sample``, as :mod:`dlsr_torch.crops`) on
   a lattice of spacing ``s = L / S`` aligned with ``u = (cos θ, sin θ)`` (columns) and
   ``v = (-sin θ, cos θ)`` (rows): lattice point ``(b, a)`` is the image point ``a s u + b s v``.
   A candidate of long side ``L`` at angle ``θ`` whose centre is
   ``(a₀ + S/2 - ½) s u + (b₀ + S/2 - ½) s v`` sees exactly the ``S x S`` window at ``(b₀, a₀)``
   of that map: the same samples as its crop. Invalid samples get the standardizer's channel
   mean, so they standardize to exactly 0 as masked entries do in the exact pipeline.

   The ``(θ - 90°, L)`` map has ``u' = -v`` and ``v' = u``: the same lattice points, its
   ``(b, a)`` being this map's ``(-a, b)``, and each of its patches is one of this map's patches
   turned a quarter turn (its entry ``(i, j)`` is entry ``(p - 1 - j, i)``). So the two maps are
   sampled and gathered once and coded by one matmul with the weights and their turned copy
   (``quarter_turns``; the paper's angles 0°..165° form six such pairs per ``L``).
2. The folded conv (:func:`~dlsr_torch.detection.folding.whitened_conv`) gives every position's
   correlations; the coder runs per position: ST is a soft threshold, KMT the
   triangle from ``‖y‖² - 2 a + ‖d‖²`` (``‖y‖²`` from the whitening conv), OMP the
   :class:`~dlsr_torch.coding.UnrolledOMP` layer on the correlations and the Gram; LARS and the
   masked coders get every position's whitened patch (and mask) through the library coder.
3. With the SVM folded into per-quadrant weights
   (:func:`~dlsr_torch.detection.folding.svm_quadrant_weights`), each position gets four scores
   ``s_q = ω_q · [max(w, 0), max(-w, 0)]``; a position whose patch has no valid pixel gets 0,
   as the exact pooling skips such patches.
   Steps 2 and 3 (with the mean fill of step 1 and the any-valid rule) are one module,
   :class:`~dlsr_torch.detection.scorer.QuadrantScoreNet` (``self.scorer``): the per-position
   model, the graph :func:`dlsr_torch.export.export_onnx` writes for ST, KMT and OMP. The
   detector runs the same numbers as matmuls over the positions it needs
   (:meth:`~dlsr_torch.detection.scorer.QuadrantScoreNet.score_positions`: each patch gathered
   from a channel-last map into a row, the coder in place while a chunk of rows is in cache),
   in ``precision`` (float32, or on AMX CPUs ``bf16x3``: bfloat16 matmuls of split operands; ``bf16``,
   one bfloat16 pass, is an opt-in approximation).
4. Every candidate's score is ``β`` plus the quadrant-weighted sums of ``s_q`` over its window,
   from summed-area tables (:func:`~dlsr_torch.detection.integral.quadrant_window_sums`), with the
   ½-weight centre line of :class:`~dlsr_torch.pooling.QuadrantSumPool`.

Approximations (the only differences from the exact pipeline):

* **Centre snapping.** A candidate's centre is moved to the nearest lattice centre of its map:
  at most ``L / (2S)`` pixels along each of ``u`` and ``v`` (≤ 1.9 px for ``L = 90``,
  ``S = 24``). Candidates whose centres are on the lattice are not moved.
* **The padding band** (unless ``exact_band``). For ``w != h`` the exact crop zeroes (masks)
  the pixels outside the rectangle, so patches that straddle the band edge are coded with some
  entries masked. By default a patch is counted when it overlaps the band (the exact pooling's
  rule: a patch with any valid entry counts), but it is coded with the image content it
  covers, band or not. For ``w == h`` there is no band and, with the centre on the lattice, the
  score is the exact one up to rounding.

  This is most of the difference between the two detectors. On three held-out Cornell images
  (NKM-N, image-wise fold 0), at the same snapped centres, ``w != h`` candidates differed from
  the exact pipeline by 0.80-0.96 on average, against score spreads of 1.1-1.3 (correlation
  0.53-0.56); centre snapping alone moves scores by about 0.1. With ``exact_band=True`` every
  line of patches that straddles a band edge is also coded with the band's entries masked
  (once per map position and mask, :meth:`FastDetector._band_corrections`), and its
  difference to the full patches is added to the window sums from prefix sums along the line:
  the scores are then the exact pipeline's at the snapped centres (within 2e-4 there). It
  codes about 5 times the positions of the default (the straddling lines of every window,
  up to 20 masks per position on large maps).

Another one is opt-in: a model whose coder has no matmul path (LARS, masked LARS, masked OMP)
can be run as a cascade, ``proposals`` ranking the grid and only the best ``rescore_top``
candidates scored by the model (:mod:`dlsr_torch.detection.cascade`).

Cost: only the map positions some candidate window covers are coded (the union of the
windows, row band by row band), at ``2 P K`` flops per position for the correlations (``+ 5/4 P²``
for KMT's norms, a triangular factor multiplied in four blocks (also in bf16), ``2 P²`` in
bf16x3; x3 in bf16x3; ``P`` becomes ``(C - 1) p²`` where the rows leave out the gray channel,
:meth:`~dlsr_torch.detection.scorer.QuadrantScoreNet.score_positions`). Windows of one
map overlap when ``L`` exceeds the centre stride, so large ``L`` share most of their work, and
every ``(w, h)`` with the same ``max(w, h)`` shares one map; a map of ``L <= stride`` shares
nothing across centres (its windows tile the plane), so the smallest ``L`` (spacing ``L/S``
below a pixel) dominates the flops; ``learned_sizes`` leaves it out where no training grasp is that
small (the 10 x 10 px squares on Cornell, about 40 % of the flops). A quarter-turn pair (``quarter_turns``) costs the flops of
its two maps but one grid sampling and one patch gather. ``info['gflop']`` and ``info['n_positions']`` report what ran.

Symbols: C = 8 channels, S crop side, p patch side, P = C p², K atoms, M candidates.
"""

from __future__ import annotations

import math
import time
from typing import Any, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from dlsr_torch._linalg import float32_matmul
from dlsr_torch.crops import MASK_TOLERANCE
from dlsr_torch.detection.candidates import DEFAULT_TOP_K, check_grid_values, scorable_candidates
from dlsr_torch.detection.consensus import DEFAULT_TEMPERATURE, check_consensus, rank_with_consensus
from dlsr_torch.detection.integral import box_any, quadrant_window_sums
from dlsr_torch.detection.prior import check_learned_sizes, check_size_prior
from dlsr_torch.detection.region import check_region_kwargs
from dlsr_torch.detection.types import Detections
from dlsr_torch.errors import ConfigError, DTypeError, check_shape

__all__ = ["FastDetector", "lattice_centres"]



def lattice_centres(rects: torch.Tensor, size: int = 24) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Snap candidate centres to the lattice of their ``(θ, L)`` map (see the module docstring).

    Args:
        rects: ``(M, 5)`` centre form ``(x, y, θ, w, h)``.
        size: ``S``.

    Returns:
        ``col`` ``(M,)`` and ``row`` ``(M,)`` int64, the lattice index of each candidate's window
        origin along ``u`` and ``v``, and ``snapped`` ``(M, 5)`` float64, the rectangles with the
        centre actually scored.
    """
    r = rects.double()
    th, big = r[:, 2], torch.maximum(r[:, 3], r[:, 4])
    s = big / size
    cos, sin = torch.cos(th), torch.sin(th)
    a = r[:, 0] * cos + r[:, 1] * sin  # coordinate along u
    b = -r[:, 0] * sin + r[:, 1] * cos  # along v
    col = torch.round(a / s + 0.5 - size / 2).long()
    row = torch.round(b / s + 0.5 - size / 2).long()
    ca = (col + size / 2 - 0.5) * s
    cb = (row + size / 2 - 0.5) * s
    snapped = r.clone()
    snapped[:, 0] = ca * cos - cb * sin
    snapped[:, 1] = ca * sin + cb * cos
    return col, row, snapped


def _band_edges(extent: torch.Tensor, big: torch.Tensor | float, size: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(any_in, first, last)`` ``(M,)`` each: whether some crop line of the rectangle's band is
    inside it, and the first and last such line. Crop pixel ``k`` is inside when
    ``|((k + ½)/S - ½) L| <= extent / 2`` (the float64 rule of :func:`dlsr_torch.crops.rectangle_band`)."""
    k = (torch.arange(size, dtype=torch.float64, device=extent.device) + 0.5) / size - 0.5
    big = big[:, None] if isinstance(big, torch.Tensor) else big
    inside = (k[None, :] * big).abs() <= 0.5 * extent[:, None]  # (M, S)
    return inside.any(dim=1), inside.double().argmax(dim=1), size - 1 - inside.flip(1).double().argmax(dim=1)


def _band_range(extent: torch.Tensor, big: torch.Tensor, size: int, patch_size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Window-relative half-open ranges of patch positions that overlap the rectangle's band
    (:func:`_band_edges`): patch ``r`` overlaps it when one of its pixels ``r .. r + p - 1`` is
    inside. The edges are found once per pair of a distinct ``extent`` and a distinct ``big`` (at
    most 81 on the paper's grid, against 30k-230k candidates) and gathered."""
    ext, ext_i = torch.unique(extent, return_inverse=True)
    bigs, big_i = torch.unique(big, return_inverse=True)
    if ext.numel() * bigs.numel() < extent.numel():
        grid = _band_edges(ext.repeat_interleave(bigs.numel()), bigs.repeat(ext.numel()), size)
        any_in, first, last = (t[ext_i * bigs.numel() + big_i] for t in grid)
    else:  # sides off a grid: as many pairs as candidates
        any_in, first, last = _band_edges(extent, big, size)
    n = size - patch_size + 1
    lo = (first - patch_size + 1).clamp_min(0)
    hi = (last + 1).clamp_max(n)
    zero = torch.zeros_like(lo)
    return torch.where(any_in, lo, zero), torch.where(any_in, hi, zero)


def _window_cover(starts: torch.Tensor, n: int) -> torch.Tensor:
    """``(H, W)`` bool: positions inside some ``n x n`` window whose origin is marked in
    ``starts (H, W)`` (bool, or integer with non-zero = an origin): a box count over the origins
    in rows ``y - n + 1 .. y`` and columns ``x - n + 1 .. x`` (:func:`box_any`)."""
    return box_any(F.pad(starts, (n - 1, 0, n - 1, 0)), n, n)


def _map_keys(theta: torch.Tensor, big: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The distinct ``(θ, L)`` pairs ``(G, 2)`` in lexicographic order and each candidate's pair
    index ``(M,)``: ``torch.unique(stack([theta, big], 1), dim=0, return_inverse=True)`` from
    1-D uniques (``unique(dim=0)`` compares rows one by one: ~0.1 s per Cornell image)."""
    th, th_i = torch.unique(theta, return_inverse=True)
    ls, l_i = torch.unique(big, return_inverse=True)
    keys, group = torch.unique(th_i * ls.numel() + l_i, return_inverse=True)
    return torch.stack([th[keys // ls.numel()], ls[keys % ls.numel()]], dim=1), group


def _check_proposals(model: Any, proposals: Any, rescore_top: int, consensus: int, top_k: int) -> None:
    """A proposal model fits ``model``'s crops and channels, has a matmul path, and is followed
    by re-scoring of at least the candidates the consensus reads and the detector returns (a
    ranking that mixed the two models' score scales would be neither's)."""
    from dlsr_torch.detection.exact import check_detector_model
    from dlsr_torch.detection.scorer import EXPORTABLE_CODERS

    check_detector_model(proposals)
    for key in ("crop_size", "patch_size", "n_channels"):
        if getattr(proposals.config, key) != getattr(model.config, key):
            raise ConfigError(f"proposals have {key} = {getattr(proposals.config, key)}, the model {getattr(model.config, key)}")
    if proposals.features.coder.name not in EXPORTABLE_CODERS:
        raise ConfigError(f"proposals must code with {', '.join(EXPORTABLE_CODERS)} (a matmul path), got {proposals.features.coder.name!r}")
    if rescore_top < 1:
        raise ConfigError(f"proposals rank the grid for the model: set rescore_top >= 1 (at least consensus = {consensus}) "
                          "so that the best candidates get the model's own scores")
    for name, n in (("consensus", consensus), ("top_k", top_k)):
        if n and n > rescore_top:
            raise ConfigError(f"rescore_top = {rescore_top} re-scores fewer candidates than {name} = {n}: the {name} would mix "
                              "proposal and model scores; set rescore_top >= max(consensus, top_k)")


class FastDetector(nn.Module):
    """Score a grid of grasp candidates with a trained :class:`~dlsr_torch.pipeline.GraspRecognizer`
    by convolutions over shared feature maps (see the module docstring for the method, its two
    approximations and its cost).

    Args:
        model: a fitted GraspRecognizer with 8 channels.
        stride: candidate centre spacing in pixels (of :func:`candidate_grid`).
        sizes: candidate widths and heights in pixels.
        angles_deg: candidate angles in degrees.
        top_k: how many detections to return.
        rescore_top: re-score the best ``rescore_top`` candidates exactly (the model on their
            float32 crops, as ``model.score_rectangles`` scores them, with this detector's
            ``intrinsics``; from the crops of their long sides,
            :func:`~dlsr_torch.detection.exact.exact_scores`) and re-rank them first,
            before the consensus (0 = off). On the 80 Cornell images (NKM-N, both 5-fold
            splits) 1000 gave the exact detector's top-1 on 79 of 80 images per split, for
            about 1.4 s more per image on 2 cores; 500 on 74-79, 300 on 72-76 (BENCHMARKS.md).
        region_kwargs: keyword arguments of :func:`dlsr_torch.detection.region.search_region`.
        intrinsics: the camera (None: Kinect v1 default), for the normals and the region.
        dtype: dtype of the maps and convolutions (float32; float64 for exactness checks).
        block: for the coders without a matmul path (LARS, masked) and a swapped-in scorer
            (ONNX): positions per side of the square blocks run through the scorer's
            ``forward`` (memory about ``block² (K + P)`` values); blocks no window touches are
            skipped.
        band: map rows per band of the matmul path (ST, KMT, OMP), which codes only the
            positions some candidate window covers, in chunks of 4096 rows; a band's samples
            take about ``(band + p) x (map width) x 20 C`` bytes.
        precision: of the folded matmul (ST, KMT, OMP): ``"float32"``; ``"bf16x3"``: bfloat16
            matmuls of split operands, ``x_hi W_hi + x_hi W_lo + x_lo W_hi`` (see
            :meth:`~dlsr_torch.detection.scorer.QuadrantScoreNet.score_positions`): on CPUs with
            AMX about 3x the float32 rate, window sums within ~1e-3 of the float64 ones (2.7e-4
            and 8e-4 measured on K = 32 Cornell models without and with ``patch_norm``; the
            products' bfloat16 output rounding is most of it; float32: ~1e-7); ``"bf16"``: one
            bfloat16 matmul ``x_hi W_hi`` (a third of bf16x3's depth: about 4x the float32 rate
            on CPUs with AVX-512 BF16 or AMX): scores move by up to ~5 % of the largest (on
            Cornell models ~3e-2 against a spread of ~1), because the whitened filters' large
            weights cancel and their rounding does not;
            ``"mixed"``: for KMT, the correlations in float32 and the whitened patch (only its
            norm ``‖y‖²`` is used) in bf16; ``"auto"`` (default): bf16x3 on a CPU with AMX, else
            float32. float64 maps ignore it.
        min_spacing: pixels; on maps whose lattice spacing ``L / S`` is below it, only every
            ``m``-th position along each axis is coded, ``m = floor(min_spacing S / L)``, and
            each coded position stands for its ``m x m`` cell in the window sums (an
            approximation of the sum pooling where neighbouring patches are sub-pixel shifts of
            each other). The cells are anchored on the map's lattice (indices multiple of
            ``m``), so a candidate's score does not depend on the other candidates or the
            search region. 0 (default): every position.
        compile: run the ST / KMT steps after each matmul through ``torch.compile``
            (:func:`~dlsr_torch.detection.scorer.compiled_coder_scores`: 10-15 % off a Cornell
            detection on 2 CPU threads, scores equal to float32 rounding), and OMP's kernel
            (:func:`~dlsr_torch.detection.scorer.compiled_omp_scores`: its steps fused, an ODL-0-N
            detection in about half the time: 2.9-3.2 against 5.7-6.1 s per Cornell image, 2
            threads, 2026-12-24); the first detection
            compiles: about 8 s with a cold cache, 1-2 s from inductor's disk cache); falls
            back to eager with a warning when compiling fails. None (default): on for CPU
            models when the environment sets ``DLSR_COMPILE=1``, else off (for a few images
            the compile costs more than it saves); the evaluation helpers turn it on for runs
            over 8 images or more (:func:`~dlsr_torch.detection.scorer.compile_enabled`).
        quarter_turns: score each ``(θ, L)`` map with ``θ >= 0`` and its ``(θ - 90°, L)``
            partner from one set of samples and patch rows (both lattices are the same points; a
            patch of one is a patch of the other turned a quarter turn, scored by the same matmul
            with the turned weights): half the sampling and gathers, the same scores up to
            float32 rounding. The matmul path only (ST, KMT, OMP); False: every map on its own.
        size_prior: a :class:`~dlsr_torch.detection.prior.SizePrior` added to every candidate's
            score (fast and re-scored alike) before ranking; None: the SVM score alone.
        learned_sizes: score only the grid's ``(w, h)`` pairs that some training grasp has
            (:meth:`SizePrior.seen <dlsr_torch.detection.prior.SizePrior.seen>`; needs
            ``size_prior``): the other candidates are left out before scoring, and a map whose
            long side no kept candidate has is not built. An approximation of the paper's grid
            (:mod:`dlsr_torch.detection.prior`); False (default): the whole grid.
        consensus, consensus_temperature: as :class:`~dlsr_torch.detection.exact.ExactDetector`,
            applied to the final ranking (after any re-scoring).
        proposals: a proposal model (:func:`~dlsr_torch.detection.cascade.fit_proposal_model`)
            that scores the grid in ``model``'s place, for a model whose coder has no matmul path
            (LARS, masked LARS, masked OMP): a two-stage cascade. Its best ``rescore_top``
            candidates (then >= 1; at least ``consensus``, so that the consensus sees ``model``'s
            scores only) are re-scored with ``model``. None: ``model`` scores the grid itself.
        exact_band: code the patches on the edge of each candidate's padding band (``w != h``)
            with the band masked, as the exact crop does, instead of with the image under the
            band (the module docstring): the exact scores at the snapped centres, for about 5
            times the positions coded. The matmul path only (ST, KMT, OMP; other scorers keep
            the approximation); False (default): the approximation.

    Candidates, their order, the wrapped angles and the tie-breaking are those of
    :class:`~dlsr_torch.detection.exact.ExactDetector`, so the two detectors rank one set.

    Raises:
        TypeError: not a GraspRecognizer. NotFittedError: the model is not fitted.
        ConfigError: the model does not take 8 channels, or bad parameters.
    """

    def __init__(
        self,
        model: Any,
        *,
        stride: int = 10,
        sizes: Sequence[int] = range(10, 91, 10),
        angles_deg: Sequence[float] = range(0, 166, 15),
        top_k: int = DEFAULT_TOP_K,
        rescore_top: int = 0,
        region_kwargs: dict | None = None,
        intrinsics=None,
        dtype: torch.dtype = torch.float32,
        block: int = 32,
        band: int = 128,
        precision: str = "auto",
        min_spacing: float = 0.0,
        compile: bool | None = None,
        quarter_turns: bool = True,
        size_prior=None,
        learned_sizes: bool = False,
        consensus: int = 0,
        consensus_temperature: float = DEFAULT_TEMPERATURE,
        proposals: Any = None,
        exact_band: bool = False,
    ):
        super().__init__()
        from dlsr_torch.detection.exact import check_detector_model

        check_detector_model(model)
        check_consensus(consensus, consensus_temperature)
        self.consensus, self.consensus_temperature = consensus, float(consensus_temperature)
        cfg = model.config
        if dtype not in (torch.float32, torch.float64):
            raise DTypeError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        for name, val in (("top_k", top_k), ("block", block), ("band", band)):
            if isinstance(val, bool) or not isinstance(val, int) or val < 1:
                raise ConfigError(f"{name} must be a positive integer, got {val!r}")
        if isinstance(rescore_top, bool) or not isinstance(rescore_top, int) or rescore_top < 0:
            raise ConfigError(f"rescore_top must be an integer >= 0, got {rescore_top!r}")
        self.model = model
        self.stride, self.sizes, self.angles_deg = stride, list(sizes), list(angles_deg)
        check_grid_values(self.sizes, self.angles_deg, self.stride)  # before the prior reads the sizes
        self.top_k, self.rescore_top = top_k, rescore_top
        self.region_kwargs = check_region_kwargs(region_kwargs)  # a misspelt key fails here, not at the first image
        self.intrinsics = intrinsics
        self.dtype, self.block, self.band = dtype, block, band
        if isinstance(min_spacing, bool) or not isinstance(min_spacing, (int, float)) or not min_spacing >= 0:
            raise ConfigError(f"min_spacing must be a number >= 0 (pixels), got {min_spacing!r}")
        self.min_spacing = float(min_spacing)
        self.size_prior = size_prior
        check_size_prior(size_prior, self.sizes)
        check_learned_sizes(learned_sizes, size_prior)
        self.learned_sizes = learned_sizes
        from dlsr_torch import _compile
        from dlsr_torch.detection.scorer import QuadrantScoreNet, resolve_precision

        device = model.features.dictionary.device
        self.compile = _compile.resolve(compile, device)
        if not isinstance(quarter_turns, bool):
            raise ConfigError(f"quarter_turns must be True or False, got {quarter_turns!r}")
        self.quarter_turns = quarter_turns
        if not isinstance(exact_band, bool):
            raise ConfigError(f"exact_band must be True or False, got {exact_band!r}")
        self.exact_band = exact_band

        self.size, self.patch_size = cfg.crop_size, cfg.patch_size
        if proposals is not None:
            _check_proposals(model, proposals, rescore_top, consensus, top_k)
        self.proposals = proposals
        # the per-position model (folded conv -> coder -> polarity split -> quadrant weights):
        # the one module dlsr_torch.export.export_onnx writes; the proposal model's in a cascade
        self.scorer = QuadrantScoreNet.from_recognizer(model if proposals is None else proposals, dtype)
        self.coder_name = self.scorer.coder.name
        self.precision = resolve_precision(precision, model.features.dictionary.device)

    def extra_repr(self) -> str:
        return (
            f"coder={self.coder_name}, stride={self.stride}, sizes={self.sizes}, angles_deg={self.angles_deg}, "
            f"top_k={self.top_k}, rescore_top={self.rescore_top}, dtype={self.dtype}, precision={self.precision}, band={self.band}, "
            f"min_spacing={self.min_spacing}, compile={self.compile}, quarter_turns={self.quarter_turns}, consensus={self.consensus}"
            + (", learned_sizes=True" if self.learned_sizes else "")
            + (f", proposals for {self.model.features.coder.name}" if self.proposals is not None else "")
        )

    def warm_up(self) -> float:
        """Builds every compiled kernel a detection may run (with ``compile``; :meth:`QuadrantScoreNet.warm_up
        <dlsr_torch.detection.scorer.QuadrantScoreNet.warm_up>` with this detector's precision
        and map orientations), so that no detection pays torch.compile's build. One untimed
        detection is not enough for that: which kernels it runs depends on its image (an image
        without depth holes in its search region builds neither kind of partly valid patch's).
        Returns the seconds it took; 0.0 without ``compile`` or off the matmul path (nothing to
        build)."""
        if not (self.compile and self._matmul_path()):
            return 0.0
        start = time.perf_counter()
        precision = self.precision if self.dtype == torch.float32 else "float32"
        self.scorer.warm_up(precision, turned=(False, True) if self.quarter_turns else (False,))
        return time.perf_counter() - start

    def _lattice_samples(self, image, cos, sin, s, r0: int, n_rows: int, c0: int, n_cols: int):
        """Bilinear samples ``(1, C, n_rows, n_cols)`` and validity ``(1, 1, n_rows, n_cols)`` of
        lattice rows ``r0 ..`` and columns ``c0 ..`` of a ``(θ, L)`` map (spacing ``s``), from
        ``image`` ``(1, C + 1, H, W)``: the channels, then the validity mask as a float channel
        (one ``grid_sample`` for both)."""
        dtype, dev = self.dtype, image.device
        h, w = image.shape[2], image.shape[3]
        a = (torch.arange(n_cols, dtype=torch.float64, device=dev) + c0) * s
        b = (torch.arange(n_rows, dtype=torch.float64, device=dev) + r0) * s
        px = a[None, :] * cos - b[:, None] * sin
        py = a[None, :] * sin + b[:, None] * cos
        grid = torch.stack([(2 * px + 1) / w - 1, (2 * py + 1) / h - 1], dim=-1)[None].to(dtype)
        out = F.grid_sample(image, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        return out[:, :-1], out[:, -1:] >= 1 - MASK_TOLERANCE  # the rule of the crops: both detectors agree

    @property
    def device(self) -> torch.device:
        """Where the detector computes: its scorer's device (the model's, or wherever ``.to``
        moved the detector). :meth:`detect_arrays` moves its inputs there."""
        for t in self.scorer.buffers():
            return t.device
        return self.model.features.dictionary.device

    def _matmul_path(self) -> bool:
        """True when maps are scored by the matmul path (the library's own scorer with ST, KMT or
        OMP), not by the scorer's ``forward`` on blocks."""
        from dlsr_torch.detection.scorer import EXPORTABLE_CODERS, QuadrantScoreNet

        # the matmul path runs the library's own scorer (not a stand-in such as an ONNX session)
        return isinstance(self.scorer, QuadrantScoreNet) and self.coder_name in EXPORTABLE_CODERS

    def _score_map(self, image: torch.Tensor, theta: float, big: float, row0: int, col0: int, needed: torch.Tensor,
                   turned: bool = False):
        """Quadrant score maps ``(H', W', 4)``, channel-last, of one ``(θ, L)`` lattice patch
        whose position ``(0, 0)`` is lattice index ``(row0, col0)``; only the ``needed``
        ``(H', W')`` positions (the union of the candidates' windows) get scores, the others
        stay 0. ``turned`` (matmul path only): ``(H', W', 8)``, then the scores of each position's
        patch turned a quarter turn (those of the ``(θ - 90°, L)`` map, see
        :meth:`score_candidates`)."""
        s = big / self.size
        cos, sin = math.cos(theta), math.sin(theta)
        p = self.patch_size
        out_h, out_w = needed.shape
        smap = torch.zeros(out_h, out_w, 8 if turned else 4, dtype=self.dtype, device=image.device)
        if not self._matmul_path():
            if turned:
                raise ConfigError("turned maps need the matmul path (a QuadrantScoreNet with st, kmt or omp)")
            return self._score_map_conv(image, cos, sin, s, row0, col0, needed, smap)
        step = self._step(big)
        band = max(step, self.band - self.band % step)
        # every band but the first starts on a lattice index that is a multiple of step (absolute,
        # as the cells are), so no cell straddles two bands and is coded twice; the first band
        # runs up to the first such start past `band` (with step = 1, `band` itself)
        first = band + (-row0) % step
        starts = [0] + list(range(first, out_h, band))
        precision = self.precision if self.dtype == torch.float32 else "float32"
        stats = {"flops": 0.0, "positions": 0}  # what score_positions multiplies
        # a loop over bands of map rows (bounded memory), never over candidates; in each band only
        # the positions some window covers are coded (with step > 1: one per step x step cell)
        for by, stop in zip(starts, starts[1:] + [out_h]):
            rr, cc = needed[by:stop].nonzero(as_tuple=True)
            if rr.numel() == 0:
                continue
            if step > 1:
                # the m x m cells are anchored on the map's own lattice (absolute indices), so a
                # candidate's score does not depend on where the other candidates' windows start
                cell_r = torch.div(rr + (row0 + by), step, rounding_mode="floor")
                cell_c = torch.div(cc + col0, step, rounding_mode="floor")
                r_min, c_min = int(cell_r.min()), int(cell_c.min())
                n_cell_c = int(cell_c.max()) - c_min + 1
                cells, inverse = torch.unique((cell_r - r_min) * n_cell_c + (cell_c - c_min), return_inverse=True)
                code_r = (cells // n_cell_c + r_min) * step - (row0 + by)  # band-relative, may start above the band
                code_c = (cells % n_cell_c + c_min) * step - col0
            else:
                code_r, code_c = rr, cc
            lo, hi = int(code_c.min()), int(code_c.max()) + 1
            r_lo = int(code_r.min())
            n_rows = int(code_r.max()) - r_lo + p
            x, valid = self._lattice_samples(image, cos, sin, s, row0 + by + r_lo, n_rows, col0 + lo, hi - lo + p - 1)
            # a turned patch counts as a position of its own map
            scores = self.scorer.score_positions(x, valid, code_r - r_lo, code_c - lo, precision=precision, compiled=self.compile,
                                                 turned=turned, stats=stats)  # (n, 4 or 8)
            if step > 1:
                scores = scores[inverse]
            smap[by + rr, cc] = scores
        return smap, stats["flops"], stats["positions"]

    def _score_map_conv(self, image, cos, sin, s, row0: int, col0: int, needed: torch.Tensor, smap: torch.Tensor):
        """The scorer's ``forward`` (the exported graph, or the generic coders) on full blocks of
        ``block x block`` positions; blocks no window touches are skipped."""
        p, blk = self.patch_size, self.block
        out_h, out_w = needed.shape
        nb_h, nb_w = -(-out_h // blk), -(-out_w // blk)
        padded = F.pad(needed[None, None].float(), (0, nb_w * blk - out_w, 0, nb_h * blk - out_h))
        busy = (F.max_pool2d(padded, blk)[0, 0] > 0).nonzero().tolist()  # blocks with needed positions
        for i, j in busy:
            by, bx = i * blk, j * blk
            hb, wb = min(blk, out_h - by), min(blk, out_w - bx)
            # every block has the full size (edge blocks sample a little past the map and are
            # cropped): one conv shape, so the conv backend plans its kernel once
            x, valid = self._lattice_samples(image, cos, sin, s, row0 + by, blk + p - 1, col0 + bx, blk + p - 1)
            scores = self.scorer(x, valid)[0]  # invalid samples are filled with the channel mean inside
            smap[by : by + hb, bx : bx + wb] = scores[:, :hb, :wb].permute(1, 2, 0)
        n_pos = len(busy) * blk * blk
        return smap, self.scorer.flops(n_pos), n_pos

    def _band_corrections(self, image: torch.Tensor, theta: float, big: float, tmap: torch.Tensor, r0: int, c0: int,
                          top: torch.Tensor, left: torch.Tensor, w: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, int, float]:
        """What the window sums of ``tmap`` miss at the edge of the candidates' padding bands.

        For ``w != h`` the exact crop masks the padding band, so a patch that straddles the
        band's edge is coded with its entries outside the band masked; ``tmap`` holds the code
        of each patch with all its entries. Along the band's axis, the window-relative patch
        line ``r`` of a candidate has ``k1 = max(0, e0 - r)`` lines before the band's first
        line ``e0`` and ``k2 = max(0, r + p - 1 - e1)`` after its last line ``e1``; with
        ``0 < k1 + k2 < p`` the line straddles the edge. Each distinct ``(axis, k1, k2)`` is a
        variant: its patches are scored once per map position that some straddling line of some
        window covers (:meth:`QuadrantScoreNet.score_positions` with an ``entry_mask``), and a
        line's correction is the quadrant-weighted sum of ``variant - tmap`` along it, from
        prefix sums.

        Args:
            image: ``(1, C + 1, H, W)`` channels and mask.
            theta, big: the candidates' own ``(θ, L)``.
            tmap: ``(H', W', 4)`` quadrant scores in the candidates' own lattice orientation,
                its ``(i, j)`` the patch at lattice index ``(r0 + i, c0 + j)``.
            top, left: ``(M,)`` window origins in ``tmap``.
            w, h: ``(M,)`` the candidates' sides along the lattice's columns and rows.

        Returns:
            ``corrections`` ``(M,)`` float64, to add to the window sums, the number of patches
            coded, and their flops (the matmul multiplies only the kept entries:
            :meth:`QuadrantScoreNet.score_positions`).
        """
        from dlsr_torch.detection.integral import half_split

        size, p = self.size, self.patch_size
        n, n1, e = half_split(size, p)
        dev = tmap.device
        out = torch.zeros(top.shape[0], dtype=torch.float64, device=dev)
        line = torch.arange(n, device=dev)
        # (candidate, window line, axis, k1, k2) of every straddling line; axis 0: a band of rows
        # (h < L), the line is a row of positions; axis 1: a band of columns (w < L)
        ent = []
        for axis, ext in ((0, h), (1, w)):
            sel = (ext < big).nonzero().squeeze(1)
            if sel.numel() == 0:
                continue
            any_in, first, last = _band_edges(ext[sel], big, size)
            k1 = (first[:, None] - line[None, :]).clamp_min(0)
            k2 = (line[None, :] + p - 1 - last[:, None]).clamp_min(0)
            straddle = (k1 + k2 > 0) & (k1 + k2 < p) & any_in[:, None]
            ci, r = straddle.nonzero(as_tuple=True)
            ent.append((axis, sel[ci], r, k1[ci, r], k2[ci, r]))
        if not ent:
            return out, 0, 0.0
        hh, ww = tmap.shape[0], tmap.shape[1]
        variants = torch.cat([(axis * p + a) * p + b for axis, _, _, a, b in ent])
        uniq, var = torch.unique(variants, return_inverse=True)
        n_var = uniq.shape[0]
        # each straddling line as a run of n positions: (variant, row, col) of its first one
        cand = torch.cat([c for _, c, _, _, _ in ent])
        axis_of = torch.cat([torch.full_like(c, axis) for axis, c, _, _, _ in ent])
        lines = torch.cat([r for _, _, r, _, _ in ent])
        row0 = top[cand] + torch.where(axis_of == 0, lines, 0)
        col0 = left[cand] + torch.where(axis_of == 1, lines, 0)
        # the positions to code: each variant's runs, marked at their starts and dilated along
        # the run's axis (running sums over the variant's map)
        starts = torch.zeros(n_var, hh + n, ww + n, dtype=torch.int32, device=dev)
        starts.index_put_((var, row0 + n, col0 + n), torch.ones_like(var, dtype=torch.int32), accumulate=True)
        horizontal = (uniq // (p * p)) == 0  # (V,) variant of a row band: its runs go along columns
        cum_c = starts.cumsum(2)
        cum_r = starts.cumsum(1)
        run_c = cum_c[:, n:, n:] - cum_c[:, n:, :-n]  # run starts in columns j - n + 1 .. j
        run_r = cum_r[:, n:, n:] - cum_r[:, :-n, n:]
        need = torch.where(horizontal[:, None, None], run_c, run_r) > 0  # (V, H', W')
        vv, ii, jj = need.nonzero(as_tuple=True)  # sorted by (variant, row, col)
        del starts, cum_c, cum_r, run_c, run_r
        # entry masks of the variants: axis 0 drops patch rows, axis 1 patch columns
        code = uniq % (p * p)
        a, b = code // p, code % p
        idx = torch.arange(p, device=dev)
        keep_line = (idx[None, :] >= a[:, None]) & (idx[None, :] < p - b[:, None])  # (V, p)
        masks = torch.where(horizontal[:, None, None], keep_line[:, :, None].expand(-1, p, p), keep_line[:, None, :].expand(-1, p, p))
        # the variants' scores minus the full patches', one sampling of the box the positions span
        i_lo, j_lo = int(ii.min()), int(jj.min())
        n_rows, n_cols = int(ii.max()) - i_lo + p, int(jj.max()) - j_lo + p
        s = big / size
        x, valid = self._lattice_samples(image, math.cos(theta), math.sin(theta), s, r0 + i_lo, n_rows, c0 + j_lo, n_cols)
        precision = self.precision if self.dtype == torch.float32 else "float32"
        stats: dict = {}
        scores = self.scorer.score_positions(x, valid, ii - i_lo, jj - j_lo, precision=precision, compiled=self.compile,
                                             entry_mask=masks, mask_index=vv, stats=stats)
        delta = scores.double() - tmap[ii, jj].double()  # (N, 4)
        # prefix sums along each run's axis: the coded positions are sorted by (variant, row,
        # col), so a horizontal run is consecutive entries; vertical runs read a column-sorted copy
        index = torch.full((n_var, hh, ww), -1, dtype=torch.int64, device=dev)
        order_r = torch.argsort((vv * ww + jj) * hh + ii)  # by (variant, col, row)
        pos = torch.arange(vv.shape[0], device=dev)
        index[vv, ii, jj] = pos
        index_t = torch.full_like(index, -1)
        index_t[vv[order_r], ii[order_r], jj[order_r]] = pos
        pre = torch.zeros(vv.shape[0] + 1, 4, dtype=torch.float64, device=dev)
        pre[1:] = delta.cumsum(0)
        pre_t = torch.zeros_like(pre)
        pre_t[1:] = delta[order_r].cumsum(0)
        # per straddling line: sums of its thirds [0, n1), [n1, n1 + e), [n1 + e, n) along the run
        hor = axis_of == 0
        cuts = [0, n1, n1 + e, n]
        thirds = torch.zeros(3, cand.shape[0], 4, dtype=torch.float64, device=dev)
        for sub, idx_map, table, along_cols in ((hor, index, pre, True), (~hor, index_t, pre_t, False)):
            sv, sr, sc = var[sub], row0[sub], col0[sub]
            for t, (lo, hi) in enumerate(zip(cuts[:-1], cuts[1:])):
                if hi > lo:
                    ia = idx_map[sv, sr, sc + lo] if along_cols else idx_map[sv, sr + lo, sc]
                    ib = idx_map[sv, sr, sc + hi - 1] if along_cols else idx_map[sv, sr + hi - 1, sc]
                    thirds[t, sub] = table[ib + 1] - table[ia]
        first_half = thirds[0] + 0.5 * thirds[1]  # along the run: its first half, the centre line at 1/2
        second_half = thirds[2] + 0.5 * thirds[1]
        # the line's own half weights across the run
        h0 = torch.where(lines < n1, 1.0, torch.where(lines < n1 + e, 0.5, 0.0)).double()
        h1 = 1.0 - h0
        # quadrant q = 2 (row half) + (col half): a horizontal run sums over column halves, a
        # vertical one over row halves
        along_0 = torch.where(hor[:, None], torch.stack([first_half[:, 0], first_half[:, 2]], 1),
                              torch.stack([first_half[:, 0], first_half[:, 1]], 1))
        along_1 = torch.where(hor[:, None], torch.stack([second_half[:, 1], second_half[:, 3]], 1),
                              torch.stack([second_half[:, 2], second_half[:, 3]], 1))
        corr = h0 * (along_0[:, 0] + along_1[:, 0]) + h1 * (along_0[:, 1] + along_1[:, 1])
        out.index_add_(0, cand, corr)
        return out, int(vv.shape[0]), stats.get("flops", 0.0)

    def _step(self, big: float) -> int:
        """``m``: every ``m``-th position of a map of long side ``big`` is coded (``min_spacing``)."""
        return max(1, int(math.floor(self.min_spacing / (big / self.size) + 1e-9)))

    def _map_pairs(self, keys: torch.Tensor) -> list[tuple[int, int | None]]:
        """The maps to score, as ``(g, partner)`` indices into the ``(θ, L)`` keys ``(G, 2)``:
        each map with ``θ >= 0`` and a ``(θ - 90°, L)`` map (within 1e-6 rad) is paired with it
        when ``quarter_turns`` is on, maps run the matmul path and ``min_spacing`` codes every
        position of the map (the sub-lattice cells of ``min_spacing`` are anchored in each map's
        own lattice, so a pair would code other positions); every other map has
        ``partner = None``."""
        g_all = list(range(keys.shape[0]))
        if not (self.quarter_turns and self._matmul_path()):
            return [(g, None) for g in g_all]
        th, ls = keys[:, 0].tolist(), keys[:, 1].tolist()
        taken, pairs = set(), []
        for g in g_all:
            if g in taken or th[g] < 0 or self._step(ls[g]) > 1:
                continue
            for h in g_all:
                if h not in taken and h != g and ls[h] == ls[g] and abs(th[h] - (th[g] - math.pi / 2)) < 1e-6:
                    pairs.append((g, h))
                    taken.update((g, h))
                    break
        return pairs + [(g, None) for g in g_all if g not in taken]

    # -- scoring -------------------------------------------------------------------------------
    @torch.no_grad()
    def score_candidates(self, channels: torch.Tensor, mask: torch.Tensor, rects: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """Fast scores of candidate rectangles of one image.

        Args:
            channels: ``(1, 8, H, W)`` (from :func:`dlsr_torch.channels.rgbd_to_channels`).
            mask: ``(1, H, W)`` bool validity.
            rects: ``(M, 5)`` candidates, centre form.

        Returns:
            ``scores`` ``(M,)`` float64 and ``info`` (``gflop``, ``n_maps``, ``n_pairs`` the map
            pairs scored from one set of samples (``quarter_turns``), ``n_positions``,
            ``snapped`` ``(M, 5)`` the centres scored).
        """
        check_shape(channels, "channels", (1, 8, None, None))
        check_shape(mask, "mask", (1, channels.shape[2], channels.shape[3]))
        rects = scorable_candidates(rects)  # refused if some cannot be cropped; theta wrapped
        dev = channels.device
        channels = channels.to(self.dtype)
        image = torch.cat([channels, mask[:, None].to(self.dtype)], dim=1)  # the mask sampled with the channels
        rects = rects.double().to(dev)
        size, p = self.size, self.patch_size
        n = size - p + 1
        col, row, snapped = lattice_centres(rects, size)
        big = torch.maximum(rects[:, 3], rects[:, 4])
        r_lo, r_hi = _band_range(rects[:, 4], big, size, p)
        c_lo, c_hi = _band_range(rects[:, 3], big, size, p)
        uniq, group = _map_keys(rects[:, 2], big)
        scores = torch.empty(rects.shape[0], dtype=torch.float64, device=dev)
        gflop, n_pos, n_pairs = 0.0, 0, 0

        band_exact = self.exact_band and self._matmul_path()

        def window_scores(smap, idx, rows, cols, theta, lat_r0, lat_c0):
            """``scores[idx]``: β plus the quadrant-weighted window sums of ``smap`` (H', W', 4)
            at window origins ``(rows, cols)``, from a summed-area table, channel-last and in
            float64 (large maps' sums cancel); with ``exact_band``, plus the corrections of the
            patches that straddle a padding band's edge (``smap``'s ``(i, j)`` is the patch at
            lattice index ``(lat_r0 + i, lat_c0 + j)`` of the candidates' own ``(theta, L)``)."""
            nonlocal gflop, n_pos
            out_h, out_w = smap.shape[0], smap.shape[1]
            table = smap.new_empty(out_h + 1, out_w + 1, 4, dtype=torch.float64)
            table[0], table[:, 0] = 0.0, 0.0
            body = table[1:, 1:]
            body.copy_(smap)  # in-place running sums in the table (2-3x faster than cumsum into new tensors)
            body.cumsum_(0)
            body.cumsum_(1)
            q = quadrant_window_sums(table, rows, cols, (r_lo[idx], r_hi[idx]), (c_lo[idx], c_hi[idx]), size=size, patch_size=p)
            scores[idx] = q.sum(dim=1) + self.scorer.quad_bias.double()
            if band_exact:
                fix, n_band, band_flops = self._band_corrections(image, theta, L, smap, lat_r0, lat_c0, rows, cols, rects[idx, 3],
                                                                 rects[idx, 4])
                scores[idx] += fix
                gflop += band_flops / 1e9
                n_pos += n_band

        # one map per (angle, long side), each scoring all its candidates at once; a map and its
        # (θ - 90°, L) partner are one set of samples (the partner's patches are the turned ones)
        for g, partner in self._map_pairs(uniq):
            idx = (group == g).nonzero().flatten()
            th, L = float(uniq[g, 0]), float(uniq[g, 1])
            # window origins on this map's lattice: its own candidates', then the partner's; the
            # partner's position (r, c) is this lattice's (-c - p + 1, r), so its n x n window at
            # (row, col) is this lattice's n x n window at (-col - n - p + 2, row)
            if partner is None:
                idx_t = idx[:0]
            else:
                idx_t = (group == partner).nonzero().flatten()
                n_pairs += 1
            rows = torch.cat([row[idx], -col[idx_t] - n - p + 2])
            cols = torch.cat([col[idx], row[idx_t]])
            r0, c0 = int(rows.min()), int(cols.min())
            out_h, out_w = int(rows.max()) - r0 + n, int(cols.max()) - c0 + n
            # positions some candidate's window covers: window origins dilated by the window
            starts = torch.zeros(out_h, out_w, dtype=torch.bool, device=dev)
            starts[rows - r0, cols - c0] = True
            needed = _window_cover(starts, n)
            smap, fl, npos = self._score_map(image, th, L, r0, c0, needed, turned=partner is not None)
            gflop += fl / 1e9
            n_pos += npos
            window_scores(smap[..., :4], idx, row[idx] - r0, col[idx] - c0, th, r0, c0)
            if partner is not None:
                # the partner's map in its own lattice: turned_map[x, y] = smap[H' - 1 - y, x], so its
                # position (r, c), this map's (R, C) = (-c - p + 1, r), is turned_map[r - c0, c + r0 + H' + p - 2]
                turned_map = smap[..., 4:].transpose(0, 1).flip(1)
                window_scores(turned_map, idx_t, row[idx_t] - c0, col[idx_t] + r0 + out_h + p - 2, float(uniq[partner, 0]),
                              c0, -(r0 + out_h + p - 2))
        return scores, {"gflop": gflop, "n_maps": int(uniq.shape[0]), "n_pairs": n_pairs, "n_positions": n_pos, "snapped": snapped}

    # -- detection -----------------------------------------------------------------------------
    def detect_arrays(self, rgb: torch.Tensor, depth: torch.Tensor, depth_mask: torch.Tensor, *, image_id: str | None = None) -> Detections:
        """Detect grasps in one RGB-D image.

        Args:
            rgb: ``(3, H, W)`` uint8 (or float in [0, 1]).
            depth: ``(H, W)`` float depth in metres.
            depth_mask: ``(H, W)`` bool, True where depth is valid.
            image_id: named in errors and warnings.

        The inputs are moved to :attr:`device` first, and the detections live there.

        Returns:
            :class:`Detections`, best first; ``info`` holds the search region ``box``, ``gflop``,
            ``n_maps``, ``n_positions``, ``rescored``, ``exact_band`` (whether the band's edge
            patches were coded masked), ``precision`` (of the matmul; the dtype for float64
            maps), ``float32_matmul`` (the float32 products' backend, :mod:`dlsr_torch._linalg`), ``max_snap_px``, ``skipped_sizes`` (the grid's
            candidates ``learned_sizes`` left out).

        Raises:
            ValueError: the image has no valid depth (from ``search_region``). ConfigError: no
            candidate (:func:`~dlsr_torch.detection.candidates.image_candidates`).
        """
        from dlsr_torch.channels import rgbd_to_channels
        from dlsr_torch.detection.candidates import image_candidates
        from dlsr_torch.detection.exact import rank_candidates
        from dlsr_torch.geometry import centre_to_corners

        start = time.perf_counter()
        dev = self.device  # a dataset's CPU sample goes to the model (a no-op on the CPU)
        rgb, depth, depth_mask = rgb.to(dev), depth.to(dev), depth_mask.to(dev)
        region, rects, n_skipped = image_candidates(
            rgb, depth, depth_mask, intrinsics=self.intrinsics, region_kwargs=self.region_kwargs, stride=self.stride, sizes=self.sizes,
            angles_deg=self.angles_deg, learned_sizes=self.learned_sizes, size_prior=self.size_prior, image_id=image_id)
        channels, mask = rgbd_to_channels(rgb, depth, depth_mask, self.intrinsics, dtype=self.dtype)
        rects = rects.to(channels.device)
        scores, info = self.score_candidates(channels, mask, rects)
        prior = self.size_prior(rects).to(scores.device) if self.size_prior is not None else torch.zeros_like(scores)
        scores = scores + prior
        order = rank_candidates(scores, rects.shape[0])
        n_rescored = 0
        if self.rescore_top > 0:
            n_rescored = min(self.rescore_top, rects.shape[0])
            best = order[:n_rescored]
            # from this detection's channels (its camera's normals) and the candidates themselves,
            # in float32 as model.score_rectangles crops: no round trip through the corners
            exact = self._exact_scores(channels, mask, rects[best]).to(scores.device) + prior[best]
            scores = scores.clone()
            scores[best] = exact
            order = torch.cat([best[torch.sort(exact, descending=True, stable=True).indices], order[n_rescored:]])
        order, consensus = rank_with_consensus(order, scores, rects, n=self.consensus, temperature=self.consensus_temperature,
                                               top_k=self.top_k)
        top = order[: self.top_k]
        rects_top = rects[top].double()
        snap = (info["snapped"][:, :2] - rects.double()[:, :2].to(info["snapped"].device)).norm(dim=1)
        seconds = time.perf_counter() - start
        return Detections(
            rects=rects_top,
            corners=centre_to_corners(rects_top),
            scores=scores[top],
            n_candidates=int(rects.shape[0]),
            seconds=seconds,
            info={
                "detector": "fast",
                "box": list(region.box),
                "fallback": bool(region.fallback),
                "reason": region.reason,
                "gflop": info["gflop"],
                "n_maps": info["n_maps"],
                "n_positions": info["n_positions"],
                "rescored": n_rescored,
                "exact_band": self.exact_band and self._matmul_path(),
                "min_spacing": self.min_spacing,
                "precision": self.precision if self.dtype == torch.float32 else str(self.dtype).removeprefix("torch."),
                "float32_matmul": float32_matmul(),
                "proposals": self.coder_name if self.proposals is not None else None,
                "max_snap_px": float(snap.max()) if snap.numel() else 0.0,
                "n_candidates": int(rects.shape[0]),
                "skipped_sizes": n_skipped,
                "seconds": seconds,
                **({"consensus": consensus} if consensus is not None else {}),
            },
        )

    def _exact_scores(self, channels: torch.Tensor, mask: torch.Tensor, rects: torch.Tensor) -> torch.Tensor:
        """``(M,)`` float64 recognition scores of ``rects`` (``rescore_top``), as the exact detector
        scores them (:func:`~dlsr_torch.detection.exact.exact_scores`: for a DLSR model from the
        crops of their long sides, since the best candidates share many centres, angles and long
        sides; else each cropped and scored alone)."""
        from dlsr_torch import _compile
        from dlsr_torch.detection.exact import exact_scores

        ch32 = channels if channels.dtype == torch.float32 else channels.float()
        with _compile.compiling(self.compile):  # the model's batched OMP compiles with the detector's coders
            return exact_scores(self.model, ch32, mask, rects.to(ch32.dtype))[0]

    def detect(self, sample: Any) -> Detections:
        """:meth:`detect_arrays` on a :class:`dlsr_torch.data.GraspSample` (``rgb``, ``depth``, ``depth_mask``)."""
        from dlsr_torch.errors import check_sample

        check_sample(sample)
        return self.detect_arrays(sample.rgb, sample.depth, sample.depth_mask, image_id=getattr(sample, "image_id", None))

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor, depth_mask: torch.Tensor) -> Detections:
        return self.detect_arrays(rgb, depth, depth_mask)
