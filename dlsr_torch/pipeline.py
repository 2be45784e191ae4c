r"""The DLSR grasp-recognition pipeline of Trottier, Giguère, Chaib-draa (WACV 2017), end to end.

    rectangle crops (N, C, S, S) + mask (N, S, S)
      -> patches (N, L, P)                       dlsr_torch.patches.extract_patches
      -> per-channel standardization, ZCA        dlsr_torch.patches (optionally each patch normalized)
      -> codes (N, L, K)                         dlsr_torch.coding (one of Table 1's coders)
      -> polarity split (N, L, 2K)               Coates & Ng 2011
      -> quadrant sum pooling (N, 4 * 2K)        dlsr_torch.pooling
      -> standardized features, L2-SVM score      dlsr_torch.heads.LinearSVM

The first two steps run as one pass over the patches
(:meth:`~dlsr_torch.patches.ChannelStandardizer.transform_crops`: the crops are standardized
before the patches are cut, each patch's statistics come from box sums), and the split and the
pooling as one (:meth:`~dlsr_torch.pooling.QuadrantSumPool.forward_split`), for the same
features as the chain above to float roundoff.

:class:`DLSRFeatures` is the feature extractor (one Module, used per rectangle here and by the
detectors); :class:`GraspRecognizer` adds the SVM head and the unsupervised + supervised ``fit``.
:class:`PipelineConfig` holds every hyper-parameter, validated once.

Symbols: N rectangles, C = 8 channels, S crop side, L patches per crop, P = C p p, K atoms.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Callable, Iterable

import torch
from torch import nn

from dlsr_torch.coding.natural import Coder, CoderSpec, check_learner_coder, resolve_coder
from dlsr_torch.crops.symmetry import check_augment, symmetry_copies
from dlsr_torch.errors import ConfigError, NotFittedError, check_config_number, check_float, check_seed, check_shape
from dlsr_torch.patches.standardize import check_patch_norm
from dlsr_torch.pooling import QuadrantSumPool

__all__ = ["PipelineConfig", "DLSRFeatures", "GraspRecognizer", "rectangle_crops", "labelled_crops"]


TRAINING_ONLY_OPTIONS = frozenset({"dictionary_epochs"})

#: the top-level sections of a LightningCLI config file (``configs/``; ``python -m train fit --config``)
LIGHTNING_SECTIONS = frozenset({"model", "data", "trainer", "seed_everything", "ckpt_path", "optimizer", "lr_scheduler"})


@dataclass
class PipelineConfig:
    """Every hyper-parameter of the recognition pipeline.

    Attributes:
        learner: dictionary learner, one of ``odl0, odl1, gsvq, nkm, rp, r``.
        coder: feature coder, one of ``lars, mlars, omp, momp, st, kmt, n`` (``n`` = the
            learner's natural coder, see :mod:`dlsr_torch.coding.natural`).
        n_components: dictionary size d (300 in the paper).
        alpha: lambda of LARS coding and of ODL-1 learning.
        n_nonzero_coefs: gamma of OMP coding and of ODL-0 learning.
        tau: soft-threshold of the ST coder.
        C: the L2-SVM's regularization constant.
        crop_size: S, the crop side (24 in the paper).
        patch_size: p, the patch side (6 in the paper).
        n_channels: C (8: R, G, B, gray, depth, Nx, Ny, Nz).
        zca_eps: ZCA regularizer added to the eigenvalues of the standardized-patch covariance
            (0.1, as Coates, Lee, Ng 2011 use on normalized patches).
        patch_norm: after the per-channel standardization (global statistics), each patch is
            normalized on its own, per channel over its valid entries, before ZCA
            (:func:`dlsr_torch.patches.normalize_patches`, as Coates, Lee, Ng 2011 normalize
            patches): ``"none"`` (the default), ``"center"`` (its mean removed) or
            ``"standardize"`` (then divided by ``sqrt(var + patch_norm_eps)``).
        patch_norm_eps: the variance regularizer of ``patch_norm="standardize"``, in
            standardized units.
        max_train_patches: at most this many fully valid whitened patches, drawn at random, go
            into dictionary learning (the statistics of standardization and ZCA use all).
        learner_kwargs: extra keyword arguments of the learner (``max_iter``, ``batch_size``, ...).
        chunk_size: rectangles per chunk when coding, to bound memory.
        random_negatives: per training image, this many extra negatives drawn at random from the
            detection grid's distribution (centres within 40 px of a labelled positive, w and h
            in 10..90 px, angles every 15 degrees) that fail the rectangle metric against every
            positive (:func:`random_negative_rectangles`). 0, the default, trains on the
            labelled rectangles only, as the paper's recognition experiments do; detection
            models benefit from them, since a detector scores many rectangles unlike any
            labelled one. Recognition accuracy is always measured on labelled rectangles.
        rotated_negatives: per positive, this many turned copies as negatives
            (:func:`rotated_negative_rectangles`, 0 to 3).
        augment: symmetry copies of every training crop, from ``["turn", "mirror"]``
            (:mod:`dlsr_torch.crops.symmetry`): the grasp turned by 180 degrees, and the grasp
            mirrored (normals reflected). ``[]``, the default, trains on the crops as the paper
            does. The copies are made where training crops are built (:func:`labelled_crops`
            with ``augment=``, the cross-validations, the mining, the CLI and Lightning
            training); ``GraspRecognizer.fit`` trains on the crops it is given. Test crops are
            never copied.
        seed: seed of every random draw of ``fit``.
    """

    learner: str = "nkm"
    coder: str = "n"
    n_components: int = 300
    alpha: float = 0.1
    n_nonzero_coefs: int = 5
    tau: float = 0.0
    C: float = 1.0
    crop_size: int = 24
    patch_size: int = 6
    n_channels: int = 8
    zca_eps: float = 0.1
    patch_norm: str = "none"
    patch_norm_eps: float = 0.1
    max_train_patches: int = 200_000
    learner_kwargs: dict = field(default_factory=dict)
    chunk_size: int = 256
    random_negatives: int = 0
    rotated_negatives: int = 0
    augment: list = field(default_factory=list)
    seed: int = 0

    def __post_init__(self) -> None:
        self.learner, self.coder = check_learner_coder(self.learner, self.coder)
        for name in ("n_components", "crop_size", "patch_size", "n_channels", "max_train_patches", "chunk_size", "n_nonzero_coefs"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"{name} must be a positive integer, got {v!r}")
        if isinstance(self.random_negatives, bool) or not isinstance(self.random_negatives, int) or self.random_negatives < 0:
            raise ConfigError(f"random_negatives must be an integer >= 0, got {self.random_negatives!r}")
        check_rotated_negatives(self.rotated_negatives)
        check_patch_norm(self.patch_norm, self.patch_norm_eps)
        self.augment = check_augment(self.augment)
        if self.patch_size > self.crop_size:
            raise ConfigError(f"patch_size ({self.patch_size}) must not exceed crop_size ({self.crop_size})")
        for name in ("C", "alpha", "zca_eps"):
            check_config_number(name, getattr(self, name))
        check_config_number("tau", self.tau, positive=False)
        check_seed(self.seed)
        from dlsr_torch.dictionaries import check_learner_kwargs

        check_learner_kwargs(self.learner, self.learner_kwargs, self.coder)  # a typo is named now, not after cropping

    @property
    def n_features(self) -> int:
        """P = C p p, the patch length."""
        return self.n_channels * self.patch_size * self.patch_size

    def coder_spec(self) -> CoderSpec:
        return resolve_coder(self.coder, self.learner, alpha=self.alpha, n_nonzero_coefs=self.n_nonzero_coefs, tau=self.tau)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PipelineConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"unknown pipeline option(s) {unknown}; known options: {sorted(known)}")
        return cls(**d)

    @classmethod
    def from_yaml(cls, path: str | os.PathLike) -> "PipelineConfig":
        """Read the ``model:`` section of a YAML config (the LightningCLI layout of
        ``configs/``; a file without a ``model:`` key is read whole)."""
        import yaml

        from dlsr_torch.errors import DataFormatError

        path = Path(path)
        if path.is_dir():
            raise DataFormatError("is a folder; --config names a YAML file such as configs/recognition/nkm_n.yaml", path)
        if not path.is_file():
            raise DataFormatError("config file not found", path)
        try:
            doc = yaml.safe_load(path.read_text())
        except (OSError, UnicodeDecodeError) as exc:
            raise DataFormatError(f"cannot read the config as text ({exc})", path) from None
        except yaml.YAMLError as exc:
            raise DataFormatError(f"not valid YAML: {exc}", path) from None
        if not isinstance(doc, dict):
            raise DataFormatError("a config must be a YAML mapping", path)
        if "model" in doc:
            # the LightningCLI layout: anything else at the top level is a typo or a pipeline
            # option indented wrongly (it would be silently ignored)
            stray = sorted(set(doc) - LIGHTNING_SECTIONS)
            if stray:
                raise DataFormatError(
                    f"top-level key(s) {stray} are not sections of a LightningCLI config ({', '.join(sorted(LIGHTNING_SECTIONS))}); "
                    "pipeline options go under 'model:'", path)
        section = doc.get("model", doc)
        if isinstance(section, dict) and "init_args" in section:
            section = section["init_args"]
        if not isinstance(section, dict):
            raise DataFormatError("the model section must be a mapping of pipeline options", path)
        # options of the Lightning training module only (train/module.py), not of the pipeline
        section = {k: v for k, v in section.items() if k not in TRAINING_ONLY_OPTIONS}
        try:
            return cls.from_dict(section)
        except (ConfigError, TypeError) as exc:
            raise ConfigError(f"{path}: {exc}") from None

    def replace(self, **changes: Any) -> "PipelineConfig":
        d = self.to_dict()
        d.update(changes)
        return PipelineConfig.from_dict(d)


# ------------------------------------------------------------------------------------------------
def rectangle_crops(sample: Any, corners: torch.Tensor, *, size: int = 24, intrinsics=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Crops of the rectangles ``corners (N, 4, 2)`` of one RGB-D sample.

    ``sample`` has ``rgb (3, H, W)``, ``depth (H, W)`` and ``depth_mask (H, W)`` (a
    :class:`dlsr_torch.data.GraspSample`). Returns ``crops (N, C, S, S)`` float32 and
    ``crop_mask (N, S, S)`` bool.
    """
    from dlsr_torch.channels import rgbd_to_channels
    from dlsr_torch.crops import crop_rectangles
    from dlsr_torch.errors import check_sample
    from dlsr_torch.geometry import corners_to_centre

    check_sample(sample)
    if not isinstance(corners, torch.Tensor):
        raise TypeError(f"corners must be a torch.Tensor (N, 4, 2), got {type(corners).__name__}")
    check_shape(corners, "corners", (None, 4, 2))
    channels, mask = rgbd_to_channels(sample.rgb, sample.depth, sample.depth_mask, intrinsics)
    if channels.dim() == 3:
        channels, mask = channels[None], mask[None]
    if corners.shape[0] == 0:
        return channels.new_zeros(0, channels.shape[1], size, size), mask.new_zeros(0, size, size)
    rects = corners_to_centre(corners.double()).to(channels.dtype)
    return crop_rectangles(channels, mask, rects, None, size=size)


#: the detection grid of Trottier et al. (2017): sides 10..90 px, angles every 15 degrees
GRID_SIZES = tuple(range(10, 91, 10))
GRID_ANGLES_DEG = tuple(range(0, 166, 15))


def random_negative_rectangles(
    positives: torch.Tensor,
    n: int,
    *,
    image_size: tuple[int, int],
    generator: torch.Generator,
    radius: float = 40.0,
) -> torch.Tensor:
    """Up to ``n`` random rectangles that are *not* grasps under the rectangle metric.

    Candidates follow the detection grid's distribution (w, h in ``GRID_SIZES``, angles in
    ``GRID_ANGLES_DEG``) with centres uniform within ``radius`` px of a random positive's centre
    and inside the image; those within 30 degrees and above 25 % Jaccard of any positive
    (:func:`dlsr_torch.geometry.rectangle_metric_batch`) are rejected.

    Args:
        positives: ``(M, 4, 2)`` corners of the image's grasps (M >= 1).
        n: how many to return at most.
        image_size: ``(H, W)``.
        generator: the source of randomness.

    Returns:
        ``(n', 4, 2)`` float64 corners, ``n' <= n``.
    """
    from dlsr_torch.geometry import centre_to_corners, corners_to_centre, rectangle_metric_batch

    if n == 0 or positives.shape[0] == 0:
        return torch.zeros(0, 4, 2, dtype=torch.float64)
    h, w = image_size
    m = 4 * n + 8  # oversample: most draws are not grasps, a few are rejected
    centres = corners_to_centre(positives.double())[:, :2]
    pick = torch.randint(0, centres.shape[0], (m,), generator=generator)
    offset = (torch.rand(m, 2, generator=generator, dtype=torch.float64) * 2 - 1) * radius
    xy = centres[pick] + offset
    xy[:, 0] = xy[:, 0].clamp(0, w - 1)
    xy[:, 1] = xy[:, 1].clamp(0, h - 1)
    sizes = torch.tensor(GRID_SIZES, dtype=torch.float64)
    angles = torch.tensor(GRID_ANGLES_DEG, dtype=torch.float64) * (math.pi / 180)
    wh = sizes[torch.randint(0, len(GRID_SIZES), (m, 2), generator=generator)]
    theta = angles[torch.randint(0, len(GRID_ANGLES_DEG), (m,), generator=generator)]
    cand = centre_to_corners(torch.cat([xy, theta[:, None], wh], dim=1))
    ok = ~rectangle_metric_batch(cand, positives.double())
    return cand[ok][:n]


#: the turns of :func:`rotated_negative_rectangles`, in the order ``rotated_negatives`` takes them
ROTATED_NEGATIVE_TURNS_DEG = (90.0, 45.0, 135.0)


def check_rotated_negatives(n: Any) -> None:
    """Raise :class:`ConfigError` unless ``n`` is a valid ``rotated_negatives`` (an integer in
    ``0 .. len(ROTATED_NEGATIVE_TURNS_DEG)``)."""
    if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= len(ROTATED_NEGATIVE_TURNS_DEG):
        raise ConfigError(f"rotated_negatives must be an integer in 0..{len(ROTATED_NEGATIVE_TURNS_DEG)}, got {n!r}")


def rotated_negative_rectangles(positives: torch.Tensor, n: int = 3) -> torch.Tensor:
    """Each positive turned about its centre by the first ``n`` of
    :data:`ROTATED_NEGATIVE_TURNS_DEG`, kept where the turned rectangle fails the rectangle
    metric (angle within 30 degrees and Jaccard above 25 %) against every positive.

    A grasp turned by 45 degrees or more is the wrong closing direction at the right place: these
    negatives teach the SVM the angle, which the detector's top-1 most often gets wrong. A turn
    that lands on another labelled grasp (a round object's grasps at every angle) is dropped.

    Args:
        positives: ``(M, 4, 2)`` corners of the image's grasps.
        n: turns per positive, 0 to 3.

    Returns:
        ``(M', 4, 2)`` float64 corners, ``M' <= n M``, positive-major (all turns of the first
        positive first).
    """
    from dlsr_torch.geometry import centre_to_corners, corners_to_centre, rectangle_metric_batch

    if not 0 <= n <= len(ROTATED_NEGATIVE_TURNS_DEG):
        raise ValueError(f"n must be in 0..{len(ROTATED_NEGATIVE_TURNS_DEG)}, got {n!r}")
    if n == 0 or positives.shape[0] == 0:
        return torch.zeros(0, 4, 2, dtype=torch.float64)
    centre = corners_to_centre(positives.double())  # (M, 5): x, y, theta (rad), w, h
    turns = torch.tensor(ROTATED_NEGATIVE_TURNS_DEG[:n], dtype=torch.float64) * (math.pi / 180)
    turned = centre[:, None, :].repeat(1, n, 1)
    turned[..., 2] += turns
    cand = centre_to_corners(turned.reshape(-1, 5))
    return cand[~rectangle_metric_batch(cand, positives.double())]


def labelled_crops(
    samples: Iterable[Any],
    *,
    size: int = 24,
    intrinsics=None,
    progress: Callable | None = None,
    random_negatives: int = 0,
    seed: int = 0,
    rotated_negatives: int = 0,
    augment: list | tuple = (),
    return_angles: bool = False,
):
    """Crops of every positive and negative rectangle of ``samples``.

    Args:
        random_negatives: per image, this many extra negatives from
            :func:`random_negative_rectangles`, drawn with a generator seeded by ``(seed, i)``.
        rotated_negatives: per positive, this many turned copies as negatives
            (:func:`rotated_negative_rectangles`), after the random ones.
        augment: symmetry copies of every crop (:func:`dlsr_torch.crops.symmetry_copies`), for
            training sets: the result is the ``N`` crops, then each copy of all of them.
        return_angles: also return each crop's rectangle angle (for copies made later).

    Returns:
        crops ``(N, C, S, S)``, crop_mask ``(N, S, S)``, labels ``(N,)`` bool (True = grasp),
        image_index ``(N,)`` int64 (position of the sample in the iteration), and with
        ``return_angles`` theta ``(N,)`` float64 (radians, wrapped to ``[-π/2, π/2)``; a copy
        carries its rectangle's angle); ``N`` counts the copies.
    """
    from dlsr_torch.geometry import corners_to_centre

    augment = check_augment(augment)
    all_c, all_m, all_y, all_i, all_t = [], [], [], [], []
    it = samples if progress is None else progress(samples)
    for i, s in enumerate(it):
        corners = torch.cat([s.positives.double(), s.negatives.double()])
        if random_negatives:
            g = torch.Generator().manual_seed(int(seed) * 1_000_003 + i)
            extra = random_negative_rectangles(s.positives, random_negatives, image_size=tuple(s.rgb.shape[-2:]), generator=g)
            corners = torch.cat([corners, extra])
        if rotated_negatives:
            corners = torch.cat([corners, rotated_negative_rectangles(s.positives, rotated_negatives)])
        c, m = rectangle_crops(s, corners, size=size, intrinsics=intrinsics)
        y = torch.zeros(corners.shape[0], dtype=torch.bool)
        y[: s.positives.shape[0]] = True
        all_c.append(c), all_m.append(m), all_y.append(y), all_i.append(torch.full((corners.shape[0],), i, dtype=torch.long))
        all_t.append(corners_to_centre(corners)[:, 2])  # (0,) for an image without rectangles
    if not all_c:
        raise ValueError("samples is empty: no image to take rectangles from")
    crops, mask, labels, index, theta = (torch.cat(t) for t in (all_c, all_m, all_y, all_i, all_t))
    if augment:
        crops, mask, source = symmetry_copies(crops, mask, theta, augment)
        labels, index, theta = labels[source], index[source], theta[source]
    return (crops, mask, labels, index, theta) if return_angles else (crops, mask, labels, index)


# ------------------------------------------------------------------------------------------------
class DLSRFeatures(nn.Module):
    """Rectangle crops to pooled sparse-code features ``(N, C, S, S), (N, S, S) -> (N, 8K)``.

    Holds the per-channel standardizer, the ZCA whitening, the dictionary ``(K, P)`` (a buffer
    with unit-norm rows) and the coder. The order of the ``8K`` features is quadrant-major: four
    blocks (top-left, top-right, bottom-left, bottom-right) of ``2K`` polarity-split codes
    ``[max(w, 0), max(-w, 0)]``.

    A patch with no valid entry (all padding or missing depth) contributes nothing to the pools.
    """

    def __init__(self, config: PipelineConfig):
        super().__init__()
        from dlsr_torch.patches import ChannelStandardizer, ZCAWhitening

        self.config = config
        self.standardizer = ChannelStandardizer(config.n_channels, config.patch_size, patch_norm=config.patch_norm,
                                                patch_eps=config.patch_norm_eps)
        self.whitening = ZCAWhitening(eps=config.zca_eps)
        self.register_buffer("dictionary", torch.zeros(0, config.n_features))
        self.coder = Coder.from_spec(config.coder_spec())
        self.pool = QuadrantSumPool(config.crop_size, config.patch_size)

    # -- state ---------------------------------------------------------------------------------
    @property
    def is_fitted(self) -> bool:
        return self.dictionary.shape[0] > 0

    @property
    def n_output_features(self) -> int:
        return 4 * 2 * self.config.n_components

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        key = prefix + "dictionary"
        if key in state_dict:
            self.dictionary = torch.empty_like(state_dict[key])
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _check_crops(self, crops: torch.Tensor, crop_mask: torch.Tensor) -> None:
        cfg = self.config
        check_shape(crops, "crops", (None, cfg.n_channels, cfg.crop_size, cfg.crop_size))
        check_shape(crop_mask, "crop_mask", (crops.shape[0], cfg.crop_size, cfg.crop_size))
        check_float(("crops", crops))

    def patches(self, crops: torch.Tensor, crop_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Standardized-then-whitened patches ``(N, L, P)`` and their mask ``(N, L, P)``."""
        w, _, m = self._whitened(crops, crop_mask, with_mask=True)
        return w, m

    def _whitened(self, crops: torch.Tensor, crop_mask: torch.Tensor, *, with_mask: bool, positions: torch.Tensor | None = None):
        """Whitened patches ``(N, L, P)``, which patches have a valid pixel ``(N, L)`` and,
        with ``with_mask``, the entry mask ``(N, L, P)`` (else None).

        The patches are cut from crops standardized per channel, and normalized per patch from
        box sums (:meth:`ChannelStandardizer.transform_crops`): the values of
        ``extract_patches`` then ``standardizer.transform``, in one pass over the patches.
        ``positions`` ``(L',)`` int64: only those patches (row-major indices) are whitened and
        returned, ``L = L'``.
        """
        x, counts, m = self.standardizer.transform_crops(crops, crop_mask, with_mask=with_mask, positions=positions)
        n, l, p = x.shape
        w = self.whitening.transform(x.reshape(n * l, p)).reshape(n, l, p)
        return w, counts > 0, m

    # -- unsupervised fit ----------------------------------------------------------------------
    def fit(self, crops: torch.Tensor, crop_mask: torch.Tensor, *, generator: torch.Generator | None = None) -> "DLSRFeatures":
        """Fit standardization, ZCA and the dictionary on training crops (labels unused)."""
        from dlsr_torch.dictionaries.unsupervised import fit_whitened_dictionary
        from dlsr_torch.patches import extract_patches

        self._check_crops(crops, crop_mask)
        cfg = self.config
        g = generator if generator is not None else torch.Generator().manual_seed(cfg.seed)

        def chunks():
            for s in range(0, crops.shape[0], cfg.chunk_size):
                yield extract_patches(crops[s : s + cfg.chunk_size], crop_mask[s : s + cfg.chunk_size], cfg.patch_size)

        self.dictionary = fit_whitened_dictionary(chunks, self.standardizer, self.whitening, cfg, generator=g)
        return self

    # -- features ------------------------------------------------------------------------------
    def forward(self, crops: torch.Tensor, crop_mask: torch.Tensor) -> torch.Tensor:
        """Features ``(N, 8K)`` of crops ``(N, C, S, S)`` with masks ``(N, S, S)``."""
        coder = self.coder
        return self._features(crops, crop_mask, lambda x, d, m: coder(x, d, m if coder.uses_mask else None).unsqueeze(0), 1)[0]

    def forward_alphas(self, crops: torch.Tensor, crop_mask: torch.Tensor, alphas) -> torch.Tensor:
        """Features ``(A, N, 8K)`` of a LARS or masked-LARS coder at each lambda of ``alphas``,
        from one homotopy path per patch (:meth:`Coder.forward_alphas`); ``[a]`` equals
        ``forward`` with the coder's alpha set to ``alphas[a]``."""
        coder = self.coder
        return self._features(crops, crop_mask, lambda x, d, m: coder.forward_alphas(x, d, m, alphas), len(alphas))

    def _coded(self, crops: torch.Tensor, crop_mask: torch.Tensor, code, positions: torch.Tensor | None = None):
        """Chunk by chunk of ``config.chunk_size`` crops: the codes ``(A, n, L, K)`` of the
        patches, from ``code(x (n L, P), dictionary, mask (n L, P) or None) -> (A, n L, K)``, and
        which patches have a valid pixel ``(n, L)`` (``positions``: only those patches)."""
        if not self.is_fitted:
            raise NotFittedError("DLSRFeatures is not fitted; call fit(crops, crop_mask) on training crops first")
        self._check_crops(crops, crop_mask)
        step = self.config.chunk_size
        dictionary = self.dictionary.to(device=crops.device, dtype=crops.dtype)
        with_mask = self.coder.uses_mask
        for s in range(0, crops.shape[0], step):
            w, valid, m = self._whitened(crops[s : s + step], crop_mask[s : s + step], with_mask=with_mask, positions=positions)
            n, l, p = w.shape
            codes = code(w.reshape(n * l, p), dictionary, m.reshape(n * l, p) if with_mask else None)
            yield codes.reshape(codes.shape[0], n, l, -1), valid

    def _features(self, crops: torch.Tensor, crop_mask: torch.Tensor, code, n_sets: int) -> torch.Tensor:
        """Patches, codes ``code(x (L, P), dictionary, mask (L, P)) -> (A, L, K)``, polarity split
        and quadrant pooling, chunk by chunk: ``(A, N, 8K)``."""
        out = []
        for codes, valid in self._coded(crops, crop_mask, code):
            a, n, l = codes.shape[:3]
            pooled = self.pool.forward_split(codes.reshape(a * n, l, -1), valid.repeat(a, 1), nonnegative=self.coder.nonnegative)
            out.append(pooled.reshape(a, n, -1))
        if not out:
            return crops.new_zeros(n_sets, 0, self.n_output_features)
        return torch.cat(out, dim=1)

    def patch_scores(self, crops: torch.Tensor, crop_mask: torch.Tensor, weights: torch.Tensor,
                     positions: torch.Tensor | None = None) -> torch.Tensor:
        """Each patch's share of a linear score of the pooled features: ``(N, L)`` float64.

        A linear function ``ω · f`` of the features ``f = forward(crops, crop_mask)``, with
        ``ω`` ``(4, 2K)`` one weight vector per quadrant (quadrant-major, as ``f``: an SVM with
        its feature scaling folded in, :func:`dlsr_torch.detection.folding.svm_quadrant_weights`),
        is a sum over patches, because the pooling is: patch ``l`` with code ``c_l`` adds
        ``Σ_q a_ql (ω_q⁺ · max(c_l, 0) + ω_q⁻ · max(-c_l, 0))`` (``a_ql`` its quadrant
        weights, :func:`~dlsr_torch.pooling.quadrant_weights`), and 0 if it has no valid entry.
        So ``patch_scores(crops, crop_mask, ω).sum(1)`` equals ``forward(crops, crop_mask) @
        ω.reshape(-1)`` to float roundoff.

        Patches are coded one by one, so a patch's share depends only on its own entries and
        entry mask: rectangles that share a crop up to the padding band share the shares of
        the patches the band does not cut (:class:`~dlsr_torch.detection.exact.ExactDetector`).

        Args:
            crops, crop_mask: ``(N, C, S, S)`` and ``(N, S, S)`` bool.
            weights: ``(4, 2K)`` float64.
            positions: ``(L',)`` int64 row-major patch indices: only those patches are coded,
                and the result is ``(N, L')``. None: all ``L``.
        """
        k = self.config.n_components
        check_shape(weights, "weights", (4, 2 * k))
        qw = self.pool.weights.to(crops.device, torch.float64)  # in float64 whatever the model's dtype
        if positions is not None:
            qw = qw[:, positions]
        omega = (qw.T @ weights.to(device=crops.device, dtype=torch.float64)).to(crops.dtype)  # (L', 2K)
        w_pos, w_neg = omega[:, :k], omega[:, k:]
        coder = self.coder
        out = []
        for codes, valid in self._coded(crops, crop_mask, lambda x, d, m: coder(x, d, m).unsqueeze(0), positions):
            codes = codes[0]  # (n, L', K)
            if coder.nonnegative:  # k-means triangle codes are >= 0: no negative half
                share = (codes * w_pos).sum(dim=2)
            else:
                share = (codes.clamp_min(0.0) * w_pos).sum(dim=2) - (codes.clamp_max(0.0) * w_neg).sum(dim=2)
            out.append(share.double() * valid)
        if not out:
            return crops.new_zeros(0, qw.shape[1], dtype=torch.float64)
        return torch.cat(out)

    def extra_repr(self) -> str:
        c = self.config
        return f"learner={c.learner}, coder={self.coder.extra_repr()}, n_components={c.n_components}, crop_size={c.crop_size}, patch_size={c.patch_size}"


class GraspRecognizer(nn.Module):
    """Is this rectangle a good grasp? :class:`DLSRFeatures` followed by an L2-SVM.

    ``forward(crops, crop_mask)`` returns the SVM decision value ``(N,)``; positive = grasp.
    """

    def __init__(self, config: PipelineConfig | None = None):
        super().__init__()
        from dlsr_torch.heads import LinearSVM

        self.config = config or PipelineConfig()
        self.features = DLSRFeatures(self.config)
        self.svm = LinearSVM(C=self.config.C)

    @property
    def is_fitted(self) -> bool:
        return self.features.is_fitted and self.svm.is_fitted

    def fit(self, crops: torch.Tensor, crop_mask: torch.Tensor, labels: torch.Tensor) -> "GraspRecognizer":
        """Learn the dictionary (unsupervised) and the SVM on training crops with bool labels."""
        check_shape(labels, "labels", (crops.shape[0],))
        self.features.fit(crops, crop_mask)
        return self.fit_head(self.features(crops, crop_mask), labels)

    def fit_head(self, features: torch.Tensor, labels: torch.Tensor, C: float | None = None) -> "GraspRecognizer":
        """Fit only the SVM on precomputed features (used by cross-validation over C)."""
        from dlsr_torch.heads import LinearSVM

        if C is not None and C != self.svm.C:
            self.config = self.config.replace(C=C)
            self.features.config = self.config
            old = self.svm  # a new C, the head's other options kept
            self.svm = LinearSVM(C=C, standardize=old.standardize, max_iter=old.max_iter, tol=old.tol,
                                 penalize_intercept=old.penalize_intercept)
        self.svm.fit(features.double(), labels)
        return self

    def decision_function(self, crops: torch.Tensor, crop_mask: torch.Tensor) -> torch.Tensor:
        if not self.is_fitted:
            raise NotFittedError("GraspRecognizer is not fitted; call fit(crops, crop_mask, labels) first")
        return self.svm.decision_function(self.features(crops, crop_mask).double())

    def forward(self, crops: torch.Tensor, crop_mask: torch.Tensor) -> torch.Tensor:
        return self.decision_function(crops, crop_mask)

    def predict(self, crops: torch.Tensor, crop_mask: torch.Tensor) -> torch.Tensor:
        """``(N,)`` bool: True where the rectangle is judged a grasp."""
        return self.decision_function(crops, crop_mask) > 0

    @property
    def device(self) -> torch.device:
        """The device of the model's buffers (``.to(device)`` moves them)."""
        return self.features.dictionary.device

    def score_rectangles(self, sample: Any, corners: torch.Tensor) -> torch.Tensor:
        """SVM scores ``(N,)`` of rectangles ``corners (N, 4, 2)`` of one RGB-D sample, on the
        model's :attr:`device` (a dataset's CPU sample and the corners are moved there)."""
        from types import SimpleNamespace

        from dlsr_torch.errors import check_sample

        check_sample(sample)
        dev = self.device
        if isinstance(corners, torch.Tensor):
            corners = corners.to(dev)
        fields = (sample.rgb, sample.depth, sample.depth_mask)
        if all(isinstance(t, torch.Tensor) for t in fields) and any(t.device != dev for t in fields):
            rgb, depth, depth_mask = (t.to(dev) for t in fields)  # other types: rectangle_crops names them
            sample = SimpleNamespace(rgb=rgb, depth=depth, depth_mask=depth_mask)
        crops, mask = rectangle_crops(sample, corners, size=self.config.crop_size)
        return self.decision_function(crops, mask)
