"""Numbers published by Trottier, Giguère, Chaib-draa, *Sparse Dictionary Learning for Identifying
Grasp Locations* (WACV 2017), set beside ours in notebooks and figures.

Only the numbers this project knows with certainty are written here: the best cell of Table 1
and the detection accuracies of Table 2. The paper's other Table 1 cells are left out rather than
guessed; a comparison shows "–" for them.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["PublishedResult", "PAPER_TABLE1_BEST", "PAPER_DETECTION", "PAPER_RESULTS", "paper_result"]


@dataclass(frozen=True)
class PublishedResult:
    """One accuracy of the paper.

    Attributes:
        task: ``"recognition"`` (Table 1) or ``"detection"`` (Table 2).
        split: ``"image"`` or ``"object"`` (the cross-validation's unit).
        accuracy: a fraction in [0, 1].
        learner, coder: the combination, as in ``configs/recognition/<learner>_<coder>.yaml``;
            None where the paper gives the number for its chosen pipeline as a whole.
        note: where the number comes from.
    """

    task: str
    split: str
    accuracy: float
    learner: str | None = None
    coder: str | None = None
    note: str = ""

    @property
    def combination(self) -> str | None:
        return None if self.learner is None else f"{self.learner}_{self.coder}"


#: Table 1's best cell: NKM-LARS, d = 300, image-wise CV on the 885 Cornell images
PAPER_TABLE1_BEST = PublishedResult("recognition", "image", 0.9686, "nkm", "lars", "Table 1, best cell (d = 300, 885 images)")

#: Table 2: top-1 detection accuracy under the rectangle metric
PAPER_DETECTION = {
    "image": PublishedResult("detection", "image", 0.8940, note="Table 2, image-wise"),
    "object": PublishedResult("detection", "object", 0.8879, note="Table 2, object-wise"),
}

PAPER_RESULTS = (PAPER_TABLE1_BEST, PAPER_DETECTION["image"], PAPER_DETECTION["object"])


def paper_result(task: str, split: str, combination: str | None = None) -> PublishedResult | None:
    """The paper's number for ``(task, split[, combination])``, or None where it is not encoded."""
    for r in PAPER_RESULTS:
        if r.task == task and r.split == split and (combination is None or r.combination == combination):
            return r
    return None
