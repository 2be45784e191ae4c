"""L2-SVM head: the objective, L-BFGS fit against liblinear (scikit-learn LinearSVC), LinearSVM.

How we compare with liblinear: ``LinearSVC(fit_intercept=True)`` appends a constant feature of
value ``intercept_scaling`` and regularises its weight, i.e. it minimises
``1/2 ||w||^2 + 1/2 (b / s)^2 + C sum slack^2``. With ``intercept_scaling=1`` that is exactly our
objective with ``penalize_intercept=True``, so those tests compare weights, objective and
predictions one to one (with both liblinear solvers, ``dual=False`` trust-region Newton and
``dual=True`` coordinate descent). Our default, ``penalize_intercept=False``, has no liblinear twin;
it is checked by optimality instead: its objective at our optimum is <= its objective at
liblinear's (near-unpenalised, ``intercept_scaling=100``) solution, and its gradient vanishes there.
"""

from __future__ import annotations

import warnings

import pytest
import torch

from dlsr_torch.errors import ConfigError, DTypeError, NotFittedError, NumericalWarning, ShapeError
from dlsr_torch.heads import FeatureScaler, LinearSVM, fit_l2svm, linear_decision, signed_labels, squared_hinge_objective
from dlsr_torch.heads.svm import _objective_and_grad


def _problem(n, f, separable, seed=0, offset=0.3, noise=1.0, dtype=torch.float64):
    """Standardized random features and {0, 1} labels from a planted linear rule (+ label noise)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, f, generator=g, dtype=torch.float64)
    w_true = torch.randn(f, generator=g, dtype=torch.float64)
    margin = x @ w_true / f**0.5 + offset
    if not separable:
        margin = margin + noise * torch.randn(n, generator=g, dtype=torch.float64)
    y = (margin > 0).long()
    x = (x - x.mean(0)) / x.std(0, correction=0)
    return x.to(dtype), y


def _pooled_like(n, f, seed=0):
    """Features shaped like the pipeline's: non-negative, sparse (polarity-split, sum-pooled codes)."""
    g = torch.Generator().manual_seed(seed)
    codes = torch.randn(n, f, generator=g, dtype=torch.float64).clamp(min=0)
    codes = codes * (torch.rand(n, f, generator=g, dtype=torch.float64) < 0.2)
    w_true = torch.randn(f, generator=g, dtype=torch.float64)
    score = (codes - codes.mean(0)) @ w_true / f**0.5
    y = (score + 0.5 * torch.randn(n, generator=g, dtype=torch.float64) > 0).long()
    return codes, y


def _liblinear(x, y, C, dual, intercept_scaling=1.0):
    svm = pytest.importorskip("sklearn.svm")
    clf = svm.LinearSVC(
        loss="squared_hinge", penalty="l2", dual=dual, C=C, tol=1e-10, max_iter=100_000,
        fit_intercept=True, intercept_scaling=intercept_scaling,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # ConvergenceWarning: judged by the objective below
        clf.fit(x.numpy(), y.numpy())
    w = torch.from_numpy(clf.coef_[0]).to(x.dtype)
    b = torch.tensor(float(clf.intercept_[0]), dtype=x.dtype)
    return w, b, torch.from_numpy(clf.predict(x.numpy()) == 1)


def _relative_grad(w, b, x, y, C, penalize_intercept):
    """||grad f(w, b)||_inf / ||grad f(0, 0)||_inf, by autograd through the public objective."""
    signed = signed_labels(y).to(x.dtype)

    def grad_at(w0, b0):
        w0 = w0.detach().clone().requires_grad_(True)
        b0 = b0.detach().clone().requires_grad_(True)
        squared_hinge_objective(w0, b0, x, signed, C, penalize_intercept).backward()
        return torch.cat([w0.grad, b0.grad.reshape(1)]).abs().max()

    return float(grad_at(w, b) / grad_at(torch.zeros_like(w), torch.zeros_like(b)))


# ------------------------------------------------------------------------------------------------
# objective


def test_objective_matches_formula_and_closed_form_gradient():
    x, y = _problem(40, 5, separable=False, seed=1)
    signed = (2 * y - 1).double()
    g = torch.Generator().manual_seed(2)
    w = torch.randn(5, generator=g, dtype=torch.float64)
    b = torch.tensor(0.7, dtype=torch.float64)
    expected_loss = sum(max(0.0, 1.0 - float(signed[i]) * (float(x[i] @ w) + 0.7)) ** 2 for i in range(40))
    for penalize in (False, True):
        expected = 0.5 * float(w @ w) + (0.5 * 0.49 if penalize else 0.0) + 2.5 * expected_loss
        got = squared_hinge_objective(w, b, x, signed, 2.5, penalize_intercept=penalize)
        assert got.shape == () and got.dtype == torch.float64
        assert float(got) == pytest.approx(expected, rel=1e-12)
        # The solver's closed-form gradient equals autograd of the public objective.
        wr, br = w.clone().requires_grad_(True), b.clone().requires_grad_(True)
        squared_hinge_objective(wr, br, x, signed, 2.5, penalize).backward()
        loss, grad = _objective_and_grad(torch.cat([w, b.reshape(1)]), x, signed, 2.5, penalize)
        assert float(loss) == pytest.approx(expected, rel=1e-12)
        torch.testing.assert_close(grad, torch.cat([wr.grad, br.grad.reshape(1)]))


def test_objective_errors():
    x, y = _problem(10, 3, separable=True)
    w, b = torch.zeros(3, dtype=torch.float64), torch.tensor(0.0, dtype=torch.float64)
    with pytest.raises(ShapeError, match="w must have shape"):
        squared_hinge_objective(torch.zeros(4, dtype=torch.float64), b, x, y, 1.0)
    with pytest.raises(ShapeError, match="y must have shape"):
        squared_hinge_objective(w, b, x, y[:-1], 1.0)
    with pytest.raises(DTypeError, match="w has dtype torch.float32"):
        squared_hinge_objective(w.float(), b, x, y, 1.0)
    with pytest.raises(ConfigError, match="C must be"):
        squared_hinge_objective(w, b, x, y, 0.0)


# ------------------------------------------------------------------------------------------------
# fit_l2svm against liblinear

LIBLINEAR_CASES = [
    # (N, F, separable, C): noisy, separable with a large C (near hard margin), more features.
    (200, 10, False, 1.0),
    (200, 10, True, 10.0),
    (300, 50, True, 1.0),
    (150, 30, False, 0.1),
]


@pytest.mark.parametrize("dual", [False, True], ids=["primal", "dual"])
@pytest.mark.parametrize("n,f,separable,C", LIBLINEAR_CASES)
def test_matches_liblinear_with_penalized_intercept(n, f, separable, C, dual):
    # offset=1: an imbalanced problem (75 to 95 % positives) whose optimal intercept is large
    # enough that fitting it unpenalised would fail these checks.
    x, y = _problem(n, f, separable, seed=n + f, offset=1.0)
    w_ref, b_ref, pred_ref = _liblinear(x, y, C, dual)
    w, b, info = fit_l2svm(x, y, C, tol=1e-7, max_iter=5000, penalize_intercept=True)
    assert info["converged"], info
    signed = (2 * y - 1).double()
    f_ours = float(squared_hinge_objective(w, b, x, signed, C, penalize_intercept=True))
    f_ref = float(squared_hinge_objective(w_ref, b_ref, x, signed, C, penalize_intercept=True))
    assert f_ours == pytest.approx(info["objective"], rel=1e-12)
    assert f_ours <= f_ref * (1 + 1e-4)
    assert f_ours == pytest.approx(f_ref, rel=1e-4)
    # Strictly convex objective: the minimiser itself is unique.
    assert float((w - w_ref).norm() / w_ref.norm()) < 1e-4
    assert float(b - b_ref) == pytest.approx(0.0, abs=1e-4 * max(1.0, abs(float(b_ref))))
    # Predictions may differ only for samples within rounding distance of the hyperplane (ties).
    pred = (x @ w + b) > 0
    agree = float((pred == pred_ref).double().mean())
    assert agree >= 0.995
    assert _relative_grad(w, b, x, y, C, True) < 1e-6


def test_realistic_size_pooled_features_match_liblinear():
    # N = 600 rectangles, F = 2400 = 4 quadrants x 2 polarities x K = 300 atoms, as in the paper.
    # C = 0.01 keeps this test fast: with F > N the data are separable and a large C (near hard
    # margin) makes the problem ill-conditioned, so L-BFGS needs thousands of iterations.
    raw, y = _pooled_like(600, 2400, seed=5)
    x = FeatureScaler().fit_transform(raw)
    C = 0.01
    w_ref, b_ref, pred_ref = _liblinear(x, y, C, dual=True)
    w, b, info = fit_l2svm(x, y, C, tol=1e-6, penalize_intercept=True)
    assert info["converged"], info
    signed = (2 * y - 1).double()
    f_ours = float(squared_hinge_objective(w, b, x, signed, C, True))
    f_ref = float(squared_hinge_objective(w_ref, b_ref, x, signed, C, True))
    assert f_ours <= f_ref * (1 + 1e-4)
    assert f_ours == pytest.approx(f_ref, rel=1e-4)
    agree = float((((x @ w + b) > 0) == pred_ref).double().mean())
    assert agree >= 0.995
    assert _relative_grad(w, b, x, y, C, True) < 1e-5


@pytest.mark.parametrize("n,f,separable,C", [(200, 10, False, 1.0), (300, 50, True, 1.0)])
def test_unpenalized_intercept_is_optimal(n, f, separable, C):
    # Shift the features so that the optimal intercept is far from 0 and penalising it matters.
    x, y = _problem(n, f, separable, seed=7, offset=1.5)
    w, b, info = fit_l2svm(x, y, C, tol=1e-7, max_iter=5000)
    assert info["converged"]
    signed = (2 * y - 1).double()
    f_ours = float(squared_hinge_objective(w, b, x, signed, C))
    # Any other point is feasible: liblinear's near-unpenalised and fully penalised optima.
    for scaling in (100.0, 1.0):
        w_ref, b_ref, pred_ref = _liblinear(x, y, C, dual=False, intercept_scaling=scaling)
        f_ref = float(squared_hinge_objective(w_ref, b_ref, x, signed, C))
        assert f_ours <= f_ref * (1 + 1e-9)
        if scaling == 100.0:  # b^2 / 2e4 is negligible: liblinear (almost) solves our problem.
            assert f_ours == pytest.approx(f_ref, rel=1e-4)
            assert float((((x @ w + b) > 0) == pred_ref).double().mean()) >= 0.995
    penalized_b = fit_l2svm(x, y, C, tol=1e-7, max_iter=5000, penalize_intercept=True)[1]
    assert abs(float(b)) > abs(float(penalized_b))  # the penalty shrinks the intercept
    assert _relative_grad(w, b, x, y, C, False) < 1e-6


# ------------------------------------------------------------------------------------------------
# fit_l2svm: labels, dtypes, warnings, errors


def test_label_encodings_agree():
    x, y = _problem(120, 6, separable=False, seed=3)
    w01, b01, _ = fit_l2svm(x, y, 0.5)
    for labels in (2 * y - 1, y.bool(), y.double(), (2 * y - 1).float()):
        w, b, _ = fit_l2svm(x, labels, 0.5)
        torch.testing.assert_close(w, w01, rtol=0, atol=0)
        torch.testing.assert_close(b, b01, rtol=0, atol=0)


def test_signed_labels():
    assert signed_labels(torch.tensor([0, 1, 1])).tolist() == [-1.0, 1.0, 1.0]
    assert signed_labels(torch.tensor([True, False])).tolist() == [1.0, -1.0]
    assert signed_labels(torch.tensor([-1.0, 1.0])).tolist() == [-1.0, 1.0]
    with pytest.raises(ValueError, match=r"binary labels .* got values \[0, 1, 2\]"):
        signed_labels(torch.tensor([0, 1, 2]))
    with pytest.raises(ValueError, match="binary labels"):
        signed_labels(torch.tensor([-1, 0, 1]))
    with pytest.raises(ValueError, match="NaN"):
        signed_labels(torch.tensor([0.0, float("nan")]))
    with pytest.raises(ValueError, match="one class only"):
        signed_labels(torch.ones(5, dtype=torch.long))
    with pytest.raises(ValueError, match="one class only"):
        signed_labels(torch.zeros(5, dtype=torch.bool))


def test_float32_input_matches_float64():
    x64, y = _problem(150, 8, separable=False, seed=4)
    w64, b64, _ = fit_l2svm(x64, y, 1.0)
    w32, b32, info = fit_l2svm(x64.float(), y, 1.0)  # solved in float64, returned as float32
    assert w32.dtype == torch.float32 and b32.dtype == torch.float32 and b32.shape == ()
    torch.testing.assert_close(w32.double(), w64, atol=1e-5, rtol=1e-4)
    # Solved in float32 throughout: a looser tolerance float32 can reach.
    w, b, info = fit_l2svm(x64.float(), y, 1.0, tol=1e-3, dtype=None)
    assert w.dtype == torch.float32
    assert float((w.double() - w64).norm() / w64.norm()) < 1e-2


def test_non_convergence_warns_with_counts():
    x, y = _problem(200, 10, separable=True, seed=1)
    with pytest.warns(NumericalWarning, match=r"did not converge \(max_iter reached\): stopped after 3 of max_iter=3 iterations .*\|\|grad\|\|_inf = "):
        w, b, info = fit_l2svm(x, y, 10.0, max_iter=3)
    assert info["n_iter"] == 3 and not info["converged"] and info["stop_reason"] == "max_iter"
    assert info["grad_norm"] > info["grad_tol"]


def test_tolerance_below_precision_warns_no_progress():
    x, y = _problem(200, 10, separable=False, seed=0)
    with pytest.warns(NumericalWarning, match="no further decrease at torch.float64 precision"):
        _, _, info = fit_l2svm(x, y, 1.0, tol=1e-14)
    assert info["stop_reason"] == "no progress"


def test_converged_fit_does_not_warn():
    x, y = _problem(100, 5, separable=False, seed=2)
    with warnings.catch_warnings():
        warnings.simplefilter("error", NumericalWarning)
        _, _, info = fit_l2svm(x, y, 1.0)
    assert info["converged"] and info["stop_reason"] == "gradient"
    assert info["grad_norm"] <= info["grad_tol"]


def test_fit_errors():
    x, y = _problem(20, 3, separable=True)
    with pytest.raises(ConfigError, match="C must be a finite number > 0, got 0"):
        fit_l2svm(x, y, 0.0)
    with pytest.raises(ConfigError, match="C must be"):
        fit_l2svm(x, y, -1.0)
    with pytest.raises(ConfigError, match="max_iter must be"):
        fit_l2svm(x, y, max_iter=0)
    with pytest.raises(ConfigError, match="tol must be"):
        fit_l2svm(x, y, tol=0.0)
    with pytest.raises(ConfigError, match="dtype must be"):
        fit_l2svm(x, y, dtype=torch.float16)
    with pytest.raises(ShapeError, match=r"x must have shape \(N, F\)"):
        fit_l2svm(x[:, 0], y)
    with pytest.raises(ShapeError, match=r"y must have shape \(N,\) = \(20,\)"):
        fit_l2svm(x, y[:-1])
    with pytest.raises(ShapeError, match=r"y must have shape"):
        fit_l2svm(x, y[:, None])
    with pytest.raises(DTypeError, match="x must be float32 or float64, got torch.int64"):
        fit_l2svm(x.long(), y)
    bad = x.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN or inf in 1 of 20 rows"):
        fit_l2svm(bad, y)
    with pytest.raises(ValueError, match="one class only"):
        fit_l2svm(x, torch.ones(20, dtype=torch.long))
    with pytest.raises(ValueError, match="binary labels"):
        fit_l2svm(x, torch.arange(20) % 3)


# ------------------------------------------------------------------------------------------------
# LinearSVM


def test_module_smoke_and_equals_functions():
    raw, y = _problem(150, 8, separable=False, seed=6)
    raw = raw * 3.0 + 1.0
    svm = LinearSVM(C=0.5)
    assert svm.fit(raw, y) is svm
    assert svm.coef_.shape == (8,) and svm.intercept_.shape == () and svm.n_features_in_ == 8
    assert svm.fit_info_["converged"]
    # Module == scaler + function.
    z = FeatureScaler().fit_transform(raw)
    w, b, _ = fit_l2svm(z, y, 0.5)
    torch.testing.assert_close(svm.coef_, w, rtol=0, atol=0)
    torch.testing.assert_close(svm.intercept_, b, rtol=0, atol=0)
    scores = svm.decision_function(raw)
    assert scores.shape == (150,) and scores.dtype == torch.float64
    torch.testing.assert_close(scores, z @ w + b)
    torch.testing.assert_close(svm(raw), scores, rtol=0, atol=0)
    torch.testing.assert_close(
        linear_decision(raw, svm.coef_, svm.intercept_, svm.scaler.mean_, svm.scaler.scale_), scores, rtol=0, atol=0
    )
    pred = svm.predict(raw)
    assert pred.dtype == torch.bool and torch.equal(pred, scores > 0)
    assert float((pred.long() == y).double().mean()) > 0.75  # noisy planted rule, well above chance
    assert "C=0.5" in repr(svm) and "n_features=8" in repr(svm)


def test_module_without_standardization_equals_function():
    x, y = _problem(100, 5, separable=False, seed=8)
    svm = LinearSVM(C=2.0, standardize=False, penalize_intercept=True).fit(x, y)
    w, b, _ = fit_l2svm(x, y, 2.0, penalize_intercept=True)
    torch.testing.assert_close(svm.coef_, w, rtol=0, atol=0)
    torch.testing.assert_close(svm(x), x @ w + b, rtol=0, atol=0)
    assert svm.scaler is None and set(svm.state_dict()) == {"coef_", "intercept_"}


def test_module_predictions_match_liblinear_on_raw_features():
    raw, y = _pooled_like(300, 120, seed=9)
    svm = LinearSVM(C=0.1, penalize_intercept=True, tol=1e-7).fit(raw, y)
    preprocessing = pytest.importorskip("sklearn.preprocessing")
    z = torch.from_numpy(preprocessing.StandardScaler().fit_transform(raw.numpy()))
    w_ref, b_ref, pred_ref = _liblinear(z, y, 0.1, dual=False)
    assert float((svm.predict(raw) == pred_ref).double().mean()) >= 0.995
    assert float((svm.coef_ - w_ref).norm() / w_ref.norm()) < 1e-3


def test_state_dict_round_trip():
    raw, y = _problem(120, 6, separable=False, seed=10)
    svm = LinearSVM(C=0.3).fit(raw * 2 - 1, y)
    state = svm.state_dict()
    assert set(state) == {"coef_", "intercept_", "scaler.mean_", "scaler.scale_"}
    fresh = LinearSVM(C=0.3)
    fresh.load_state_dict(state)
    assert fresh.is_fitted and fresh.intercept_.shape == ()
    torch.testing.assert_close(fresh.decision_function(raw), svm.decision_function(raw), rtol=0, atol=0)


def test_module_float32():
    x64, y = _problem(150, 8, separable=False, seed=11)
    svm64 = LinearSVM(C=1.0).fit(x64, y)
    svm32 = LinearSVM(C=1.0).fit(x64.float(), y)
    assert svm32.coef_.dtype == torch.float32 and svm32.scaler.mean_.dtype == torch.float32
    s32 = svm32.decision_function(x64.float())
    assert s32.dtype == torch.float32
    torch.testing.assert_close(s32.double(), svm64.decision_function(x64), atol=1e-4, rtol=1e-4)
    # A float64 model scores float32 input in float32 (output dtype = input dtype).
    assert svm64.decision_function(x64.float()).dtype == torch.float32


def test_module_errors():
    with pytest.raises(ConfigError, match="C must be a finite number > 0"):
        LinearSVM(C=0)
    with pytest.raises(ConfigError, match="max_iter must be"):
        LinearSVM(max_iter=-5)
    x, y = _problem(30, 4, separable=True)
    svm = LinearSVM()
    with pytest.raises(NotFittedError, match="LinearSVM is not fitted"):
        svm.decision_function(x)
    with pytest.raises(NotFittedError, match="not fitted"):
        svm.predict(x)
    with pytest.raises(ShapeError, match=r"x must have shape \(N, F\)"):
        svm.fit(x.reshape(-1), y)
    with pytest.raises(ShapeError, match="y must have shape"):
        svm.fit(x, y[:10])
    with pytest.raises(DTypeError, match="float32 or float64"):
        svm.fit(x.to(torch.int32), y)
    bad = x.clone()
    bad[5, 2] = float("nan")
    with pytest.raises(ValueError, match="NaN or inf"):
        svm.fit(bad, y)
    with pytest.raises(ValueError, match="one class only"):
        svm.fit(x, torch.zeros(30, dtype=torch.long))
    svm.fit(x, y)
    with pytest.raises(ShapeError, match="axis 1 is 3, expected 4"):
        svm.decision_function(x[:, :3])
    with pytest.raises(DTypeError, match="float32 or float64"):
        svm.predict(x.long())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    x, y = _problem(200, 20, separable=False, seed=12)
    cpu = LinearSVM(C=1.0).fit(x, y)
    gpu = LinearSVM(C=1.0).fit(x.cuda(), y.cuda())
    assert gpu.coef_.device.type == "cuda"
    torch.testing.assert_close(gpu.coef_.cpu(), cpu.coef_, atol=1e-6, rtol=1e-5)
    assert torch.equal(gpu.predict(x.cuda()).cpu(), cpu.predict(x))
    moved = LinearSVM(C=1.0)
    moved.load_state_dict(cpu.state_dict())
    moved.cuda()
    torch.testing.assert_close(moved(x.cuda()).cpu(), cpu(x))


# ------------------------------------------------------------------------------------------------
# warm start (the C grid of nested cross-validation)


def test_warm_start_reaches_the_cold_optimum_in_fewer_iterations():
    raw, y = _pooled_like(300, 600, seed=11)
    x = FeatureScaler().fit_transform(raw)
    signed = (2 * y - 1).double()
    prev = None
    cold_iters = warm_iters = 0
    for C in (0.001, 0.01, 0.1):
        w_c, b_c, info_c = fit_l2svm(x, y, C, tol=1e-7, max_iter=5000)
        w_w, b_w, info_w = fit_l2svm(x, y, C, tol=1e-7, max_iter=5000, init=prev)
        assert info_c["converged"] and info_w["converged"]
        assert info_w["grad_tol"] == info_c["grad_tol"]  # same stopping rule, relative to grad f(0)
        f_c = float(squared_hinge_objective(w_c, b_c, x, signed, C))
        f_w = float(squared_hinge_objective(w_w, b_w, x, signed, C))
        assert f_w == pytest.approx(f_c, rel=1e-7)
        assert torch.equal((x @ w_w + b_w) > 0, (x @ w_c + b_c) > 0)
        cold_iters += info_c["n_iter"]
        warm_iters += info_w["n_iter"]
        prev = (w_w, b_w)
    assert warm_iters < cold_iters


def test_module_warm_start_and_errors():
    raw, y = _pooled_like(200, 100, seed=12)
    first = LinearSVM(C=0.01).fit(raw, y)
    cold = LinearSVM(C=0.1).fit(raw, y)
    warm = LinearSVM(C=0.1).fit(raw, y, warm_start=first)
    torch.testing.assert_close(warm.decision_function(raw), cold.decision_function(raw), rtol=1e-4, atol=1e-4)
    with pytest.raises(TypeError, match="fitted LinearSVM"):
        LinearSVM(C=0.1).fit(raw, y, warm_start=LinearSVM())
    with pytest.raises(ConfigError, match="standardize"):
        LinearSVM(C=0.1, standardize=False).fit(raw, y, warm_start=first)
    with pytest.raises(ShapeError, match="init w"):
        LinearSVM(C=0.1).fit(raw[:, :50], y, warm_start=first)
    with pytest.raises(ShapeError, match="init w"):
        fit_l2svm(raw, y, 0.1, init=(torch.zeros(3, dtype=torch.float64), torch.tensor(0.0, dtype=torch.float64)))
    with pytest.raises(ValueError, match="NaN"):
        fit_l2svm(raw, y, 0.1, init=(torch.full((100,), float("nan"), dtype=torch.float64), torch.tensor(0.0, dtype=torch.float64)))
    with pytest.raises(TypeError, match="tuple"):
        fit_l2svm(raw, y, 0.1, init=torch.zeros(101))
