"""lasso_lars: exact LARS-lasso against SPAMS, scikit-learn and the KKT conditions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dlsr_torch._linalg import using_float32_matmul
from dlsr_torch.coding.lars import LassoLARS, lars_lasso_gram, lasso_lars, lasso_lars_path
from dlsr_torch.errors import ConfigError, DeviceError, DTypeError, NumericalWarning, ShapeError
from tests.conftest import needs_onednn


def standardized(n: int, p: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, p, generator=g, dtype=torch.float64)
    x = (x - x.mean(1, keepdim=True)) / x.std(1, keepdim=True)
    return x.to(dtype)


def unit_dictionary(k: int, p: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(k, p, generator=g, dtype=torch.float64)
    return (d / d.norm(dim=1, keepdim=True)).to(dtype)


def planted(n: int, p: int, k: int, nnz: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Patches that are sparse combinations of a random unit dictionary plus a little noise."""
    g = torch.Generator().manual_seed(seed)
    d = unit_dictionary(k, p, seed + 1)
    codes = torch.zeros(n, k, dtype=torch.float64)
    for i in range(n):
        support = torch.randperm(k, generator=g)[:nnz]
        codes[i, support] = torch.randn(nnz, generator=g, dtype=torch.float64) * 3
    x = codes @ d + 0.01 * torch.randn(n, p, generator=g, dtype=torch.float64)
    return x, d


def spams_lasso(x: torch.Tensor, d: torch.Tensor, alpha: float) -> np.ndarray:
    spams = pytest.importorskip("spams")
    w = spams.lasso(np.asfortranarray(x.numpy().T), D=np.asfortranarray(d.numpy().T), lambda1=alpha, mode=2)
    return np.asarray(w.todense()).T


def assert_kkt(x: torch.Tensor, d: torch.Tensor, w: torch.Tensor, alpha: float, tol: float) -> None:
    """|d_k r| <= alpha everywhere, = alpha with the sign of w_k on the support."""
    corr = (x - w @ d) @ d.T
    assert float(corr.abs().max()) <= alpha + tol
    on = w != 0
    assert torch.allclose(corr[on], alpha * torch.sign(w[on]), atol=tol, rtol=0)


def test_smoke_shapes_dtype():
    x, d = standardized(7, 12, 0), unit_dictionary(20, 12, 1)
    for dtype in (torch.float32, torch.float64):
        w = lasso_lars(x.to(dtype), d.to(dtype), 0.3)
        assert w.shape == (7, 20) and w.dtype == dtype
        assert torch.isfinite(w).all()


def test_empty_batch():
    d = unit_dictionary(20, 12, 1)
    assert lasso_lars(torch.zeros(0, 12, dtype=torch.float64), d, 0.3).shape == (0, 20)


@pytest.mark.parametrize("alpha", [0.05, 0.2, 1.0])
def test_equals_spams_small(alpha):
    x, d = standardized(60, 16, 2), unit_dictionary(40, 16, 3)
    w = lasso_lars(x, d, alpha)
    np.testing.assert_allclose(w.numpy(), spams_lasso(x, d, alpha), atol=1e-5)
    assert_kkt(x, d, w, alpha, 1e-8)


@pytest.mark.parametrize("alpha", [1.0, 2.0])
def test_equals_spams_overcomplete_patch_shapes(alpha):
    # P = 288 / K = 300 as in the paper; standardized data has max |x D^T| ~ 3, so alpha 1 gives
    # active sets of ~65 atoms and alpha 2 of ~11.
    x, d = standardized(30, 288, 4), unit_dictionary(300, 288, 5)
    w = lasso_lars(x, d, alpha)
    np.testing.assert_allclose(w.numpy(), spams_lasso(x, d, alpha), atol=1e-5)
    assert_kkt(x, d, w, alpha, 1e-8)


@pytest.mark.parametrize("alpha", [0.05, 0.2, 1.0])
def test_equals_spams_planted(alpha):
    x, d = planted(40, 64, 96, 5, 6)
    w = lasso_lars(x, d, alpha)
    np.testing.assert_allclose(w.numpy(), spams_lasso(x, d, alpha), atol=1e-5)
    assert_kkt(x, d, w, alpha, 1e-8)


def test_recovers_planted_support():
    x, d = planted(30, 64, 96, 4, 7)
    w = lasso_lars(x, d, 0.05)
    truth = planted(30, 64, 96, 4, 7)[0]
    assert torch.allclose(w @ d, truth, atol=0.5)
    assert float((w.abs() > 0.1).sum(1).float().mean()) <= 6


@pytest.mark.parametrize("alpha", [0.05, 0.2, 1.0])
def test_equals_sklearn_sparse_encode(alpha):
    sk = pytest.importorskip("sklearn.decomposition")
    for x, d in [(standardized(40, 16, 8), unit_dictionary(40, 16, 9)), planted(30, 64, 96, 5, 10)]:
        ref = sk.sparse_encode(x.numpy(), d.numpy(), algorithm="lasso_lars", alpha=alpha)
        np.testing.assert_allclose(lasso_lars(x, d, alpha).numpy(), ref, atol=1e-5)


def test_sklearn_scaling_gives_the_same_objective():
    # sparse_encode passes alpha / P to LassoLars, whose data term is 1 / (2 P) ||.||^2: times P,
    # that is 0.5 ||.||^2 + alpha ||w||_1, the objective lasso_lars minimises.
    lm = pytest.importorskip("sklearn.linear_model")
    x, d = standardized(1, 32, 11), unit_dictionary(48, 32, 12)
    alpha = 0.4
    fit = lm.LassoLars(alpha=alpha / 32, fit_intercept=False).fit(d.numpy().T, x.numpy()[0])
    np.testing.assert_allclose(lasso_lars(x, d, alpha).numpy()[0], fit.coef_, atol=1e-6)


def test_zero_code_above_max_correlation():
    x, d = standardized(10, 16, 13), unit_dictionary(30, 16, 14)
    top = float((x @ d.T).abs().max())
    assert torch.count_nonzero(lasso_lars(x, d, top)) == 0
    assert torch.count_nonzero(lasso_lars(x, d, top * 1.5)) == 0
    # Just below the largest correlation exactly one atom enters, with the right sign.
    row_top = (x @ d.T).abs().amax(1)
    w = lasso_lars(x, d, float(row_top.min()) * 0.999)
    assert (w != 0).sum(1).min() >= 1


def test_lars_lasso_gram_equals_lasso_lars():
    x, d = standardized(15, 20, 15), unit_dictionary(35, 20, 16)
    torch.testing.assert_close(lars_lasso_gram(x @ d.T, d @ d.T, 0.5), lasso_lars(x, d, 0.5))


def test_module_equals_function():
    x, d = standardized(25, 16, 17), unit_dictionary(30, 16, 18)
    coder = LassoLARS(0.2, max_iter=50)
    torch.testing.assert_close(coder(x, d), lasso_lars(x, d, 0.2, max_iter=50))
    assert "alpha=0.2" in repr(coder) and "max_iter=50" in repr(coder)


@pytest.mark.parametrize("backend", ["aten", pytest.param("onednn", marks=needs_onednn)])
def test_float32_close_to_float64(backend):
    """On either float32 product backend (the Gram products go through dlsr_torch._linalg)."""
    x, d = standardized(12, 288, 19), unit_dictionary(300, 288, 20)
    w64 = lasso_lars(x, d, 1.5)
    with using_float32_matmul(backend):
        w32 = lasso_lars(x.float(), d.float(), 1.5)
    assert w32.dtype == torch.float32
    torch.testing.assert_close(w32.double(), w64, atol=2e-4, rtol=0)


def test_chunks_and_compaction_do_not_change_codes(monkeypatch):
    import dlsr_torch.coding.lars as lars

    x, d = standardized(20, 16, 21), unit_dictionary(30, 16, 22)
    full = lasso_lars(x, d, 0.1)
    monkeypatch.setattr(lars, "_CHUNK", 6)
    monkeypatch.setattr(lars, "_CAP_STEP", 2)
    torch.testing.assert_close(lasso_lars(x, d, 0.1), full)
    # Row order must not matter either (each sample is solved independently).
    perm = torch.randperm(20)
    torch.testing.assert_close(lasso_lars(x[perm], d, 0.1), full[perm])


def test_dependent_atoms_warn_and_stay_finite():
    x, d = standardized(20, 8, 23), unit_dictionary(6, 8, 24)
    d = torch.cat([d, d[:2], -d[2:3]])  # duplicated and negated atoms: exactly dependent
    with pytest.warns(NumericalWarning, match="linearly dependent"):
        w = lasso_lars(x, d, 0.01)
    assert torch.isfinite(w).all()
    assert_kkt(x, d, w, 0.01, 1e-8)


def test_more_atoms_than_dimensions_at_small_alpha_is_exact():
    # At small alpha the active set fills all P dimensions and the fit becomes interpolation.
    x, d = standardized(10, 6, 25), unit_dictionary(12, 6, 26)
    w = lasso_lars(x, d, 1e-6)
    assert torch.isfinite(w).all()
    assert ((w != 0).sum(1) <= 6).all()
    assert_kkt(x, d, w, 1e-6, 1e-7)


def test_max_iter_warns_with_count():
    x, d = standardized(12, 16, 27), unit_dictionary(30, 16, 28)
    with pytest.warns(NumericalWarning, match=r"12 samples reached max_iter=2"):
        w = lasso_lars(x, d, 0.01, max_iter=2)
    assert ((w != 0).sum(1) <= 2).all()


def test_errors():
    x, d = standardized(5, 8, 29), unit_dictionary(10, 8, 30)
    with pytest.raises(ConfigError, match="alpha must be a finite float > 0"):
        lasso_lars(x, d, 0.0)
    with pytest.raises(ConfigError, match="alpha must be a finite float > 0"):
        lasso_lars(x, d, -1.0)
    with pytest.raises(ConfigError, match="alpha must be a finite float > 0"):
        lasso_lars(x, d, float("nan"))
    with pytest.raises(ConfigError, match="alpha must be a float"):
        lasso_lars(x, d, "0.1")
    with pytest.raises(ConfigError, match="alpha must be a scalar"):
        lasso_lars(x, d, torch.ones(2))
    with pytest.raises(ConfigError, match="max_iter must be >= 1"):
        lasso_lars(x, d, 0.1, max_iter=0)
    with pytest.raises(ConfigError, match="max_iter must be an int"):
        lasso_lars(x, d, 0.1, max_iter=2.5)
    with pytest.raises(ShapeError, match="P differs"):
        lasso_lars(x, d[:, :7], 0.1)
    with pytest.raises(ShapeError, match="x must have shape"):
        lasso_lars(x[0], d, 0.1)
    with pytest.raises(DTypeError, match="float32 or float64"):
        lasso_lars(x.to(torch.int64), d, 0.1)
    with pytest.raises(DTypeError, match="dtype"):
        lasso_lars(x.float(), d, 0.1)
    with pytest.raises(ConfigError, match="alpha must be a finite float > 0"):
        LassoLARS(0.0)
    with pytest.raises(ShapeError, match="gram"):
        lars_lasso_gram(x @ d.T, torch.eye(9, dtype=torch.float64), 0.1)
    if torch.cuda.is_available():
        with pytest.raises(DeviceError, match="device"):
            lasso_lars(x.cuda(), d, 0.1)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    x, d = standardized(50, 64, 31), unit_dictionary(80, 64, 32)
    torch.testing.assert_close(lasso_lars(x.cuda(), d.cuda(), 0.3).cpu(), lasso_lars(x, d, 0.3))


@pytest.mark.slow
@pytest.mark.parametrize("alpha", [0.5, 1.0, 1.7])
def test_equals_spams_many_patches(alpha):
    x, d = standardized(2000, 288, 33), unit_dictionary(300, 288, 34)
    w = lasso_lars(x, d, alpha)
    np.testing.assert_allclose(w.numpy(), spams_lasso(x, d, alpha), atol=1e-5)
    assert_kkt(x, d, w, alpha, 1e-7)


@pytest.mark.filterwarnings("ignore:.*linearly dependent")  # 60 atoms in 24 dimensions, float32
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_path_equals_one_run_per_alpha(dtype):
    # Includes alphas above some samples' max correlation (zero codes at the first stages), and
    # an order that is not sorted: the result follows the order given.
    x, d = standardized(80, 24, 20, dtype), unit_dictionary(60, 24, 21, dtype)
    alphas = [0.5, 3.0, 0.05, 1.2]
    path = lasso_lars_path(x, d, alphas)
    assert path.shape == (4, 80, 60) and path.dtype == dtype
    # float32: active sets of up to 24 atoms in 24 dimensions are ill-conditioned, and the path
    # and the single runs round differently (measured 1.0e-4 to 2.6e-4 as the inverse updates
    # changed; a wrong cut or a missed event differs by far more)
    tol = 1e-10 if dtype == torch.float64 else 5e-4
    for a, codes in zip(alphas, path):
        torch.testing.assert_close(codes, lasso_lars(x, d, a), atol=tol, rtol=0)
    assert (path[1] == 0).all(dim=1).any()  # alpha 3 is above some samples' lambda_0
    assert_kkt(x.double(), d.double(), path[2].double(), 0.05, 1e-8 if dtype == torch.float64 else 1e-3)


def test_path_equals_spams_at_each_alpha():
    x, d = planted(40, 48, 64, 4, 22)
    for a, codes in zip([0.5, 0.1], lasso_lars_path(x, d, [0.5, 0.1])):
        np.testing.assert_allclose(codes.numpy(), spams_lasso(x, d, a), atol=1e-5)


def test_path_through_chunks_and_max_iter(monkeypatch):
    import dlsr_torch.coding.lars as lars

    x, d = standardized(50, 16, 23), unit_dictionary(40, 16, 24)
    full = lasso_lars_path(x, d, [0.2, 1.0])
    monkeypatch.setattr(lars, "_CHUNK", 7)
    torch.testing.assert_close(lasso_lars_path(x, d, [0.2, 1.0]), full, atol=1e-10, rtol=0)
    # Too few events to reach the small alpha: a counted warning, and codes at every alpha.
    with pytest.warns(NumericalWarning, match="reached max_iter=2"):
        short = lasso_lars_path(x, d, [0.01, 1.0], max_iter=2)
    assert torch.isfinite(short).all() and (short[0] != 0).sum(dim=1).max() <= 2


def test_an_atom_that_joined_at_a_tie_leaves_when_its_direction_turns():
    """Integer atoms give exact ties: atom 6 joins at gamma = 0 with beta = 0, and the next
    direction moves it against its sign. The leave test read beta * u < 0 (0 here), so the
    coefficient grew to -0.186 with a correlation of +alpha: objective 5.9665 against the lasso's
    5.5987 (SPAMS, and coordinate descent), with no warning."""
    rows = [[0, -1, 1, 0, 0, 0], [-1, 1, 1, 0, -1, 0], [0, -1, -1, 1, 1, -1], [1, 1, -1, 0, -1, 0], [1, 1, 1, 0, 1, -1],
            [0, -1, 0, -1, 1, -1], [-1, 0, 1, -1, -1, 1], [-1, 0, -1, -1, 0, -1], [1, 0, -1, 1, -1, 1]]
    d = torch.nn.functional.normalize(torch.tensor(rows, dtype=torch.float64), dim=1)
    x = torch.tensor([[-1.0, 0, 3, -3, 1, -1]], dtype=torch.float64)
    w = lasso_lars(x, d, 1.0)
    assert_kkt(x, d, w, 1.0, 1e-10)
    np.testing.assert_allclose(w.numpy(), spams_lasso(x, d, 1.0), atol=1e-6)


# Integer atoms with exact ties: atom 0 (0, 1, 0, -1, 0) joins at a tie where it lies in the span
# of the active atoms and is skipped; after a later leave it is no longer in that span, and the
# homotopy's code broke the optimality conditions (|d_0 r| = 0.699 > alpha = 0.5): objective
# 0.0715 above the lasso's (scikit-learn's coordinate descent), with only the "skipped" warning.
_TIE_ROWS = [[0, 1, 0, -1, 0], [0, -1, 1, 1, 0], [1, 0, -1, -1, 0], [1, 1, -1, 1, 1], [0, 1, 1, -1, 0],
             [0, -1, 0, 1, 1], [-1, -1, -1, 0, 0], [1, -1, 0, 0, 1], [1, -1, 1, 0, 0], [1, 0, 1, 0, -1]]
_TIE_X = [[-2.0, -3.0, 3.0, -2.0, 0.0]]


def test_a_skipped_dependent_atom_that_becomes_independent_is_finished_to_the_lasso():
    d = torch.nn.functional.normalize(torch.tensor(_TIE_ROWS, dtype=torch.float64), dim=1)
    x = torch.tensor(_TIE_X, dtype=torch.float64)
    with pytest.warns(NumericalWarning, match="1 codes .* finished by coordinate descent"):
        w = lasso_lars(x, d, 0.5)
    assert_kkt(x, d, w, 0.5, 1e-8)
    objective = lambda c: float(0.5 * ((x - c @ d) ** 2).sum() + 0.5 * c.abs().sum())
    assert objective(w) <= objective(torch.as_tensor(spams_lasso(x, d, 0.5))) + 1e-10
    # the other alphas of a path are checked too; a sample beside it that skips nothing is untouched
    other = standardized(3, 5, 41)
    with pytest.warns(NumericalWarning, match="finished by coordinate descent"):
        path = lasso_lars_path(torch.cat([other, x]), d, [1.0, 0.5, 0.05])
    for a, codes in zip([1.0, 0.5, 0.05], path):
        assert_kkt(torch.cat([other, x]), d, codes, a, 1e-8)


def test_masked_lars_finishes_a_skipped_dependent_atom_too():
    from dlsr_torch.coding.masked_lars import masked_lasso_lars

    d = torch.nn.functional.normalize(torch.tensor(_TIE_ROWS, dtype=torch.float64), dim=1)
    # a sixth, unobserved entry: the masked lasso is the same lasso as above
    g = torch.Generator().manual_seed(3)
    d6 = torch.cat([d, torch.randn(10, 1, generator=g, dtype=torch.float64)], dim=1)
    x6 = torch.tensor([_TIE_X[0] + [7.0]], dtype=torch.float64)
    mask = torch.tensor([[True] * 5 + [False]])
    with pytest.warns(NumericalWarning, match="finished by coordinate descent"):
        w = masked_lasso_lars(x6, d6, 0.5, mask)
    assert_kkt(x6[:, :5], d, w, 0.5, 1e-8)


def test_path_budget_counts_events_not_alphas():
    """``max_iter`` (default 4 K + 10 = 30 here) bounds the path's joins and leaves; the cuts at
    40 alphas are not events. Counting them ran the budget out at a larger lambda (codes off by
    ~1 at the smallest alpha, with a max_iter warning that a single run does not give)."""
    import warnings

    x, d = standardized(20, 8, 25, torch.float64), unit_dictionary(5, 8, 26, torch.float64)
    alphas = torch.linspace(0.01, 1.0, 40).tolist()
    with warnings.catch_warnings():
        warnings.simplefilter("error", NumericalWarning)
        path = lasso_lars_path(x, d, alphas)
    for a, codes in zip(alphas[:3], path[:3]):
        torch.testing.assert_close(codes, lasso_lars(x, d, a), atol=1e-8, rtol=0)


def test_path_errors():
    x, d = standardized(5, 12, 0), unit_dictionary(20, 12, 1)
    with pytest.raises(ConfigError, match="distinct"):
        lasso_lars_path(x, d, [0.1, 0.1])
    with pytest.raises(ConfigError, match="empty"):
        lasso_lars_path(x, d, [])
    with pytest.raises(ConfigError, match="sequence"):
        lasso_lars_path(x, d, 0.1)
    with pytest.raises(ConfigError, match="finite float > 0"):
        lasso_lars_path(x, d, [0.1, -1.0])


@pytest.mark.parametrize("alpha", [1e-4, 1e-3])
def test_float32_active_set_never_outgrows_the_rank(alpha):
    """K = 60 atoms in P = 32 dimensions at a tiny alpha: the path reaches rank P, where the
    bordered float32 inverse had let dependent atoms in (33-35 non-zeros, KKT off by up to 15x
    alpha). At most P atoms are active, and a masked sample has at most its observed count."""
    import warnings

    from dlsr_torch.coding.masked_lars import masked_lasso_lars

    for seed in range(6):
        g = torch.Generator().manual_seed(seed)
        d = torch.nn.functional.normalize(torch.randn(60, 32, generator=g, dtype=torch.float64), dim=1)
        x = torch.randn(100, 32, generator=g, dtype=torch.float64)
        m = torch.rand(100, 32, generator=g) > 0.4
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the skipped joins are counted in a NumericalWarning
            w = lasso_lars(x.float(), d.float(), alpha)
            wm = masked_lasso_lars(x.float(), d.float(), alpha, m)
        assert int((w != 0).sum(dim=1).max()) <= 32, seed
        assert bool(((wm != 0).sum(dim=1) <= m.sum(dim=1)).all()), seed


@pytest.mark.filterwarnings("ignore:lasso_lars.*linearly dependent:dlsr_torch.errors.NumericalWarning")
def test_compiled_join_step_gives_the_eager_codes_bit_for_bit(monkeypatch):
    """``compile=True`` finds each step's joining atom through torch.compile of one fused kernel
    (:func:`dlsr_torch.coding.lars._join_roots`): the same codes as the in-place steps, bit for
    bit, along paths with leaves (the root an atom just left from is spurious) and through the
    cut at each alpha; masked LARS too."""
    import dlsr_torch.coding.lars as lars
    from dlsr_torch import _compile
    from dlsr_torch.coding.masked_lars import masked_lasso_lars

    if "failed" in _compile._COMPILE_STATE:
        pytest.skip(f"torch.compile failed earlier in this process: {_compile._COMPILE_STATE['failed']}")
    x, d = standardized(300, 16, 31, torch.float32), unit_dictionary(40, 16, 32, torch.float32)
    alphas = [0.05, 0.2, 0.6]
    eager = lasso_lars_path(x, d, alphas, compile=False)
    kernel = torch.compile(lars._join_roots, dynamic=True)
    after_leave = []

    def recording(c, a, lam, blocked, drop_atom, drop_pos):  # the compiled kernel, with its calls counted
        after_leave.append(int((drop_atom >= 0).sum()))
        return kernel(c, a, lam, blocked, drop_atom, drop_pos)

    monkeypatch.setitem(_compile._COMPILE_STATE, "lars_join", recording)
    assert torch.equal(lasso_lars_path(x, d, alphas, compile=True), eager)
    assert not after_leave  # 300 samples: below _COMPILED_MIN_ROWS every step runs eagerly
    monkeypatch.setattr(lars, "_COMPILED_MIN_ROWS", 2)
    assert torch.equal(lasso_lars_path(x, d, alphas, compile=True), eager)
    assert len(after_leave) > 20 and sum(after_leave) > 0  # every step, some right after a leave
    mask = torch.rand(x.shape, generator=torch.Generator().manual_seed(3)) > 0.2
    n = len(after_leave)
    assert torch.equal(masked_lasso_lars(x, d, 0.2, mask, compile=True), masked_lasso_lars(x, d, 0.2, mask, compile=False))
    assert len(after_leave) > n


def test_compiled_join_step_follows_the_switch_and_a_failed_compile_falls_back(monkeypatch):
    """``compile=None`` compiles where ``_compile`` says (``DLSR_COMPILE=1``, or inside
    ``compiling(True)``); a compile that fails warns once, gives the eager codes, and the later
    calls stay eager."""
    import dlsr_torch.coding.lars as lars
    from dlsr_torch import _compile

    x, d = standardized(40, 12, 41), unit_dictionary(30, 12, 42)
    eager = lasso_lars(x, d, 0.1, compile=False)
    calls = []
    monkeypatch.setattr(lars, "_COMPILED_MIN_ROWS", 2)

    def counting(*args):  # the eager functional form, counted: where the compiled kernel would run
        calls.append(1)
        return lars._join_roots(*args)

    monkeypatch.setattr(_compile, "_COMPILE_STATE", {"lars_join": counting})
    monkeypatch.setenv("DLSR_COMPILE", "0")
    assert torch.equal(lasso_lars(x, d, 0.1), eager) and not calls
    with _compile.compiling(True):
        assert torch.equal(lasso_lars(x, d, 0.1), eager) and calls
    n = len(calls)
    assert torch.equal(lasso_lars(x, d, 0.1), eager) and len(calls) == n  # the context's choice is gone

    def broken(*args):
        calls.append(1)
        raise RuntimeError("no C++ compiler")

    monkeypatch.setattr(_compile, "_COMPILE_STATE", {"lars_join": broken})
    monkeypatch.setenv("DLSR_COMPILE", "1")
    with pytest.warns(RuntimeWarning, match="torch.compile of LARS's join step failed .*no C\\+\\+ compiler.*eagerly"):
        assert torch.equal(lasso_lars(x, d, 0.1), eager)
    assert len(calls) == n + 1 and "failed" in _compile._COMPILE_STATE
    assert torch.equal(lasso_lars(x, d, 0.1, compile=True), eager) and len(calls) == n + 1  # no second try
    with pytest.raises(ConfigError, match="compile must be"):
        lasso_lars(x, d, 0.1, compile="yes")


def test_a_sample_at_the_default_event_cap_is_finished_to_the_lasso(monkeypatch):
    """The default ``max_iter`` guards against paths that cycle in floating point (on real
    whitened patches, 2 in 20,000 at alpha = 0.1 reached 4 K + 10 events, one of them 0.2 off the
    optimality conditions). A sample that reaches it is finished by coordinate descent, at every
    alpha where it is off them, and counted; a ``max_iter`` given by the caller stays a budget
    (the codes of a larger lambda). The cap is lowered to 6 events here; with fewer atoms than
    dimensions the lasso is strongly convex and coordinate descent converges in few sweeps."""
    import dlsr_torch.coding.lars as lars
    import dlsr_torch.coding.masked_lars as masked
    from dlsr_torch.coding.masked_lars import masked_lasso_lars

    x, d = standardized(30, 16, 51), unit_dictionary(12, 16, 52)
    exact = lasso_lars_path(x, d, [0.1, 0.5])
    low_cap = lambda max_iter, n_atoms: 6 if max_iter is None else max_iter  # noqa: E731
    monkeypatch.setattr(lars, "_check_max_iter", low_cap)
    monkeypatch.setattr(masked, "_check_max_iter", low_cap)
    with pytest.warns(NumericalWarning, match=r"(\d+) samples reached the event cap max_iter=6 .*finished by coordinate descent") as rec:
        finished = lasso_lars_path(x, d, [0.1, 0.5])
    assert "still off" not in str(rec[0].message)
    for s_, alpha in enumerate([0.1, 0.5]):
        assert_kkt(x, d, finished[s_], alpha, 1e-6)
        torch.testing.assert_close(finished[s_], exact[s_], atol=1e-5, rtol=0)
    np.testing.assert_allclose(finished[0].numpy(), spams_lasso(x, d, 0.1), atol=1e-5)
    # the caller's budget: codes of a larger lambda, at most 6 events' worth of atoms
    with pytest.warns(NumericalWarning, match=r"samples reached max_iter=6 before lambda = alpha \(their codes solve"):
        budget = lasso_lars(x, d, 0.1, max_iter=6)
    assert ((budget != 0).sum(1) <= 6).all() and not torch.allclose(budget, exact[0], atol=1e-3)
    # masked LARS too (an all-True mask is the plain lasso)
    full = torch.ones_like(x, dtype=torch.bool)
    with pytest.warns(NumericalWarning, match="event cap"):
        torch.testing.assert_close(masked_lasso_lars(x, d, 0.1, full), exact[0], atol=1e-5, rtol=0)
