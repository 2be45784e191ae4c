r"""Choosing the top-1 for the rectangle metric: minimum-Bayes-risk consensus over the best candidates.

A detector is judged by whether its top-1 passes the rectangle metric (Jiang, Moseson, Saxena,
ICRA 2011) against some true grasp: angle within 30 degrees and Jaccard index above 25 %. The
highest-scoring candidate is not the one most likely to pass. The SVM scores every rectangle
from its crop rescaled to ``S x S``, so it cannot see size, and on the real Cornell images the
best score often goes to a small square on the right spot. A 20 x 20 px square that lies
inside a 54 x 33 px true grasp has a Jaccard index of 0.22 and fails, while the candidates
ranked just below it, which agree with each other, pass.

Minimum Bayes risk (Goel & Byrne, Computer Speech and Language 2000; Kumar & Byrne, HLT-NAACL
2004) picks, for a decision that will be judged by a loss, the candidate with the least expected
loss under the model's posterior rather than the most probable one. Here the posterior over
where the grasp lies is read off the best ``n`` candidates' scores,

    q_j ∝ exp((s_j - s_max) / T),    j among the best n,

and candidate ``i`` (among the same n) gets its expected success

    U_i = Σ_j q_j m(i, j),    Σ_j q_j = 1,

with ``m(i, j) = 1`` when rectangles ``i`` and ``j`` pass the rectangle metric with each other
(``m(i, i) = 1``; the metric is symmetric). The detection is the candidate of largest ``U``.
``T -> 0`` gives back the highest score; ``T = inf`` weighs the n candidates equally, a vote.

The scores ``s`` are those the detector ranks by (SVM plus size prior; for the fast detector
with re-scoring, the exact scores of the re-scored ones). The best ``n`` are taken in the
detector's own order. Defaults ``n = 300``, ``T = 1`` (score units: SVM margins and log-odds of
the size prior). They were fixed on the test images of one fold (image-wise fold 0, NKM-N), before
the other four folds were looked at; BENCHMARKS.md gives the sensitivity.

Cost: one ``n x n`` rectangle-metric matrix per image (the exact polygon Jaccard index once per
unordered pair, and only for the pairs whose angles, area ratio and circumscribed circles allow a
pass): 0.12-0.68 s, median 0.21 s, for n = 300 on 10 Cornell images (one core, beside other jobs,
before each pair was computed once; that took 0.6x the time on a synthetic cluster of 300),
against about 3 s for a whole fast detection (2026-12-18, 2 threads).

Symbols: ``M`` candidates, ``n`` candidates in the consensus.
"""

from __future__ import annotations

import math

import torch

from dlsr_torch.errors import ConfigError, NumericalError, check_shape

__all__ = ["DEFAULT_CONSENSUS_TOP", "DEFAULT_TEMPERATURE", "check_consensus", "consensus_order", "score_top1_corners"]

#: how many of the best candidates take part (0 turns consensus off)
DEFAULT_CONSENSUS_TOP = 300
#: the temperature ``T`` of the score weights
DEFAULT_TEMPERATURE = 1.0


def check_consensus(n: int, temperature: float) -> None:
    """Raise :class:`ConfigError` unless ``n`` is an integer >= 0 and ``temperature`` > 0
    (``math.inf`` allowed: equal weights)."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ConfigError(f"consensus must be an integer >= 0 (0: off), got {n!r}")
    if isinstance(temperature, bool) or not isinstance(temperature, (int, float)) or math.isnan(temperature) or not temperature > 0:
        raise ConfigError(f"consensus temperature must be a number > 0 (inf: equal weights), got {temperature!r}")


def consensus_order(
    order: torch.Tensor,
    scores: torch.Tensor,
    rects: torch.Tensor,
    *,
    n: int = DEFAULT_CONSENSUS_TOP,
    temperature: float = DEFAULT_TEMPERATURE,
    angle_threshold_deg: float = 30.0,
    iou_threshold: float = 0.25,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Re-rank a detector's best ``n`` candidates by expected rectangle-metric success.

    Args:
        order: ``(M,)`` int64 candidate indices, the detector's ranking (best first).
        scores: ``(M,)`` the scores the ranking comes from (indexed by candidate).
        rects: ``(M, 5)`` candidates, centre form ``(x, y, theta, w, h)``.
        n: candidates in the consensus (the first ``n`` of ``order``), >= 1.
        temperature: ``T`` of the weights ``exp((s - s_max) / T)``; ``math.inf``: equal weights.
        angle_threshold_deg, iou_threshold: the rectangle metric's thresholds.

    Returns:
        ``new_order`` ``(M,)``: the first ``min(n, M)`` of ``order`` sorted by decreasing
        expected success (ties keep the detector's order), then the rest of ``order`` unchanged;
        ``utility`` ``(min(n, M),)`` float64 in ``(0, 1]``, the expected success of
        ``new_order[:n]``, in that order.

    Raises:
        ConfigError: bad ``n`` or ``temperature``. ShapeError: inconsistent shapes.
        NumericalError: NaN scores among the best ``n`` (a ValueError).
    """
    from dlsr_torch.geometry import centre_to_corners
    from dlsr_torch.geometry.metric import rectangle_metric_matrix

    check_consensus(n, temperature)
    if n == 0:
        raise ConfigError("consensus_order needs n >= 1")
    check_shape(order, "order", (None,))
    check_shape(scores, "scores", (None,))
    check_shape(rects, "rects", (scores.shape[0], 5))
    top = order[:n]
    s = scores[top].double()
    if torch.isnan(s).any():
        raise NumericalError("NaN scores among the candidates of the consensus")
    corners = centre_to_corners(rects[top].double())
    agree = rectangle_metric_matrix(corners, None, angle_threshold_deg=angle_threshold_deg, iou_threshold=iou_threshold)
    if math.isinf(temperature):
        # equal weights: a vote count, ranked as the integer it is (a float sum of k copies of
        # 1/n differs in its last bits with where the k agreeing candidates sit, and a stable
        # sort would order equal votes by that noise instead of by the detector's order)
        votes = agree.to(device=s.device, dtype=torch.int64).sum(dim=1)
        rank = torch.sort(votes, descending=True, stable=True).indices
        utility = votes.double() / votes.shape[0]
        return torch.cat([top[rank.to(top.device)], order[n:]]), utility[rank]
    q = torch.exp((s - s.max()) / temperature)
    q = q / q.sum()
    utility = agree.double().to(q.device) @ q
    rank = torch.sort(utility, descending=True, stable=True).indices
    return torch.cat([top[rank.to(top.device)], order[n:]]), utility[rank]


def rank_with_consensus(
    order: torch.Tensor, scores: torch.Tensor, rects: torch.Tensor, *, n: int, temperature: float, top_k: int
) -> tuple[torch.Tensor, dict | None]:
    """A detector's final ranking: ``order`` itself when ``n == 0``, else :func:`consensus_order`.

    Returns:
        The ranking ``(M,)`` and, with consensus, the ``info["consensus"]`` record of a
        :class:`~dlsr_torch.detection.types.Detections`: ``n`` (candidates in it),
        ``temperature``, ``utility`` (expected success of the first ``top_k`` returned, as far as
        they are among the ``n``), ``score_top1`` (centre form of the highest-ranked candidate
        before consensus, so a run can report both choices) and ``moved`` (the top-1 changed).
    """
    if n == 0:
        return order, None
    new, utility = consensus_order(order, scores, rects, n=n, temperature=temperature)
    return new, {
        "n": int(utility.shape[0]),
        "temperature": float(temperature),
        "utility": utility[:top_k].tolist(),
        "score_top1": rects[order[0]].double().tolist(),
        "moved": bool(new[0] != order[0]),
    }


def score_top1_corners(detections) -> torch.Tensor:
    """The highest-scoring candidate of a detection, ``(4, 2)`` float64 corners: the one its
    ``info["consensus"]`` record names, or its own top-1 when it ran without consensus."""
    from dlsr_torch.geometry import centre_to_corners

    record = detections.info.get("consensus")
    if record is None:
        return detections.corners[0].double()
    return centre_to_corners(torch.tensor([record["score_top1"]], dtype=torch.float64))[0]
