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
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence

import torch

from dlsr_torch.errors import ConfigError, check_shape

__all__ = ["SizePrior", "check_size_prior"]


@dataclass
class SizePrior:
    """``weight * log(p(w, h | grasp) / u(w, h))`` on the grid's side lengths.

    Attributes:
        sizes: the side lengths (pixels) of the candidate grid, increasing.
        log_ratio: ``(n, n)`` float64, ``[i, j]`` for ``w ~ sizes[i]``, ``h ~ sizes[j]``.
        weight: multiplies the log ratio (0: no prior).
    """

    sizes: tuple[int, ...]
    log_ratio: torch.Tensor
    weight: float = 1.0

    def __post_init__(self) -> None:
        n = len(self.sizes)
        if n == 0:
            raise ConfigError("a size prior needs at least one side length")
        check_shape(self.log_ratio, "log_ratio", (n, n))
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
            sizes: the grid's side lengths; each grasp's ``w`` and ``h`` go to the nearest one.
            smoothing: added to every ``(w, h)`` count (Laplace), so no size is ruled out.
            weight: see the class.

        Raises:
            ConfigError: no grasp at all, bad ``smoothing``.
        """
        from dlsr_torch.geometry import corners_to_centre

        if not smoothing > 0:
            raise ConfigError(f"smoothing must be > 0, got {smoothing!r}")
        grid = torch.tensor(sorted(int(s) for s in sizes), dtype=torch.float64)
        n = grid.shape[0]
        counts = torch.full((n, n), float(smoothing), dtype=torch.float64)
        total = 0
        for corners in positives:
            if corners.shape[0] == 0:
                continue
            c = corners_to_centre(corners.double())
            wi, hi = _nearest(grid, c[:, 3]), _nearest(grid, c[:, 4])
            counts.index_put_((wi, hi), torch.ones_like(wi, dtype=torch.float64), accumulate=True)
            total += int(c.shape[0])
        if total == 0:
            raise ConfigError("a size prior needs at least one labelled grasp")
        log_ratio = (counts / counts.sum()).log() - math.log(1.0 / (n * n))
        return cls(tuple(int(s) for s in grid.tolist()), log_ratio, float(weight))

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
        grid = torch.tensor(self.sizes, dtype=torch.float64, device=rects.device)
        r = rects.double()
        table = self.log_ratio.to(rects.device)
        return self.weight * table[_nearest(grid, r[:, 3]), _nearest(grid, r[:, 4])]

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
        return {"sizes": list(self.sizes), "log_ratio": self.log_ratio.tolist(), "weight": self.weight}

    @classmethod
    def from_dict(cls, d: dict) -> "SizePrior":
        try:
            return cls(tuple(int(s) for s in d["sizes"]), torch.tensor(d["log_ratio"], dtype=torch.float64), float(d.get("weight", 1.0)))
        except (KeyError, TypeError, ValueError) as e:
            raise ConfigError(f"not a size prior: {e}") from e

    def with_weight(self, weight: float) -> "SizePrior":
        return SizePrior(self.sizes, self.log_ratio, float(weight))


def check_size_prior(size_prior, sizes: Sequence[float]) -> None:
    """A detector's check of its ``size_prior`` against its grid's ``sizes``
    (:meth:`SizePrior.check_sizes`); None, or a prior of another kind, is not checked."""
    if size_prior is not None and hasattr(size_prior, "check_sizes"):
        size_prior.check_sizes(sizes)


def _nearest(grid: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """Index of the nearest grid value (ties to the smaller)."""
    return (values[:, None] - grid[None, :]).abs().argmin(dim=1)
