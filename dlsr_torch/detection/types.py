"""What a grasp detector returns."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

__all__ = ["Detections"]


@dataclass
class Detections:
    """The best-scoring candidate rectangles of one image, best first.

    Attributes:
        rects: ``(k, 5)`` float64, centre form ``(x, y, theta, w, h)`` (see
            :mod:`dlsr_torch.geometry.formats`), ``theta`` wrapped to ``[-pi/2, pi/2)``.
        corners: ``(k, 4, 2)`` float64, the same rectangles as corners.
        scores: ``(k,)`` float64 SVM decision values (higher = better grasp).
        n_candidates: how many candidates were scored.
        seconds: wall time of the detection.
        info: detector-specific details (search region, GFLOP, ...).
    """

    rects: torch.Tensor
    corners: torch.Tensor
    scores: torch.Tensor
    n_candidates: int
    seconds: float = 0.0
    info: dict = field(default_factory=dict)

    @property
    def top1(self) -> torch.Tensor:
        """``(4, 2)`` corners of the best rectangle."""
        return self.corners[0]

    def to(self, device: str | torch.device) -> "Detections":
        """The same detections with ``rects``, ``corners`` and ``scores`` on ``device`` (``info`` as it is)."""
        return Detections(self.rects.to(device), self.corners.to(device), self.scores.to(device), self.n_candidates, self.seconds,
                          self.info)

    def to_dict(self) -> dict:
        return {
            "rects": self.rects.tolist(),
            "corners": self.corners.tolist(),
            "scores": self.scores.tolist(),
            "n_candidates": self.n_candidates,
            "seconds": self.seconds,
            "info": self.info,
        }
