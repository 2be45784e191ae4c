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


#: the learner option that its natural coder shares (ODL-0's gamma, ODL-1's lambda)
_NATURAL_CODER_OPTION = {"odl0": "n_nonzero_coefs", "odl1": "alpha"}


def check_learner_kwargs(name: str, kwargs: Any, coder: str | None = None) -> None:
    """Raise a ConfigError naming the keys of a config's ``learner_kwargs`` that the learner
    ``name`` does not take (a typo such as ``max_itr``, or an option the learner fixes itself,
    such as ODL-0's ``sparsity``) or that the config sets itself, before any data is read; the
    learner checks their values when it is built.

    With ``coder="n"`` the learner's natural coder codes with the learner's own gamma / lambda,
    which are then the config's ``n_nonzero_coefs`` / ``alpha``: ``learner_kwargs`` must not set
    them apart (another coder may learn and code with different values)."""
    import inspect

    if not isinstance(kwargs, dict):
        raise ConfigError(f"learner_kwargs must be a mapping, got {type(kwargs).__name__}")
    key = name.lower() if isinstance(name, str) else name
    if key not in LEARNERS:
        raise ConfigError(f"unknown dictionary learner {name!r}; valid names: {', '.join(LEARNERS)}")
    cls = LEARNERS[key]
    named: set[str] = set()
    fixed: set[str] = set()  # passed by a subclass to its base class itself (ODL-0 / ODL-1's sparsity)
    for klass in cls.__mro__:  # a learner's **kwargs go on to its base class's __init__ (ODL-0, ODL-1)
        if "__init__" not in vars(klass):
            continue
        params = inspect.signature(klass.__init__).parameters.values()
        names = {p.name for p in params if p.name != "self" and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
        named |= names - fixed
        if not any(p.kind == p.VAR_KEYWORD for p in params):
            break
        fixed |= set(getattr(klass, "_fixed_base_options", ()))
    taken = sorted(named - fixed)
    own = sorted(k for k in kwargs if k in _SET_BY_PIPELINE)
    if own:
        raise ConfigError(f"learner_kwargs must not set {own}: they are the config's own options (n_components, seed)")
    shared = _NATURAL_CODER_OPTION.get(key)
    if coder is not None and str(coder).lower() == "n" and shared in kwargs:
        raise ConfigError(
            f"learner_kwargs must not set {shared!r} with coder 'n': the natural coder of {key} codes with the learner's "
            f"own {shared}, so set the config's {shared} (it is given to both)"
        )
    unknown = sorted(k for k in kwargs if k not in taken)
    if unknown:
        allowed = [k for k in taken if k not in _SET_BY_PIPELINE]
        raise ConfigError(f"learner_kwargs {unknown} are not options of the {name} learner ({cls.__name__}: {', '.join(allowed)})")
