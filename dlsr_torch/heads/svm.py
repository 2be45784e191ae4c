"""Linear L2-SVM (squared hinge loss) fitted by L-BFGS: the classification head of the pipeline.

Trottier, Giguere and Chaib-draa, "Sparse Dictionary Learning for Identifying Grasp Locations",
WACV 2017, classify the pooled sparse codes of each grasp rectangle with a linear L2-SVM trained by
L-BFGS (as Coates & Ng 2011 did for their single-layer features). The primal objective is

    f(w, b) = 1/2 ||w||^2 [+ 1/2 b^2]  +  C * sum_i max(0, 1 - y_i (w . x_i + b))^2,

with labels ``y_i`` in {-1, +1}. It is convex and once continuously differentiable (the squared
hinge has a kink only in its second derivative), which suits a quasi-Newton method. ``b^2`` is
added only with ``penalize_intercept=True``; that is what liblinear (scikit-learn's
``LinearSVC`` with ``intercept_scaling=1``) minimises, because it treats the intercept as the
weight of an extra constant feature.
"""

from __future__ import annotations

import warnings
from typing import Any

import torch
from torch import nn

from dlsr_torch.errors import (
    ConfigError,
    NotFittedError,
    NumericalWarning,
    ShapeError,
    check_float,
    check_same_device,
    check_shape,
)
from dlsr_torch.heads.scaler import FeatureScaler, _check_features, _resize_buffers_like, standardize

__all__ = ["squared_hinge_objective", "fit_l2svm", "LinearSVM", "linear_decision", "signed_labels"]

# L-BFGS memory: 30 curvature pairs cost 60 vectors of length F + 1 (tiny next to x) and take
# noticeably fewer iterations than scipy's default of 10 on the ill-conditioned, nearly separable
# problems of the grasp features (F = 4 * 2K = 2400 pooled features for K = 300).
_HISTORY_SIZE = 30


def squared_hinge_objective(
    w: torch.Tensor,
    b: torch.Tensor,
    x: torch.Tensor,
    y: torch.Tensor,
    C: float,
    penalize_intercept: bool = False,
) -> torch.Tensor:
    """Primal L2-SVM objective ``1/2 ||w||^2 [+ 1/2 b^2] + C sum_i max(0, 1 - y_i (w.x_i + b))^2``.

    Differentiable by autograd (the gradient is continuous). From Trottier et al., WACV 2017
    (L2-SVM head); the ``b^2`` term with ``penalize_intercept=True`` matches liblinear.

    Args:
        w: ``(F,)`` weights.
        b: ``()`` intercept.
        x: ``(N, F)`` features.
        y: ``(N,)`` labels in {-1, +1} (any numeric dtype; values are not checked).
        C: weight of the loss term, > 0.
        penalize_intercept: add ``1/2 b^2`` to the regulariser.

    Returns:
        ``()`` objective in the dtype of ``x``.

    Raises:
        ShapeError: shapes do not agree.
        DTypeError: ``w``, ``b``, ``x`` are not float32/float64 of one dtype.
        ConfigError: ``C <= 0``.
    """
    check_shape(x, "x", ("N", "F"))
    check_shape(w, "w", (x.shape[1],))
    check_shape(b, "b", ())
    check_shape(y, "y", (x.shape[0],))
    check_float(("x", x), ("w", w), ("b", b))
    check_same_device(("x", x), ("w", w), ("b", b), ("y", y))
    _check_C(C)
    return _objective(w, b, x, y.to(x.dtype), float(C), penalize_intercept)


def _objective(w, b, x, y, C: float, penalize_intercept: bool) -> torch.Tensor:
    slack = (1 - y * (x @ w + b)).clamp(min=0)
    reg = 0.5 * w.dot(w)
    if penalize_intercept:
        reg = reg + 0.5 * b * b
    return reg + C * slack.dot(slack)


def _objective_and_grad(theta: torch.Tensor, x: torch.Tensor, y: torch.Tensor, C: float, penalize_intercept: bool):
    """Objective and its gradient at ``theta = [w, b]`` ``(F + 1,)``, in closed form.

    With slack ``s_i = max(0, 1 - y_i m_i)``: ``grad_w = w - 2C x^T (y * s)``,
    ``grad_b = [b] - 2C sum(y * s)``. Two matrix-vector products per evaluation, no autograd graph.
    """
    w, b = theta[:-1], theta[-1]
    slack = (1 - y * (x @ w + b)).clamp(min=0)
    ys = y * slack
    loss = 0.5 * w.dot(w) + C * slack.dot(slack)
    grad = torch.empty_like(theta)
    grad[:-1] = w - (2 * C) * (x.T @ ys)
    grad[-1] = -(2 * C) * ys.sum()
    if penalize_intercept:
        loss = loss + 0.5 * b * b
        grad[-1] += b
    return loss, grad


def signed_labels(y: torch.Tensor, name: str = "y") -> torch.Tensor:
    """Map binary labels to {-1, +1}: {0, 1} and bool map 0/False to -1; {-1, +1} stays.

    Args:
        y: ``(N,)`` labels: bool, or integer/float with values in {0, 1} or in {-1, +1}.
        name: argument name used in error messages.

    Returns:
        ``(N,)`` float64 tensor of -1.0 / +1.0 on the device of ``y``.

    Raises:
        ValueError: other values, NaN, or only one class present.
    """
    if y.dtype == torch.bool:
        values = torch.unique(y).tolist()
        signed = y.to(torch.float64) * 2 - 1
    else:
        if y.is_floating_point() and not bool(torch.isfinite(y).all()):
            raise ValueError(f"{name} holds NaN or inf; labels must be in {{0, 1}}, {{-1, +1}} or bool")
        values = torch.unique(y).tolist()
        if set(values) <= {0, 1}:
            signed = y.to(torch.float64) * 2 - 1
        elif set(values) <= {-1, 1}:
            signed = y.to(torch.float64)
        else:
            shown = values[:6]
            raise ValueError(
                f"{name} must be binary labels in {{0, 1}}, {{-1, +1}} or bool, got values {shown}"
                f"{' ...' if len(values) > 6 else ''}; map a multi-class target to one-vs-rest labels first"
            )
    if len(values) < 2:
        raise ValueError(
            f"{name} holds one class only (all {values[0]!r}); an SVM needs positive and negative "
            "examples (check the grasp-rectangle labels of this split)"
        )
    return signed


def _check_C(C: float) -> None:
    if not isinstance(C, (int, float)) or isinstance(C, bool) or not C > 0 or C == float("inf"):
        raise ConfigError(f"C must be a finite number > 0, got {C!r}; try C=1.0 and tune it on a log grid")


def _check_solver(max_iter: int, tol: float) -> None:
    if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 1:
        raise ConfigError(f"max_iter must be an int >= 1, got {max_iter!r}")
    if not isinstance(tol, (int, float)) or isinstance(tol, bool) or not tol > 0:
        raise ConfigError(f"tol must be a number > 0, got {tol!r}; e.g. tol=1e-6")


def _check_xy(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Boundary checks of training data; returns ``y`` as {-1, +1} float64."""
    _check_features(x, "x")
    if not isinstance(y, torch.Tensor):
        raise TypeError(f"y must be a torch.Tensor, got {type(y).__name__}")
    if y.dim() != 1 or y.shape[0] != x.shape[0]:
        raise ShapeError(f"y must have shape (N,) = ({x.shape[0]},) to match x {tuple(x.shape)}, got {tuple(y.shape)}")
    check_same_device(("x", x), ("y", y))
    return signed_labels(y)


def fit_l2svm(
    x: torch.Tensor,
    y: torch.Tensor,
    C: float = 1.0,
    *,
    max_iter: int = 1000,
    tol: float = 1e-6,
    penalize_intercept: bool = False,
    dtype: torch.dtype | None = torch.float64,
    init: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
    """Minimise the L2-SVM primal objective with L-BFGS (strong-Wolfe line search).

    Minimises ``f(w, b) = 1/2 ||w||^2 [+ 1/2 b^2] + C sum_i max(0, 1 - y_i (w.x_i + b))^2``
    (see :func:`squared_hinge_objective`) from ``w = 0, b = 0`` with ``torch.optim.LBFGS``, as
    Trottier et al., WACV 2017 trained their L2-SVM head. The objective is convex, so the minimum
    found is the global one (unique in ``w``; with ``penalize_intercept=False`` also in ``b``
    unless the data are degenerate).

    Stopping rule: ``||grad f||_inf <= tol * ||grad f(0)||_inf`` (relative, hence independent of
    ``C``, ``N`` and the feature scale), or ``max_iter`` L-BFGS iterations, or no progress at the
    precision of ``dtype``. Stopping without meeting the gradient rule emits a
    :class:`NumericalWarning` with the iteration count and the final gradient norm.

    Args:
        x: ``(N, F)`` float32/float64 features, finite (standardize them first; see
            :class:`FeatureScaler`).
        y: ``(N,)`` labels, bool or values in {0, 1} or {-1, +1}; both classes present, on the
            device of ``x``.
        C: weight of the squared-hinge term, > 0.
        max_iter: most L-BFGS iterations (function evaluations are capped at ``1.25 * max_iter``).
        tol: relative gradient tolerance, > 0.
        penalize_intercept: add ``1/2 b^2`` to the objective (liblinear's convention).
        dtype: dtype the optimisation runs in; float64 by default because the relative gradient
            tolerance is often below float32 resolution. ``None`` runs in the dtype of ``x``.
        init: ``(w (F,), b ())`` to start from instead of zero (a warm start, e.g. the solution
            for the previous C of a grid). The objective is convex, so the minimum is the same;
            the stopping rule stays relative to ``||grad f(0)||_inf``, so a warm-started fit
            meets exactly the tolerance of a cold one.

    Returns:
        ``(w, b, info)``: ``w`` ``(F,)`` and ``b`` ``()`` in the dtype and on the device of ``x``;
        ``info`` a dict with ``objective`` (float), ``grad_norm`` (``||grad f||_inf`` at the
        result), ``grad_tol`` (the absolute tolerance it was held to), ``n_iter``, ``n_evals``,
        ``converged`` (bool) and ``stop_reason`` (``"gradient"``, ``"max_iter"`` or
        ``"no progress"``).

    Raises:
        ShapeError: ``x`` not 2-D or empty; ``y`` not ``(N,)``.
        DTypeError: ``x`` not float32/float64.
        ValueError: NaN/inf in ``x``; labels not binary; one class only.
        ConfigError: ``C <= 0``, ``max_iter < 1`` or ``tol <= 0``.
        DeviceError: ``x`` and ``y`` on different devices.

    Warns:
        NumericalWarning: the gradient tolerance was not reached.
    """
    signed = _check_xy(x, y)
    _check_C(C)
    _check_solver(max_iter, tol)
    if dtype is not None and dtype not in (torch.float32, torch.float64):
        raise ConfigError(f"dtype must be torch.float32, torch.float64 or None, got {dtype}")
    if init is not None:
        _check_init(init, x)
    return _fit_l2svm(x, signed, float(C), max_iter, float(tol), penalize_intercept, dtype or x.dtype, init)


def _check_init(init, x: torch.Tensor) -> None:
    if not (isinstance(init, tuple) and len(init) == 2 and all(isinstance(t, torch.Tensor) for t in init)):
        raise TypeError(f"init must be a tuple (w, b) of tensors, got {type(init).__name__}")
    check_shape(init[0], "init w", (x.shape[1],))
    check_shape(init[1], "init b", ())
    check_same_device(("x", x), ("init w", init[0]), ("init b", init[1]))
    if not (bool(torch.isfinite(init[0]).all()) and bool(torch.isfinite(init[1]))):
        raise ValueError("init (w, b) holds NaN or inf")


def _fit_l2svm(x, signed, C: float, max_iter: int, tol: float, penalize_intercept: bool, dtype: torch.dtype, init=None):
    """L-BFGS on checked inputs; ``signed`` is ``(N,)`` in {-1, +1}; ``init`` an optional ``(w, b)``."""
    xc = x.to(dtype)
    yc = signed.to(dtype)
    n, f = xc.shape
    theta = torch.zeros(f + 1, dtype=dtype, device=x.device)
    # the tolerance is relative to the gradient at zero, warm start or not
    loss0, grad0 = _objective_and_grad(theta, xc, yc, C, penalize_intercept)
    grad_tol = tol * float(grad0.abs().max())
    if init is not None:
        theta[:-1] = init[0].to(dtype)
        theta[-1] = init[1].to(dtype)
        loss0, _ = _objective_and_grad(theta, xc, yc, C, penalize_intercept)
    theta.requires_grad_(True)
    eps = torch.finfo(dtype).eps

    optimizer = torch.optim.LBFGS(
        [theta],
        lr=1.0,
        max_iter=max_iter,
        tolerance_grad=grad_tol,
        history_size=_HISTORY_SIZE,
        line_search_fn="strong_wolfe",
    )
    group = optimizer.param_groups[0]
    state = optimizer.state[theta]

    def closure():
        loss, grad = _objective_and_grad(theta.detach(), xc, yc, C, penalize_intercept)
        theta.grad = grad
        return loss

    # torch's L-BFGS stops on an *absolute* change of f or of the step. Hold it to a few ulps of
    # the current f: start from f(0) = C * N and, whenever a round stops on that floor after f
    # has at least halved, resume (history kept) with the floor of the new f. The floor is thus
    # always within 8 ulps of f, below which the line search cannot see a decrease.
    f_floor = float(loss0)
    stop_reason = "gradient"
    while True:
        group["tolerance_change"] = 4 * eps * max(f_floor, 1e-300)
        left = max_iter - int(state.get("n_iter", 0))
        group["max_iter"] = left
        group["max_eval"] = left * 5 // 4 + 1  # torch's default ratio of evaluations to iterations
        optimizer.step(closure)
        with torch.no_grad():
            loss, grad = _objective_and_grad(theta.detach(), xc, yc, C, penalize_intercept)
        grad_norm = float(grad.abs().max())
        if grad_norm <= grad_tol:
            stop_reason = "gradient"
            break
        if int(state.get("n_iter", 0)) >= max_iter:
            stop_reason = "max_iter"
            break
        if float(loss) > 0.5 * f_floor:
            stop_reason = "no progress"
            break
        f_floor = float(loss)

    converged = stop_reason == "gradient"
    n_iter = int(state.get("n_iter", 0))
    info = {
        "objective": float(loss),
        "grad_norm": grad_norm,
        "grad_tol": grad_tol,
        "n_iter": n_iter,
        "n_evals": int(state.get("func_evals", 1)),
        "converged": converged,
        "stop_reason": stop_reason,
    }
    if not converged:
        why = "max_iter reached" if stop_reason == "max_iter" else f"no further decrease at {dtype} precision"
        warnings.warn(
            f"L2-SVM L-BFGS did not converge ({why}): stopped after {n_iter} of max_iter={max_iter} iterations "
            f"({info['n_evals']} evaluations) with ||grad||_inf = {grad_norm:.3g} > tol * ||grad(0)||_inf "
            f"= {grad_tol:.3g}; raise max_iter, loosen tol, standardize the features or lower C",
            NumericalWarning,
            stacklevel=3,
        )
    theta = theta.detach()
    return theta[:-1].to(x.dtype).contiguous(), theta[-1].to(x.dtype).clone(), info


class LinearSVM(nn.Module):
    """Linear L2-SVM classifier (squared hinge, L-BFGS) with optional feature standardization.

    The head of Trottier et al., WACV 2017: pooled features ``(N, F)`` -> grasp / no-grasp.
    ``fit`` standardizes the features with a :class:`FeatureScaler` (when ``standardize``) and
    minimises ``1/2 ||w||^2 [+ 1/2 b^2] + C sum_i max(0, 1 - y_i (w.z_i + b))^2`` on the
    standardized ``z`` with :func:`fit_l2svm`.

    Learned state (registered buffers, so ``state_dict`` holds everything; empty ``(0,)`` before
    ``fit``):
        coef_: ``(F,)`` weights, acting on the *standardized* features.
        intercept_: ``()`` intercept.
        scaler.mean_, scaler.scale_: ``(F,)`` standardization statistics (when ``standardize``).

    ``fit_info_`` keeps the solver's report (objective, gradient norm, iterations, converged).

    Args:
        C: weight of the squared-hinge term, > 0.
        standardize: standardize features before the SVM (recommended; the objective is solved
            in the standardized space).
        max_iter: most L-BFGS iterations.
        tol: relative gradient tolerance (see :func:`fit_l2svm`).
        penalize_intercept: regularise ``b`` as liblinear does.

    Example:
        >>> svm = LinearSVM(C=0.1).fit(features, labels)   # features (N, F), labels (N,) in {0, 1}
        >>> svm.predict(features).shape                     # (N,) bool, True = grasp
    """

    coef_: torch.Tensor
    intercept_: torch.Tensor

    def __init__(
        self,
        C: float = 1.0,
        standardize: bool = True,
        max_iter: int = 1000,
        tol: float = 1e-6,
        penalize_intercept: bool = False,
    ) -> None:
        super().__init__()
        _check_C(C)
        _check_solver(max_iter, tol)
        self.C = float(C)
        self.standardize = bool(standardize)
        self.max_iter = max_iter
        self.tol = float(tol)
        self.penalize_intercept = bool(penalize_intercept)
        self.scaler = FeatureScaler() if self.standardize else None
        self.register_buffer("coef_", torch.empty(0))
        self.register_buffer("intercept_", torch.empty(0))
        self.fit_info_: dict[str, Any] | None = None

    @property
    def is_fitted(self) -> bool:
        return self.coef_.numel() > 0

    @property
    def n_features_in_(self) -> int:
        self._check_fitted()
        return self.coef_.shape[0]

    def fit(self, x: torch.Tensor, y: torch.Tensor, warm_start: "LinearSVM | None" = None) -> "LinearSVM":
        """Fit the scaler (when ``standardize``) and the L2-SVM.

        Args:
            x: ``(N, F)`` float32/float64 features, finite.
            y: ``(N,)`` labels: bool, {0, 1} or {-1, +1}; both classes present.
            warm_start: a fitted LinearSVM with the same ``F`` (typically fitted on the same
                ``x`` with a neighbouring C) whose weights start L-BFGS; see ``init`` of
                :func:`fit_l2svm`. Same minimum, fewer iterations.

        Returns:
            self; ``coef_`` and ``intercept_`` take the dtype and device of ``x``.

        Raises:
            ShapeError, DTypeError, ValueError, DeviceError: as :func:`fit_l2svm`.

        Warns:
            NumericalWarning: L-BFGS stopped before the gradient tolerance.
        """
        signed = _check_xy(x, y)
        init = None
        if warm_start is not None:
            if not isinstance(warm_start, LinearSVM) or not warm_start.is_fitted:
                raise TypeError("warm_start must be a fitted LinearSVM")
            if warm_start.standardize != self.standardize:
                raise ConfigError("warm_start must standardize its features as this LinearSVM does")
            init = (warm_start.coef_.to(x.device), warm_start.intercept_.to(x.device))
            _check_init(init, x)
        z = self.scaler.fit_transform(x) if self.scaler is not None else x
        w, b, info = _fit_l2svm(z, signed, self.C, self.max_iter, self.tol, self.penalize_intercept, torch.float64, init)
        self.coef_ = w
        self.intercept_ = b
        self.fit_info_ = info
        return self

    def decision_function(self, x: torch.Tensor) -> torch.Tensor:
        """Signed distance-like score ``w . z + b`` of each sample (``z`` standardized ``x``).

        Args:
            x: ``(N, F)`` float32/float64 features on the device of the model.

        Returns:
            ``(N,)`` scores in the dtype of ``x``; > 0 means the positive class.

        Raises:
            NotFittedError: before ``fit``.
            ShapeError: ``x`` not ``(N, F)`` with the fitted ``F``.
            DTypeError: ``x`` not float32/float64.
            DeviceError: ``x`` not on the model's device.
        """
        self._check_fitted()
        check_shape(x, "x", (None, self.coef_.shape[0]))
        check_float(("x", x))
        check_same_device(("x", x), ("coef_", self.coef_))
        return linear_decision(x, self.coef_, self.intercept_, *self._scaler_stats())

    def predict(self, x: torch.Tensor) -> torch.Tensor:
        """Predicted class of each sample as a bool tensor: True = positive (label 1 / +1 / True).

        A score of exactly 0 predicts False, as scikit-learn's ``LinearSVC`` (``score > 0``).

        Args:
            x: ``(N, F)`` features, as :meth:`decision_function`.

        Returns:
            ``(N,)`` bool; ``.long()`` gives {0, 1}.
        """
        return self.decision_function(x) > 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Same as :meth:`decision_function`: ``(N, F) -> (N,)`` scores."""
        return self.decision_function(x)

    def extra_repr(self) -> str:
        fitted = f", n_features={self.coef_.shape[0]}" if self.is_fitted else ", unfitted"
        return (
            f"C={self.C}, standardize={self.standardize}, max_iter={self.max_iter}, tol={self.tol}, "
            f"penalize_intercept={self.penalize_intercept}{fitted}"
        )

    def _scaler_stats(self) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        if self.scaler is None:
            return None, None
        return self.scaler.mean_, self.scaler.scale_

    def _check_fitted(self) -> None:
        if not self.is_fitted:
            raise NotFittedError("LinearSVM is not fitted; call fit(x, y) with (N, F) features and (N,) labels first")

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        _resize_buffers_like(self, ("coef_", "intercept_"), state_dict, prefix)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


def linear_decision(
    x: torch.Tensor,
    coef: torch.Tensor,
    intercept: torch.Tensor,
    mean: torch.Tensor | None = None,
    scale: torch.Tensor | None = None,
) -> torch.Tensor:
    """Scores ``((x - mean) / scale) . coef + intercept`` (no standardization when ``mean`` is None).

    Args:
        x: ``(N, F)`` features.
        coef: ``(F,)`` weights on the standardized features.
        intercept: ``()`` intercept.
        mean: ``(F,)`` feature means, or None.
        scale: ``(F,)`` feature scales, or None.

    Returns:
        ``(N,)`` scores in the dtype of ``x``.
    """
    if mean is not None:
        x = standardize(x, mean, scale)
    return x @ coef.to(x.dtype) + intercept.to(x.dtype)
