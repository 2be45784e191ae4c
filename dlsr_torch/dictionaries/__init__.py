"""Dictionary learners: ``(N, P)`` whitened patches -> ``components_`` ``(K, P)`` unit-norm atoms.

The six dictionaries of Trottier et al. (WACV 2017): ODL-0 / ODL-1 (Mairal et al. 2010),
gain-shape VQ, normalized k-means (Coates, Lee, Ng 2011), random patches and random uniform.
:func:`make_learner` builds one by name.
"""

from __future__ import annotations

from dlsr_torch.dictionaries.base import DictionaryLearner, normalize_rows
from dlsr_torch.dictionaries.gsvq import GainShapeVQ, gsvq_assign, gsvq_plusplus
from dlsr_torch.dictionaries.kmeans import NormalizedKMeans, kmeans_assign, kmeans_plusplus
from dlsr_torch.dictionaries.odl import ODL0, ODL1, OnlineDictionaryLearning, odl_beta, odl_dictionary_update, odl_step
from dlsr_torch.dictionaries.random import RandomPatches, RandomUniform
from dlsr_torch.errors import ConfigError

__all__ = [
    "DictionaryLearner",
    "OnlineDictionaryLearning",
    "ODL0",
    "ODL1",
    "GainShapeVQ",
    "NormalizedKMeans",
    "RandomPatches",
    "RandomUniform",
    "LEARNERS",
    "make_learner",
    "normalize_rows",
    "gsvq_assign",
    "gsvq_plusplus",
    "kmeans_assign",
    "kmeans_plusplus",
    "odl_beta",
    "odl_dictionary_update",
    "odl_step",
]

LEARNERS: dict[str, type[DictionaryLearner]] = {
    "odl0": ODL0,
    "odl1": ODL1,
    "gsvq": GainShapeVQ,
    "nkm": NormalizedKMeans,
    "rp": RandomPatches,
    "r": RandomUniform,
}


def make_learner(name: str, **kwargs) -> DictionaryLearner:
    """Build a learner by its name in the paper's tables: odl0, odl1, gsvq, nkm, rp, r.

    Raises:
        ConfigError: unknown name (the message lists the valid ones).
    """
    key = name.lower() if isinstance(name, str) else name
    if key not in LEARNERS:
        raise ConfigError(f"unknown dictionary learner {name!r}; valid names: {', '.join(LEARNERS)}")
    return LEARNERS[key](**kwargs)
