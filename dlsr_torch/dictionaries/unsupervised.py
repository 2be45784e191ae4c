r"""The unsupervised stages of a DLSR feature layer, fitted in one pass order on patch chunks.

Trottier, Giguère, Chaib-draa (WACV 2017), after Coates, Lee, Ng (AISTATS 2011): patches are
standardized per channel, a ZCA whitening is fitted on the standardized patches, and the
dictionary is learned on the whitened ones. Used by the recognition pipeline's
:class:`~dlsr_torch.pipeline.DLSRFeatures` (crops of RGB-D rectangles) and by every layer of
:class:`~dlsr_torch.stacking.StackedDLSR` (the pooled code maps of the layer below), so both fit
exactly the same way.

Symbols: M maps (crops) per chunk, L patches per map, P patch length, K atoms.
"""

from __future__ import annotations

from typing import Callable, Iterable

import torch

__all__ = ["fit_whitened_dictionary", "learner_options"]


def learner_options(learner: str, learner_kwargs: dict, *, alpha: float, n_nonzero_coefs: int) -> dict:
    """The learner's keyword arguments: ``learner_kwargs``, with ODL-0 given the config's gamma
    and ODL-1 its lambda unless ``learner_kwargs`` sets them (then the learner learns with its
    own value and the coder codes with the config's; with the natural coder ``"n"`` the config
    checks refuse that, since the natural coder shares the learner's value)."""
    kwargs = dict(learner_kwargs)
    if learner == "odl0":
        kwargs.setdefault("n_nonzero_coefs", n_nonzero_coefs)
    if learner == "odl1":
        kwargs.setdefault("alpha", alpha)
    return kwargs


def fit_whitened_dictionary(
    patch_chunks: Callable[[], Iterable[tuple[torch.Tensor, torch.Tensor]]],
    standardizer,
    whitening,
    config,
    *,
    generator: torch.Generator,
) -> torch.Tensor:
    """Fit ``standardizer`` and ``whitening`` in place and return the learned dictionary.

    1. The per-channel standardization statistics use every valid entry of every patch.
    2. ZCA and the dictionary see only *fully valid* standardized patches (no padding, no
       missing depth): a uniform random subset of at most ``max_train_patches`` of them.

    Args:
        patch_chunks: called twice; each call yields ``(x, mask)`` chunks of patches
            ``(M, L, P)`` with bool entry masks ``(M, L, P)`` (:func:`dlsr_torch.patches.extract_patches`).
        standardizer: a :class:`~dlsr_torch.patches.ChannelStandardizer` (reset and fitted here).
        whitening: a :class:`~dlsr_torch.patches.ZCAWhitening` (fitted here).
        config: the learner's settings, read by name: ``learner``, ``learner_kwargs``,
            ``n_components`` (K), ``alpha`` / ``n_nonzero_coefs`` (ODL's lambda / gamma, see
            :func:`learner_options`) and ``max_train_patches`` (cap of the subset given to ZCA
            and the learner); a :class:`~dlsr_torch.pipeline.PipelineConfig` or a
            :class:`~dlsr_torch.stacking.LayerConfig`.
        generator: the source of the subset draw and of the learner's seed (in that order).

    Returns:
        the dictionary ``(K, P)`` float32 with unit-norm rows.

    Raises:
        ConfigError: fewer fully valid patches than ``n_components`` (a ``ValueError``, so the
            CLI prints it as one line).
    """
    standardizer.reset()
    for x, m in patch_chunks():
        standardizer.partial_fit(x.reshape(-1, x.shape[-1]), m.reshape(-1, m.shape[-1]))
    standardizer.finalize()
    keep: list[torch.Tensor] = []
    for x, m in patch_chunks():
        z = standardizer.transform(x, m).reshape(-1, x.shape[-1])
        keep.append(z[m.reshape(-1, m.shape[-1]).all(dim=1)])
    n_valid = sum(int(k.shape[0]) for k in keep)
    if n_valid < config.n_components:
        from dlsr_torch.errors import ConfigError

        raise ConfigError(
            f"only {n_valid} fully valid training patches (a patch with any masked pixel, padding or missing depth, is left "
            f"out) for a dictionary of {config.n_components} atoms; give more rectangles, a smaller n_components or "
            "patch_size, or depth with fewer holes (for Cornell point clouds: --depth-source tiff, the inpainted depth)"
        )
    pool = torch.cat(keep)
    if pool.shape[0] > config.max_train_patches:
        pool = pool[torch.randperm(pool.shape[0], generator=generator)[: config.max_train_patches]]
    whitening.fit(pool)
    from dlsr_torch.dictionaries import make_learner

    kwargs = learner_options(config.learner, config.learner_kwargs, alpha=config.alpha, n_nonzero_coefs=config.n_nonzero_coefs)
    seed = int(torch.randint(0, 2**31 - 1, (1,), generator=generator))
    learner = make_learner(config.learner, n_components=config.n_components, seed=seed, **kwargs)
    learner.fit(whitening.transform(pool))
    return learner.components_.detach().to(torch.float32).clone()
