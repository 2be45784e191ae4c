r"""Exact sliding-window grasp detection (Trottier, Giguère, Chaib-draa, WACV 2017, Section 5).

Every candidate rectangle of the paper's grid (:func:`dlsr_torch.detection.candidates.candidate_grid`)
over the search region (:func:`dlsr_torch.detection.region.search_region`) is cropped from the
8 channels and scored by the recognition pipeline itself (:meth:`GraspRecognizer.decision_function`),
so a detection's score is exactly the recognition score of its rectangle. The channels are
computed once per image; candidates go through crop + features + SVM in chunks of
``chunk_size``, so memory stays bounded whatever the grid size.

Angles: candidates are cropped with ``theta`` wrapped to ``[-pi/2, pi/2)`` (the convention of
:func:`dlsr_torch.geometry.corners_to_centre`, which the recognition pipeline's crops of
corner-form rectangles go through), so the score of a returned rectangle equals
``model.score_rectangles(sample, corners)`` of its corners; the returned ``rects`` carry the
wrapped angle.

Shared crops (``share_crops=True``, the default): a crop depends on the centre, the angle and
the long side ``L = max(w, h)`` only; ``w`` and ``h`` set its padding band
(:mod:`dlsr_torch.crops.rectangles`). So the grid's 81 ``(w, h)`` of a centre and angle take
their crops from 9 squares ``L x L``. The SVM being linear in the pooled codes, a candidate's
score is a sum of per-patch shares (:meth:`DLSRFeatures.patch_scores`); a patch the band leaves
whole has the same entries and entry mask as in the square crop, one the band covers has no
valid entry and adds 0, and only the patches the band's edge cuts are coded again, with the band
masked. The same scores as cropping and scoring each candidate (``share_crops=False``), to
float roundoff, from about half the patch codes (14,459 instead of 29,241 per centre and angle
on the paper's grid): 2.12x faster on two Cornell images, the same top-5 with scores within
1.3e-7 (2026-12-18, ``bench_detection.py --exact-reference``).

Ranking: by decreasing score, ties broken by the smaller candidate index (the order of
:mod:`dlsr_torch.detection.candidates`); with ``consensus = n`` the best ``n`` are then
re-ranked by their expected success under the rectangle metric
(:mod:`dlsr_torch.detection.consensus`).
"""

from __future__ import annotations

import time
from typing import Any, Sequence

import torch

from dlsr_torch import _compile
from dlsr_torch._linalg import float32_matmul
from dlsr_torch.detection.candidates import (DEFAULT_ANGLES_DEG, DEFAULT_SIZES, DEFAULT_TOP_K, check_grid_values, image_candidates,
                                            scorable_candidates)
from dlsr_torch.detection.consensus import DEFAULT_TEMPERATURE, check_consensus, rank_with_consensus
from dlsr_torch.detection.prior import check_learned_sizes, check_size_prior
from dlsr_torch.detection.region import check_region_kwargs
from dlsr_torch.detection.types import Detections
from dlsr_torch.errors import ConfigError, NotFittedError, NumericalError

__all__ = ["ExactDetector", "check_detector_model", "exact_scores", "rank_candidates", "shared_crop_scores"]


def check_detector_model(model: Any, crop_size: int | None = None) -> None:
    """Check that ``model`` is a fitted :class:`GraspRecognizer` on the 8 RGB-D channels.

    Raises:
        TypeError: not a GraspRecognizer-like model.
        NotFittedError: the model is not fitted.
        ConfigError: ``n_channels != 8`` or a ``crop_size`` other than the model's.
    """
    from dlsr_torch.channels import CHANNEL_NAMES

    if not hasattr(model, "decision_function") or not hasattr(model, "config"):
        raise TypeError(f"model must be a GraspRecognizer (see dlsr_torch.io.load_model), got {type(model).__name__}")
    if not getattr(model, "is_fitted", False):
        raise NotFittedError("the model is not fitted; train it (dlsr-grasp train) or load a saved one with dlsr_torch.io.load_model")
    n_ch = model.config.n_channels
    if n_ch != len(CHANNEL_NAMES):
        raise ConfigError(
            f"the model was trained for {n_ch} channels but detection computes the {len(CHANNEL_NAMES)} RGB-D channels "
            f"{', '.join(CHANNEL_NAMES)}; train the model with n_channels={len(CHANNEL_NAMES)}"
        )
    if crop_size is not None and crop_size != model.config.crop_size:
        raise ConfigError(f"crop_size={crop_size} but the model was trained on {model.config.crop_size}x{model.config.crop_size} crops; leave crop_size unset")


def rank_candidates(scores: torch.Tensor, top_k: int) -> torch.Tensor:
    """Indices ``(min(top_k, M),)`` of the best scores ``(M,)``: decreasing score, ties by index.

    Raises:
        NumericalError: NaN scores (a descending sort would put them first, as the top-1).
    """
    nan = torch.isnan(scores)
    if bool(nan.any()):
        raise NumericalError(f"{int(nan.sum())} of {scores.shape[0]} candidate scores are NaN; a NaN in the image's channels "
                             "or the model's weights gives them, and they cannot be ranked")
    order = torch.sort(scores, descending=True, stable=True).indices
    return order[:top_k]


class ExactDetector:
    """Score every candidate rectangle of an image with the recognition pipeline.

    Args:
        model: a fitted :class:`dlsr_torch.pipeline.GraspRecognizer` (8 channels).
        stride, sizes, angles_deg: the candidate grid (:func:`candidate_grid`; the paper's:
            10 px, 10..90 px, 0..165 degrees every 15).
        top_k: how many detections to return.
        chunk_size: candidates cropped and scored at once (bounds memory: the crops of one chunk
            take ``chunk_size * 8 * S^2`` floats, plus the coder's work space).
        region_kwargs: keyword arguments of :func:`search_region` (``min_height``, ``margin``, ...).
        intrinsics: the camera (None: Kinect v1 default), for the normals and the region.
        crop_size: if given, must equal the model's crop size (a guard for configs).
        progress: show a tqdm bar over the chunks.
        size_prior: a :class:`~dlsr_torch.detection.prior.SizePrior` added to every candidate's
            SVM score before ranking (None: the SVM score alone, as the paper).
        learned_sizes: score only the grid's ``(w, h)`` pairs that some training grasp has
            (needs ``size_prior``; as :class:`~dlsr_torch.detection.fast.FastDetector`, so the
            two detectors rank one set). False (default): the paper's whole grid.
        consensus: the best this many candidates are re-ranked by their expected success under
            the rectangle metric (:mod:`dlsr_torch.detection.consensus`); 0 (default): by score,
            as the paper.
        consensus_temperature: ``T`` of the consensus weights ``exp((s - s_max) / T)``.
        share_crops: score the candidates of a centre and angle from the crops of their long
            sides (module docstring): the same scores, 2.1x faster on Cornell images (two
            images, BENCHMARKS.md). False: crop and score
            each candidate on its own (:meth:`GraspRecognizer.decision_function`). Models
            whose features are not :class:`~dlsr_torch.pipeline.DLSRFeatures` (a stacked
            network) always take the per-candidate path.
        compile: run the recognition model's batched coders that can compile (OMP:
            :func:`dlsr_torch.coding.omp`) through ``torch.compile`` during each detection
            (:func:`dlsr_torch._compile.compiling`; the same codes to float32 rounding). ODL-0-N
            on Cornell image 0131: 43.6-45.2 against 59.6-65.6 s, the same detections
            (2026-12-25). None (default): as
            :func:`~dlsr_torch._compile.default_compile` decides (``DLSR_COMPILE``;
            :func:`~dlsr_torch.evaluation.evaluate_detection` passes True for runs of 8 images
            or more). :meth:`warm_up` builds the kernels first.
    """

    def __init__(
        self,
        model,
        *,
        stride: int = 10,
        sizes: Sequence[float] = DEFAULT_SIZES,
        angles_deg: Sequence[float] = DEFAULT_ANGLES_DEG,
        top_k: int = DEFAULT_TOP_K,
        chunk_size: int = 2048,
        region_kwargs: dict | None = None,
        intrinsics=None,
        crop_size: int | None = None,
        progress: bool = False,
        size_prior=None,
        learned_sizes: bool = False,
        consensus: int = 0,
        consensus_temperature: float = DEFAULT_TEMPERATURE,
        share_crops: bool = True,
        compile: bool | None = None,
    ):
        check_detector_model(model, crop_size)
        check_consensus(consensus, consensus_temperature)
        for name, v in (("top_k", top_k), ("chunk_size", chunk_size)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"{name} must be a positive integer, got {v!r}")
        self.model = model
        self.stride = stride
        self.sizes = tuple(sizes)
        self.angles_deg = tuple(angles_deg)
        self.top_k = top_k
        self.chunk_size = chunk_size
        self.region_kwargs = check_region_kwargs(region_kwargs)  # a misspelt key fails here, not at the first image
        self.intrinsics = intrinsics
        self.progress = progress
        self.size_prior = size_prior
        check_grid_values(self.sizes, self.angles_deg, self.stride)  # before the prior reads the sizes
        check_size_prior(size_prior, self.sizes)
        check_learned_sizes(learned_sizes, size_prior)
        self.learned_sizes = learned_sizes
        self.consensus, self.consensus_temperature = consensus, float(consensus_temperature)
        self.share_crops = bool(share_crops)
        self.compile = _compile.resolve(compile, self.device)

    @torch.no_grad()
    def warm_up(self) -> float:
        """Score two candidates of a small synthetic image the way :meth:`detect_arrays` does, so
        the kernels that ``compile`` builds on first use are built before a timed detection.
        Returns the seconds it took (nothing to build without ``compile``)."""
        t0 = time.perf_counter()
        if self.compile:
            g = torch.Generator().manual_seed(0)
            channels = torch.rand(1, 8, 48, 48, generator=g).to(self.device)
            mask = torch.ones(1, 48, 48, dtype=torch.bool, device=self.device)
            rects = torch.tensor([[24.0, 24.0, 0.0, 30.0, 20.0], [24.0, 24.0, 0.5, 20.0, 20.0]], device=self.device)
            with _compile.compiling(True):
                exact_scores(self.model, channels, mask, rects, share=shares_crops(self.model, self.share_crops),
                             chunk_size=self.chunk_size)
        return time.perf_counter() - t0

    def __repr__(self) -> str:
        return (f"ExactDetector(stride={self.stride}, sizes={self.sizes}, angles_deg={self.angles_deg}, top_k={self.top_k}, "
                f"chunk_size={self.chunk_size}, consensus={self.consensus}, share_crops={self.share_crops}"
                + (", learned_sizes=True)" if self.learned_sizes else ")"))

    @property
    def device(self) -> torch.device:
        """Where the detector computes: its model's device (``model.to(device)`` moves it)."""
        for t in self.model.buffers():
            return t.device
        return torch.device("cpu")

    def detect(self, sample) -> Detections:
        """Detections of one :class:`dlsr_torch.data.GraspSample` (``rgb``, ``depth``, ``depth_mask``)."""
        from dlsr_torch.errors import check_sample

        check_sample(sample)
        return self.detect_arrays(sample.rgb, sample.depth, sample.depth_mask, image_id=getattr(sample, "image_id", None))

    @torch.no_grad()
    def detect_arrays(self, rgb: torch.Tensor, depth: torch.Tensor, depth_mask: torch.Tensor, *, image_id: str | None = None) -> Detections:
        """Detections of one image.

        Args:
            rgb: ``(3, H, W)`` uint8 (or float in [0, 1]).
            depth: ``(H, W)`` float32/float64 metres.
            depth_mask: ``(H, W)`` bool, True where ``depth`` is valid.
            image_id: named in errors and warnings.

        The inputs are moved to :attr:`device` (the model's) first, and the detections live there.

        Returns:
            :class:`Detections` with ``min(top_k, M)`` rectangles, best first; ``info`` holds
            ``box``, ``fallback``, ``reason``, ``n_candidates``, ``skipped_sizes`` (the grid's
            candidates ``learned_sizes`` left out), ``float32_matmul`` (the float32 products' backend,
            :mod:`dlsr_torch._linalg`), ``compile``, ``seconds`` and ``detector``.
        """
        from dlsr_torch.channels import rgbd_to_channels
        from dlsr_torch.geometry import centre_to_corners

        t0 = time.perf_counter()
        dev = self.device  # a dataset's CPU sample goes to the model (a no-op on the CPU)
        rgb, depth, depth_mask = rgb.to(dev), depth.to(dev), depth_mask.to(dev)
        region, rects, n_skipped = image_candidates(
            rgb, depth, depth_mask, intrinsics=self.intrinsics, region_kwargs=self.region_kwargs, stride=self.stride, sizes=self.sizes,
            angles_deg=self.angles_deg, learned_sizes=self.learned_sizes, size_prior=self.size_prior, image_id=image_id)
        channels, mask = rgbd_to_channels(rgb, depth, depth_mask, self.intrinsics)
        rects = rects.to(channels.device)
        shared = shares_crops(self.model, self.share_crops)
        with _compile.compiling(self.compile):
            scores, n_codes = exact_scores(self.model, channels, mask, rects, share=shared, chunk_size=self.chunk_size,
                                           chunks=lambda n, step: self._chunks(n, step, image_id))
        if self.size_prior is not None:
            scores = scores.double() + self.size_prior(rects).to(scores.device)
        order, consensus = rank_with_consensus(rank_candidates(scores, rects.shape[0]), scores, rects, n=self.consensus,
                                               temperature=self.consensus_temperature, top_k=self.top_k)
        best = order[: self.top_k]
        top = rects[best]
        seconds = time.perf_counter() - t0
        info = {"detector": "exact", "box": list(region.box), "fallback": region.fallback, "reason": region.reason,
                "n_candidates": int(rects.shape[0]), "skipped_sizes": n_skipped, "seconds": seconds, "candidate_index": best.tolist(), "shared_crops": shared,
                "n_codes": n_codes, "gflop": n_codes * self._flops_per_code() / 1e9, "float32_matmul": float32_matmul(),
                "compile": self.compile}
        if consensus is not None:
            info["consensus"] = consensus
        return Detections(rects=top.double(), corners=centre_to_corners(top.double()), scores=scores[best], n_candidates=int(rects.shape[0]),
                          seconds=seconds, info=info)

    def _chunks(self, n: int, step: int, image_id: str | None):
        """``range(0, n, step)``, under a progress bar with ``progress``."""
        starts = _starts(n, step)
        if self.progress:
            from tqdm.auto import tqdm

            starts = tqdm(starts, desc=f"detect {image_id or ''}".strip(), unit="chunk", leave=False)
        return starts

    def _flops_per_code(self) -> float:
        """The two matmuls of one patch code, ZCA ``(P, P)`` and the atoms' correlations ``(K, P)``:
        ``2 P (P + K)`` (the coder's other steps, and LARS's or OMP's iterations, not counted)."""
        cfg = self.model.config
        return 2.0 * cfg.n_features * (cfg.n_features + cfg.n_components)


def _starts(n: int, step: int) -> range:
    """The chunks' starts, ``range(0, n, step)``: the default ``chunks`` of the scorers below."""
    return range(0, n, step)


def shares_crops(model: Any, share: bool = True) -> bool:
    """Whether :func:`exact_scores` scores from shared crops: with ``share`` and a model whose
    features are :class:`~dlsr_torch.pipeline.DLSRFeatures` (a stacked network has no per-patch
    shares, so its candidates are cropped one by one)."""
    from dlsr_torch.pipeline import DLSRFeatures

    return bool(share) and isinstance(model.features, DLSRFeatures)


def exact_scores(model: Any, channels: torch.Tensor, mask: torch.Tensor, rects: torch.Tensor, *, share: bool = True,
                 chunk_size: int = 4096, chunks=None) -> tuple[torch.Tensor, int]:
    """The recognition scores of ``rects`` ``(M, 5)`` (centre form; a ``theta`` outside ``[-pi/2, pi/2)`` is wrapped, :func:`~dlsr_torch.detection.candidates.scorable_candidates`): what
    :class:`ExactDetector` scores its grid with, and :class:`~dlsr_torch.detection.fast.FastDetector`
    its ``rescore_top`` best.

    With ``share`` and a model whose features are :class:`~dlsr_torch.pipeline.DLSRFeatures`,
    from the crops of their long sides (:func:`shared_crop_scores`); otherwise (a stacked
    network, or ``share=False``) each candidate is cropped and scored on its own
    (:meth:`GraspRecognizer.decision_function`), ``chunk_size`` at a time. The same scores to
    float roundoff.

    Args:
        model: a fitted :class:`~dlsr_torch.pipeline.GraspRecognizer`.
        channels: ``(1, 8, H, W)`` float32 channels; ``mask``: ``(1, H, W)`` bool (as
            :func:`dlsr_torch.channels.rgbd_to_channels` gives them).
        share: share the crops where the model allows it.
        chunk_size: candidates per chunk (bounds the memory).
        chunks: ``chunks(n, step)`` giving the chunks' starts (a progress bar); default
            ``range(0, n, step)``.

    Returns:
        ``(M,)`` float64 scores and the patch codes it ran.
    """
    from dlsr_torch.crops import crop_rectangles

    if shares_crops(model, share):  # which checks and wraps rects itself
        return shared_crop_scores(model, channels, mask, rects, chunk_size=chunk_size, chunks=chunks)
    rects = scorable_candidates(rects)  # refused if some cannot be cropped; theta wrapped
    size, p = model.config.crop_size, model.config.patch_size
    scores = [torch.zeros(0, dtype=torch.float64, device=rects.device)]
    for s in (chunks or _starts)(rects.shape[0], chunk_size):
        chunk = rects[s : s + chunk_size]
        crops, crop_mask = crop_rectangles(channels, mask, chunk, None, size=size, chunk_size=chunk_size)
        scores.append(model.decision_function(crops, crop_mask).double())
    return torch.cat(scores), rects.shape[0] * (size - p + 1) ** 2


def shared_crop_scores(model: Any, channels: torch.Tensor, mask: torch.Tensor, rects: torch.Tensor, *, chunk_size: int = 4096,
                       chunks=None) -> tuple[torch.Tensor, int]:
    """The recognition scores of ``rects`` ``(M, 5)`` (centre form; a ``theta`` outside ``[-pi/2, pi/2)`` is wrapped, :func:`~dlsr_torch.detection.candidates.scorable_candidates`) from the
    crops of their long sides (module docstring, "Shared crops"): ``model.decision_function`` of
    each candidate's own crop, to float roundoff, and the number of patches coded.

    Any set of candidates: they are grouped by ``(L, x, y, θ)``; a chunk holds
    ``chunk_size // 8`` groups (about ``chunk_size`` candidates on the paper's grid), sorted by
    ``L`` so that a chunk has few ``(w, h)``. Per chunk: the square crops and every patch's share
    (:meth:`DLSRFeatures.patch_scores`), then per ``(w, h)`` the shares of the patches its band
    leaves whole, plus those of the patches its band's edge cuts, coded again from the square
    crops with the band masked (as :func:`~dlsr_torch.crops.crop_rectangles` masks it). The
    exact detector scores its grid this way, and the fast detector its ``rescore_top`` best.

    Args:
        model: a fitted :class:`~dlsr_torch.pipeline.GraspRecognizer` with
            :class:`~dlsr_torch.pipeline.DLSRFeatures`.
        channels: ``(1, 8, H, W)`` float32 channels; ``mask``: ``(1, H, W)`` bool (as
            :func:`dlsr_torch.channels.rgbd_to_channels` gives them).
        chunk_size: candidates per chunk (bounds the memory).
        chunks: ``chunks(n, step)`` giving the chunks' first groups (a progress bar); default
            ``range(0, n, step)``.

    Returns:
        ``(M,)`` float64 scores and the patch codes it ran.
    """
    import torch.nn.functional as F

    from dlsr_torch.crops import crop_rectangles
    from dlsr_torch.crops.rectangles import rectangle_band
    from dlsr_torch.detection.folding import svm_quadrant_weights

    rects = scorable_candidates(rects)  # its squares would hide a w or h <= 0
    features = model.features
    size, p = model.config.crop_size, model.config.patch_size
    weights, bias = svm_quadrant_weights(model)
    m = rects.shape[0]
    big = torch.maximum(rects[:, 3], rects[:, 4])
    squares, group = torch.unique(torch.stack([big, rects[:, 0], rects[:, 1], rects[:, 2]], dim=1), dim=0, return_inverse=True)
    shapes, kind = torch.unique(rects[:, 3:5], dim=0, return_inverse=True)
    bands = rectangle_band(torch.cat([shapes.new_zeros(shapes.shape[0], 3), shapes], dim=1), size)  # (T, S, S)
    cover = F.avg_pool2d(bands[:, None].double(), p, 1, divisor_override=1).flatten(1)  # (T, L): band pixels per patch
    whole = (cover == p * p).double()  # patches the band leaves whole
    cut = [((c > 0) & (c < p * p)).nonzero().squeeze(1) for c in cover]  # patches its edge cuts
    order = torch.argsort(group, stable=True)
    bounds = torch.searchsorted(group[order], torch.arange(0, squares.shape[0] + 1, device=group.device)).tolist()
    scores = torch.empty(m, dtype=torch.float64, device=rects.device)
    per_kind = torch.bincount(kind, minlength=len(cut)).tolist()
    n_codes = squares.shape[0] * cover.shape[1] + sum(int(c.numel()) * k for c, k in zip(cut, per_kind))  # squares, then cut patches
    per_chunk = max(1, chunk_size // 8)
    for g0 in (chunks or _starts)(squares.shape[0], per_chunk):
        g1 = min(g0 + per_chunk, squares.shape[0])
        cand = order[bounds[g0] : bounds[g1]]
        sq = squares[g0:g1]
        sq = torch.stack([sq[:, 1], sq[:, 2], sq[:, 3], sq[:, 0], sq[:, 0]], dim=1)  # (x, y, θ, L, L)
        crops, crop_mask = crop_rectangles(channels, mask, sq, None, size=size, chunk_size=chunk_size)
        shares = features.patch_scores(crops, crop_mask, weights)  # (g, L)
        local, kinds = group[cand] - g0, kind[cand]
        total = (shares[local] * whole[kinds]).sum(dim=1)
        for t in torch.unique(kinds).tolist():
            if cut[t].numel() == 0:
                continue
            sel = (kinds == t).nonzero().squeeze(1)
            src = local[sel]
            band = bands[t]
            total[sel] += features.patch_scores(crops[src] * band.to(crops.dtype), crop_mask[src] & band, weights,
                                                positions=cut[t]).sum(dim=1)
        scores[cand] = total + bias.to(total.device)
    return scores, n_codes
