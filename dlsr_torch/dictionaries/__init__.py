"""Dictionary learners: ``(N, P)`` whitened patches -> ``components_`` ``(K, P)`` unit-norm atoms.

The six dictionaries of Trottier et al. (WACV 2017): ODL-0 / ODL-1 (Mairal et al. 2010),
gain-shape VQ, normalized k-means (Coates, Lee, Ng 2011), random patches and random uniform.
:func:`make_learner` builds one by name.
"""

from __future__ import annotations

from typing import Any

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
    "check_learner_kwargs",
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


#: learner arguments that the pipeline sets itself (a config's ``n_components`` and ``seed``)
_SET_BY_PIPELINE = ("n_components", "seed")


def check_learner_kwargs(name: str, kwargs: Any) -> None:
    """Raise a ConfigError naming the keys of a config's ``learner_kwargs`` that the learner
    ``name`` does not take (a typo such as ``max_itr``) or that the config sets itself, before
    any data is read; the learner checks their values when it is built."""
    import inspect

    if not isinstance(kwargs, dict):
        raise ConfigError(f"learner_kwargs must be a mapping, got {type(kwargs).__name__}")
    cls = LEARNERS[name]
    named: set[str] = set()
    for klass in cls.__mro__:  # a learner's **kwargs go on to its base class's __init__ (ODL-0, ODL-1)
        if "__init__" not in vars(klass):
            continue
        params = inspect.signature(klass.__init__).parameters.values()
        named |= {p.name for p in params if p.name != "self" and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
        if not any(p.kind == p.VAR_KEYWORD for p in params):
            break
    taken = sorted(named)
    own = sorted(k for k in kwargs if k in _SET_BY_PIPELINE)
    if own:
        raise ConfigError(f"learner_kwargs must not set {own}: they are the config's own options (n_components, seed)")
    unknown = sorted(k for k in kwargs if k not in taken)
    if unknown:
        allowed = [k for k in taken if k not in _SET_BY_PIPELINE]
        raise ConfigError(f"learner_kwargs {unknown} are not options of the {name} learner ({cls.__name__}: {', '.join(allowed)})")
