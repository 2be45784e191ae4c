r"""A prior over grasp rectangle sizes, learned from the training labels.

The recognition SVM scores a crop; it never sees the rectangle's size, because every crop is
rescaled to ``S x S``. A 10 x 10 px candidate and a 60 x 20 px one are both 24 x 24 crops, and
with sum pooling the square fills its crop (no masked padding band), so on the real Cornell
images the top-1 of the paper's grid was a 10 x 10 px square on the object in most images,
although almost no labelled grasp is that small (image-wise CV, NKM-N: 18.8 % and 37.5 % top-1
on folds 0 and 1 without the prior).

Detection therefore ranks candidates by

    score(r) = svm(r) + weight * log( p(w, h | grasp) / u(w, h) )

with ``p`` the smoothed histogram of the training grasps' ``(w, h)`` snapped to the grid's side
lengths and ``u`` uniform over the grid's ``(w, h)`` pairs (a candidate's a priori share): the
log-odds correction of a detector whose candidate distribution differs from the label
distribution. Only training labels enter ``p``; angles and positions are left alone.

**Learned sizes.** The prior also keeps the raw counts, so a detector can score only the
``(w, h)`` pairs of its grid that some training grasp has (``learned_sizes=True`` of
:class:`~dlsr_torch.detection.fast.FastDetector` and
:class:`~dlsr_torch.detection.exact.ExactDetector`, :meth:`SizePrior.seen`): the candidate
shapes learned from the training boxes, as detectors pick their anchor shapes (Redmon &
Farhadi, "YOLO9000", CVPR 2017, k-means on the training boxes). On the 80 Cornell images no
labelled grasp has both sides nearer 10 than 20 px, so the 10 x 10 px squares go, and with them
the fast detector's finest lattice (0.42 px), about 40 % of its flops. An approximation of the
paper's grid, off by default.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Iterable, Sequence

import torch

from dlsr_torch.errors import ConfigError, DroppedRectangleWarning, check_shape

__all__ = ["SizePrior", "check_learned_sizes", "check_size_prior", "keep_learned_sizes"]


@dataclass
class SizePrior:
    """``weight * log(p(w, h | grasp) / u(w, h))`` on the grid's side lengths.

    Attributes:
        sizes: the side lengths (pixels) of the candidate grid, increasing.
        log_ratio: ``(n, n)`` float64, ``[i, j]`` for ``w ~ sizes[i]``, ``h ~ sizes[j]``.
        weight: multiplies the log ratio (0: no prior).
        counts: ``(n, n)`` float64, the training grasps in each ``(w, h)`` bin, without the
            smoothing (what :meth:`seen` reads); None for a prior saved before they were kept.
    """

    sizes: tuple[int, ...]
    log_ratio: torch.Tensor
    weight: float = 1.0
    counts: torch.Tensor | None = None

    def __post_init__(self) -> None:
        n = len(self.sizes)
        if n == 0:
            raise ConfigError("a size prior needs at least one side length")
        check_shape(self.log_ratio, "log_ratio", (n, n))
        if self.counts is not None:
            check_shape(self.counts, "counts", (n, n))
            if not bool(torch.isfinite(self.counts).all()) or bool((self.counts < 0).any()):
                raise ConfigError("a size prior's counts must be finite and >= 0")
        if not (isinstance(self.weight, (int, float)) and not isinstance(self.weight, bool) and self.weight >= 0 and math.isfinite(self.weight)):
            raise ConfigError(f"size prior weight must be a finite number >= 0, got {self.weight!r}")

    @classmethod
    def fit(
        cls,
        positives: Iterable[torch.Tensor],
        *,
        sizes: Sequence[int] = tuple(range(10, 91, 10)),
        smoothing: float = 1.0,
        weight: float = 1.0,
    ) -> "SizePrior":
        """Fit on the training grasps.

        Args:
            positives: per training image, ``(N, 4, 2)`` corners of its grasps.
            sizes: the grid's side lengths, whole pixels, each once; each grasp's ``w`` and ``h``
                go to the nearest one (a side beyond the grid to its largest).
            smoothing: added to every ``(w, h)`` count (Laplace), so no size is ruled out.
            weight: see the class.

        Grasps with a non-finite corner or a side of 0 have no size and are left out, counted in
        one :class:`~dlsr_torch.errors.DroppedRectangleWarning` (the dataset reader drops such
        rectangles already; this guards grasps given directly).

        Raises:
            ConfigError: no grasp at all, bad ``smoothing``, sizes that are not distinct whole
            positive pixel lengths.
        """
        from dlsr_torch.geometry import corners_to_centre

        if not smoothing > 0:
            raise ConfigError(f"smoothing must be > 0, got {smoothing!r}")
        bad_size = [s for s in sizes if isinstance(s, bool) or not (math.isfinite(float(s)) and float(s) >= 1 and float(s) == int(float(s)))]
        if len(sizes) == 0 or bad_size or len({int(float(s)) for s in sizes}) < len(sizes):
            raise ConfigError(f"a size prior's sizes must be distinct whole pixel lengths >= 1, got {tuple(sizes)!r}")
        grid = torch.tensor(sorted(int(float(s)) for s in sizes), dtype=torch.float64)
        n = grid.shape[0]
        counts = torch.full((n, n), float(smoothing), dtype=torch.float64)
        total = dropped = 0
        for corners in positives:
            if corners.shape[0] == 0:
                continue
            c = corners_to_centre(corners.double())
            ok = torch.isfinite(c).all(dim=1) & (c[:, 3] > 0) & (c[:, 4] > 0)
            dropped += int((~ok).sum())
            c = c[ok]
            wi, hi = _nearest(grid, c[:, 3]), _nearest(grid, c[:, 4])
            counts.index_put_((wi, hi), torch.ones_like(wi, dtype=torch.float64), accumulate=True)
            total += int(c.shape[0])
        if dropped:
            warnings.warn(f"size prior: left out {dropped} grasp(s) with a non-finite corner or a side of 0 ({total} counted)",
                          DroppedRectangleWarning, stacklevel=2)
        if total == 0:
            raise ConfigError("a size prior needs at least one labelled grasp")
        log_ratio = (counts / counts.sum()).log() - math.log(1.0 / (n * n))
        return cls(tuple(int(s) for s in grid.tolist()), log_ratio, float(weight), counts - float(smoothing))

    @classmethod
    def from_dataset(cls, dataset, indices: Iterable[int] | None = None, **kwargs) -> "SizePrior":
        """:meth:`fit` on the grasps of images ``indices`` (all when None) of a dataset: from its
        parsed labels (:meth:`CornellDataset.rectangles`) when it keeps them, else from each
        sample's ``positives``. ``kwargs`` go to :meth:`fit`."""
        idx = range(len(dataset)) if indices is None else indices
        if hasattr(dataset, "rectangles"):
            return cls.fit((dataset.rectangles(i)[0] for i in idx), **kwargs)
        return cls.fit((dataset[i].positives for i in idx), **kwargs)

    def __call__(self, rects: torch.Tensor) -> torch.Tensor:
        """``(M,)`` float64 additive scores of rectangles ``(M, 5)`` (centre form)."""
        check_shape(rects, "rects", (None, 5))
        return self.weight * self.log_ratio.to(rects.device)[self._bins(rects)]

    def _bins(self, rects: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The ``(w, h)`` bin ``(i, j)`` of each rectangle ``(M, 5)``: the nearest fitted sides."""
        grid = torch.tensor(self.sizes, dtype=torch.float64, device=rects.device)
        r = rects.double()
        return _nearest(grid, r[:, 3]), _nearest(grid, r[:, 4])

    def seen(self, rects: torch.Tensor) -> torch.Tensor:
        """``(M,)`` bool: whether some training grasp lies in the ``(w, h)`` bin of each
        rectangle ``(M, 5)`` (centre form; the bins of :meth:`__call__`): the learned sizes.

        Raises:
            ConfigError: the prior has no counts (saved before they were kept: fit it again).
        """
        check_shape(rects, "rects", (None, 5))
        if self.counts is None:
            raise ConfigError("this size prior holds no grasp counts (it was saved before they were kept), so it cannot tell "
                              "which sizes the training grasps have; fit it again (SizePrior.fit, or train the model again)")
        return self.counts.to(rects.device)[self._bins(rects)] > 0

    def check_sizes(self, sizes: Sequence[float]) -> None:
        """Refuse candidate sides the prior cannot speak for.

        :meth:`__call__` gives a side the value of the nearest fitted one, which is right within
        half a grid step of the fitted range and meaningless beyond it (a 5000 px side would get
        the 90 px value). So every side must lie within half a step of ``[sizes[0], sizes[-1]]``
        (the end gaps; half the side itself for a one-size prior).

        Raises:
            ConfigError: a side outside that range (names it and the fitted sides).
        """
        lo, hi = float(self.sizes[0]), float(self.sizes[-1])
        if len(self.sizes) > 1:
            lo_gap, hi_gap = float(self.sizes[1]) - lo, hi - float(self.sizes[-2])
        else:
            lo_gap = hi_gap = lo
        outside = [s for s in sizes if not (lo - 0.5 * lo_gap <= float(s) <= hi + 0.5 * hi_gap)]
        if outside:
            raise ConfigError(
                f"candidate side(s) {', '.join(f'{float(s):g}' for s in outside)} px lie outside the size prior's "
                f"fitted sides {list(self.sizes)} (beyond half a step of {lo:g}..{hi:g} px, where it would "
                "only repeat its end values); fit the prior on this grid (SizePrior.fit(..., sizes=...)) "
                "or detect without it (size_prior=None; on the command line, --size-prior 0)"
            )

    def to_dict(self) -> dict:
        out = {"sizes": list(self.sizes), "log_ratio": self.log_ratio.tolist(), "weight": self.weight}
        if self.counts is not None:
            out["counts"] = self.counts.tolist()
        return out

    @classmethod
    def from_dict(cls, d: dict) -> "SizePrior":
        try:
            counts = d.get("counts")  # absent in priors saved before the counts were kept
            return cls(tuple(int(s) for s in d["sizes"]), torch.tensor(d["log_ratio"], dtype=torch.float64), float(d.get("weight", 1.0)),
                       None if counts is None else torch.tensor(counts, dtype=torch.float64))
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise ConfigError(f"not a size prior: {e}") from e

    def with_weight(self, weight: float) -> "SizePrior":
        return SizePrior(self.sizes, self.log_ratio, float(weight), self.counts)


def check_size_prior(size_prior, sizes: Sequence[float]) -> None:
    """A detector's check of its ``size_prior`` against its grid's ``sizes``
    (:meth:`SizePrior.check_sizes`); None, or a prior of another kind, is not checked."""
    if size_prior is not None and hasattr(size_prior, "check_sizes"):
        size_prior.check_sizes(sizes)


def check_learned_sizes(learned_sizes, size_prior) -> None:
    """A detector's check of ``learned_sizes``: a bool, and when True a size prior that keeps its
    grasp counts (:meth:`SizePrior.seen`).

    Raises:
        ConfigError: not a bool; True without a size prior, or with one without counts.
    """
    if not isinstance(learned_sizes, bool):
        raise ConfigError(f"learned_sizes must be True or False, got {learned_sizes!r}")
    if not learned_sizes:
        return
    if size_prior is None or not hasattr(size_prior, "seen"):
        raise ConfigError("learned_sizes=True scores only the (w, h) pairs the training grasps have, which the size prior "
                          "knows: pass size_prior=SizePrior.fit(...) (on the command line, a --size-prior weight > 0 "
                          "with a model trained by dlsr-grasp train)")
    if getattr(size_prior, "counts", None) is None:
        raise ConfigError("learned_sizes=True needs a size prior with grasp counts; this one was saved before they were "
                          "kept: fit it again (SizePrior.fit, or train the model again)")


def keep_learned_sizes(rects: torch.Tensor, size_prior) -> tuple[torch.Tensor, int]:
    """The candidates ``(M, 5)`` whose ``(w, h)`` bin has a training grasp
    (:meth:`SizePrior.seen`), in their order, and how many were left out.

    Raises:
        ConfigError: none is left (no training grasp has a size of this grid).
    """
    keep = size_prior.seen(rects)
    n_kept = int(keep.sum())
    if n_kept == 0 and rects.shape[0] > 0:
        sides = sorted({float(v) for v in rects[:, 3:].flatten().tolist()})
        raise ConfigError(f"learned_sizes left no candidate: no training grasp lies in a (w, h) bin of this grid's sides "
                          f"{[f'{v:g}' for v in sides]} px; detect with the whole grid (learned_sizes=False)")
    return rects[keep], int(keep.numel()) - n_kept


def _nearest(grid: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """Index of the nearest grid value (ties to the smaller)."""
    return (values[:, None] - grid[None, :]).abs().argmin(dim=1)
