r"""One interface over the six coders of Table 1 of Trottier et al. (WACV 2017), and each
learner's *natural* coder.

A :class:`Coder` maps whitened patches ``x (N, P)``, a dictionary ``(K, P)`` and an optional
validity mask ``(N, P)`` to codes ``(N, K)``. Only the masked coders (mOMP, mLARS) read the
mask; the others see masked entries as the zeros the standardizer puts there.

Coder names (Table 1 columns): ``"lars"`` (LARS-lasso, lambda = ``alpha``), ``"mlars"`` (masked
LARS), ``"omp"`` (OMP, gamma = ``n_nonzero_coefs``), ``"momp"`` (masked OMP), ``"st"`` (soft
thresholding, ``tau``), ``"n"`` (the learner's natural coder), plus ``"kmt"`` (k-means
triangle, Coates, Lee, Ng 2011), which is NKM's natural coder.

Natural coders (the coder each learner's objective implies):

=========  ====================================================
ODL-0      OMP with the learner's gamma
ODL-1      LARS with the learner's lambda
GSVQ       OMP with gamma = 1 (one atom per sample)
R, RP      ST with tau = 0 (plain correlations)
NKM        k-means triangle
=========  ====================================================
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from dlsr_torch.errors import ConfigError

__all__ = ["CODER_NAMES", "LEARNER_NAMES", "Coder", "make_coder", "natural_coder_spec", "resolve_coder", "check_learner_coder"]

CODER_NAMES = ("lars", "mlars", "omp", "momp", "st", "kmt", "n")
LEARNER_NAMES = ("odl0", "odl1", "gsvq", "nkm", "rp", "r")
MASKED = ("mlars", "momp")


@dataclass(frozen=True)
class CoderSpec:
    """A coder name with the one hyper-parameter it reads."""

    name: str
    alpha: float = 0.1
    n_nonzero_coefs: int = 5
    tau: float = 0.0


def check_learner_coder(learner: str, coder: str) -> tuple[str, str]:
    """Lower-cased ``(learner, coder)`` names of Table 1, or a ConfigError naming the valid ones."""
    learner, coder = str(learner).lower(), str(coder).lower()
    if learner not in LEARNER_NAMES:
        raise ConfigError(f"learner: unknown learner {learner!r}; expected one of {', '.join(LEARNER_NAMES)}")
    if coder not in CODER_NAMES:
        raise ConfigError(f"coder: unknown coder {coder!r}; expected one of {', '.join(CODER_NAMES)}")
    return learner, coder


def natural_coder_spec(learner: str, *, alpha: float = 0.1, n_nonzero_coefs: int = 5) -> CoderSpec:
    """The natural coder of ``learner`` (see the module docstring); ``alpha`` and
    ``n_nonzero_coefs`` are the learner's own lambda and gamma."""
    learner = learner.lower()
    table = {
        "odl0": CoderSpec("omp", n_nonzero_coefs=n_nonzero_coefs),
        "odl1": CoderSpec("lars", alpha=alpha),
        "gsvq": CoderSpec("omp", n_nonzero_coefs=1),
        "r": CoderSpec("st", tau=0.0),
        "rp": CoderSpec("st", tau=0.0),
        "nkm": CoderSpec("kmt"),
    }
    if learner not in table:
        raise ConfigError(f"unknown learner {learner!r}; expected one of {', '.join(LEARNER_NAMES)}")
    return table[learner]


def resolve_coder(
    coder: str, learner: str, *, alpha: float = 0.1, n_nonzero_coefs: int = 5, tau: float = 0.0
) -> CoderSpec:
    """Turn a Table-1 coder name (``"n"`` included) into a concrete :class:`CoderSpec`."""
    coder = coder.lower()
    if coder not in CODER_NAMES:
        raise ConfigError(f"unknown coder {coder!r}; expected one of {', '.join(CODER_NAMES)} ('n' = the learner's natural coder)")
    if coder == "n":
        return natural_coder_spec(learner, alpha=alpha, n_nonzero_coefs=n_nonzero_coefs)
    return CoderSpec(coder, alpha=alpha, n_nonzero_coefs=n_nonzero_coefs, tau=tau)


class Coder(nn.Module):
    """A coder of Table 1 as a Module: ``forward(x (N, P), dictionary (K, P), mask (N, P) | None)
    -> codes (N, K)``."""

    def __init__(self, name: str, alpha: float = 0.1, n_nonzero_coefs: int = 5, tau: float = 0.0):
        super().__init__()
        name = name.lower()
        if name not in CODER_NAMES or name == "n":
            raise ConfigError(f"unknown coder {name!r}; expected one of {', '.join(c for c in CODER_NAMES if c != 'n')} (resolve 'n' with resolve_coder)")
        if name in ("lars", "mlars") and not alpha > 0:
            raise ConfigError(f"alpha (lambda) must be > 0 for {name}, got {alpha}")
        if name in ("omp", "momp") and (int(n_nonzero_coefs) != n_nonzero_coefs or n_nonzero_coefs < 1):
            raise ConfigError(f"n_nonzero_coefs (gamma) must be a positive integer for {name}, got {n_nonzero_coefs}")
        if name == "st" and tau < 0:
            raise ConfigError(f"tau must be >= 0 for st, got {tau}")
        self.name, self.alpha, self.n_nonzero_coefs, self.tau = name, float(alpha), int(n_nonzero_coefs), float(tau)

    @classmethod
    def from_spec(cls, spec: CoderSpec) -> "Coder":
        return cls(spec.name, alpha=spec.alpha, n_nonzero_coefs=spec.n_nonzero_coefs, tau=spec.tau)

    @property
    def uses_mask(self) -> bool:
        return self.name in MASKED

    @property
    def nonnegative(self) -> bool:
        """True when every code is ``>= 0`` by construction (k-means triangle's ``max(0, .)``),
        so the negative half of the polarity split is 0."""
        return self.name == "kmt"

    def forward(self, x: torch.Tensor, dictionary: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        from dlsr_torch import coding as C

        if self.name == "omp":
            return C.omp(x, dictionary, self.n_nonzero_coefs)
        if self.name == "lars":
            return C.lasso_lars(x, dictionary, self.alpha)
        if self.name == "st":
            return C.soft_threshold(x, dictionary, self.tau)
        if self.name == "kmt":
            return C.kmeans_triangle(x, dictionary)
        if mask is None:
            mask = torch.ones_like(x, dtype=torch.bool)
        if self.name == "momp":
            return C.masked_omp(x, dictionary, self.n_nonzero_coefs, mask)
        return C.masked_lasso_lars(x, dictionary, self.alpha, mask)

    def forward_alphas(self, x: torch.Tensor, dictionary: torch.Tensor, mask: torch.Tensor | None, alphas) -> torch.Tensor:
        """Codes ``(A, N, K)`` of a LARS or masked-LARS coder at each lambda of ``alphas``, from
        one homotopy path per sample (:func:`~dlsr_torch.coding.lasso_lars_path`); the coder's
        own ``alpha`` is not used."""
        from dlsr_torch import coding as C

        if self.name == "lars":
            return C.lasso_lars_path(x, dictionary, alphas)
        if self.name == "mlars":
            if mask is None:
                mask = torch.ones_like(x, dtype=torch.bool)
            return C.masked_lasso_lars_path(x, dictionary, alphas, mask)
        raise ConfigError(f"forward_alphas needs a LARS coder (lars or mlars), not {self.name!r}")

    def extra_repr(self) -> str:
        if self.name in ("lars", "mlars"):
            return f"{self.name}, alpha={self.alpha}"
        if self.name in ("omp", "momp"):
            return f"{self.name}, n_nonzero_coefs={self.n_nonzero_coefs}"
        if self.name == "st":
            return f"st, tau={self.tau}"
        return self.name


def make_coder(coder: str, learner: str = "nkm", **hparams) -> Coder:
    """``resolve_coder`` then build the Module."""
    return Coder.from_spec(resolve_coder(coder, learner, **hparams))
