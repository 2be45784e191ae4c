"""Proposal models: the first stage of a two-stage fast detector for the iterative coders.

LARS, masked LARS and masked OMP codes come from solvers whose steps depend on the data, so the
fast detector has no matmul path for them and would run the solver at every map position (2-4 M
per Cornell image; for LARS about 25 min per image on 2 cores at the coding benchmark's rate, an
estimate, not run). A cascade (Viola and Jones, CVPR 2001; Felzenszwalb, Girshick and
McAllester, "Cascade object detection with deformable part models", CVPR 2010) ranks every
candidate with a cheap model and gives only the best ones to the expensive one:

1. the proposal model (:func:`fit_proposal_model`) is a copy of the trained model, same
   standardization, whitening and dictionary, with a coder that has a matmul path and its own
   SVM, fitted on the same training crops: soft thresholding at the model's λ for LARS and
   masked LARS, OMP with its γ for masked OMP;
2. ``FastDetector(model, proposals=proposal_model, rescore_top=N)`` scores the whole grid with
   the proposal model and re-scores its best ``N`` candidates with ``model``'s own pipeline.

The returned top-1 is ``model``'s best among the proposals' best ``N``: an approximation, since
a candidate the proposal model ranks lower is never scored by ``model``.

Hard-negative mining can run the same cascade
(:func:`dlsr_torch.detection.mining.hard_negative_crops` with ``proposals`` and ``rescore_top``;
``detection_cross_validation(mine_top=R)``): the proposal model ranks a training image's random
candidates and ``model`` scores its best ``R``, so the negatives kept are ``model``'s best of
those, at ``R / 300`` of the solver runs.

Its own head matters. With an NKM-LARS model of image-wise fold 0 (Table 1 config, 64 training
images) on three held-out Cornell images, the soft-threshold coder under the LARS model's SVM
weights ranks poorly: 1, 5 and 3 of 300 random other candidates score above the best of its
top 300 under the LARS model (Spearman 0.31-0.47). With its own SVM (this module) 0, 0 and 1
of the 300 do, and the best of its top 300 scores 5.78, 7.76 and 2.18 against 4.58, 4.35 and
2.18 (2026-12-17, scratch script, 1 thread). Its scores are still only loosely rank-correlated
with the model's (Spearman 0.22-0.33 over random candidates): the cascade finds candidates the
model scores highly, not the model's own ranking.
"""

from __future__ import annotations

import copy
from typing import Any

import torch

from dlsr_torch.coding.natural import Coder
from dlsr_torch.errors import ConfigError, NotFittedError

__all__ = ["PROPOSAL_CODERS", "fit_proposal_model", "proposal_coder"]

#: the proposal coder of each coder without a matmul path, from the model's coder
PROPOSAL_CODERS = {
    "lars": lambda c: Coder("st", tau=c.alpha),
    "mlars": lambda c: Coder("st", tau=c.alpha),
    "momp": lambda c: Coder("omp", n_nonzero_coefs=c.n_nonzero_coefs),
}


def proposal_coder(coder: Coder) -> Coder:
    """The proposal model's coder for ``coder`` (:data:`PROPOSAL_CODERS`).

    Raises:
        ConfigError: ``coder`` has a matmul path already (ST, KMT, OMP): the fast detector runs
            it as it is.
    """
    if coder.name not in PROPOSAL_CODERS:
        raise ConfigError(f"coder {coder.name!r} has a matmul path: the fast detector scores it directly, "
                          f"no proposal model is needed (proposals are for {', '.join(PROPOSAL_CODERS)})")
    return PROPOSAL_CODERS[coder.name](coder)


def fit_proposal_model(model: Any, crops: torch.Tensor, crop_mask: torch.Tensor, labels: torch.Tensor,
                       coder: Coder | None = None) -> Any:
    """A proposal model for ``model``: its copy with ``coder`` and an SVM refitted on ``crops``.

    Args:
        model: a fitted :class:`~dlsr_torch.pipeline.GraspRecognizer`, usually with a LARS,
            masked LARS or masked OMP coder.
        crops, crop_mask, labels: the training crops ``(N, C, S, S)``, their masks and labels
            ``(N,)``, those ``model`` was trained on (:func:`dlsr_torch.pipeline.labelled_crops`).
        coder: the proposal coder; None: :func:`proposal_coder` of ``model``'s. It must have a
            matmul path (ST, KMT or OMP).

    Returns:
        A new fitted GraspRecognizer sharing ``model``'s standardization, whitening and
        dictionary (copies), with ``coder`` and its own SVM (``model``'s C). ``model`` is not
        changed.

    Raises:
        NotFittedError: ``model`` is not fitted.
        ConfigError: ``coder`` (or the default) has no matmul path.
    """
    from dlsr_torch.detection.scorer import EXPORTABLE_CODERS

    if not getattr(model, "is_fitted", False):
        raise NotFittedError("fit_proposal_model needs a fitted GraspRecognizer")
    coder = proposal_coder(model.features.coder) if coder is None else coder
    if coder.name not in EXPORTABLE_CODERS:
        raise ConfigError(f"a proposal coder needs a matmul path ({', '.join(EXPORTABLE_CODERS)}), got {coder.name!r}")
    proposals = copy.deepcopy(model)
    config = model.config.replace(coder=coder.name, alpha=coder.alpha, n_nonzero_coefs=coder.n_nonzero_coefs, tau=coder.tau)
    proposals.config = proposals.features.config = config
    proposals.features.coder = Coder.from_spec(config.coder_spec())
    return proposals.fit_head(proposals.features(crops, crop_mask), labels)
