"""Batch-OMP against scikit-learn, SPAMS, the textbook loop, planted and limit cases."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from dlsr_torch.coding import OMP, omp, omp_gram
from dlsr_torch.errors import ConfigError, DeviceError, DTypeError, NumericalWarning, ShapeError
from tests._reference.omp_loop import omp_loop, planted_problem, random_problem


def test_smoke_shapes_and_sparsity():
    x, d = random_problem()
    codes = omp(x, d, 5)
    assert codes.shape == (40, 60) and codes.dtype == torch.float64
    assert int((codes != 0).sum(dim=1).max()) == 5
    assert torch.isfinite(codes).all()


@pytest.mark.parametrize("gamma", [1, 3, 8, 32])
def test_matches_reference_loop(gamma):
    x, d = random_problem()
    ref = omp_loop(x.numpy(), d.numpy(), gamma)
    np.testing.assert_allclose(omp(x, d, gamma).numpy(), ref, atol=1e-8)


@pytest.mark.parametrize("gamma", [1, 5, 10])
def test_matches_sklearn_orthogonal_mp_gram(gamma):
    linear_model = pytest.importorskip("sklearn.linear_model")
    x, d = random_problem(n=60, p=48, k=80, seed=1)
    gram, xy = (d @ d.T).numpy(), (x @ d.T).numpy().T
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ref = linear_model.orthogonal_mp_gram(gram, xy, n_nonzero_coefs=gamma).T
    np.testing.assert_allclose(omp(x, d, gamma).numpy(), ref, atol=1e-6)


def test_tol_matches_sklearn():
    linear_model = pytest.importorskip("sklearn.linear_model")
    x, d = random_problem(n=60, p=48, k=80, seed=2)
    tol = 15.0
    gram, xy = (d @ d.T).numpy(), (x @ d.T).numpy().T
    ref = linear_model.orthogonal_mp_gram(gram, xy, tol=tol, norms_squared=(x**2).sum(1).numpy()).T
    ours = omp(x, d, 48, tol=tol)
    np.testing.assert_allclose(ours.numpy(), ref, atol=1e-6)
    residual_sq = (x - ours @ d).square().sum(dim=1)
    assert (residual_sq <= tol + 1e-9).all()
    assert (ours != 0).sum(dim=1).min() < 48  # the tol stop did act


@pytest.mark.parametrize("gamma", [1, 5, 10])
def test_ormp_matches_spams_omp(gamma):
    # spams.omp selects by the largest residual decrease (ORMP / forward selection), not by the
    # largest correlation; selection="ormp" is that rule.
    spams = pytest.importorskip("spams")
    x, d = random_problem(n=60, p=48, k=80, seed=3)
    ref = spams.omp(np.asfortranarray(x.numpy().T), np.asfortranarray(d.numpy().T), L=gamma, numThreads=1)
    np.testing.assert_allclose(omp(x, d, gamma, selection="ormp").numpy(), ref.toarray().T, atol=1e-6)
    gram_form = omp_gram(x @ d.T, d @ d.T, gamma, selection="ormp")
    np.testing.assert_allclose(gram_form.numpy(), ref.toarray().T, atol=1e-6)


def test_omp_and_spams_agree_on_first_atom_only():
    spams = pytest.importorskip("spams")
    x, d = random_problem(n=60, p=48, k=80, seed=3)
    ref = spams.omp(np.asfortranarray(x.numpy().T), np.asfortranarray(d.numpy().T), L=1, numThreads=1)
    np.testing.assert_allclose(omp(x, d, 1).numpy(), ref.toarray().T, atol=1e-10)


def test_planted_code_is_recovered_exactly():
    x, d, w = planted_problem(n=50, p=64, k=100, gamma=3)
    codes = omp(x, d, 3)
    torch.testing.assert_close(codes, w, atol=1e-10, rtol=0)


def test_planted_against_sklearn_and_spams():
    linear_model = pytest.importorskip("sklearn.linear_model")
    spams = pytest.importorskip("spams")
    x, d, w = planted_problem(n=50, p=64, k=100, gamma=3, seed=4)
    ours = omp(x, d, 3).numpy()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        sk = linear_model.orthogonal_mp_gram((d @ d.T).numpy(), (x @ d.T).numpy().T, n_nonzero_coefs=3).T
    sp = spams.omp(np.asfortranarray(x.numpy().T), np.asfortranarray(d.numpy().T), L=3, numThreads=1).toarray().T
    np.testing.assert_allclose(ours, w.numpy(), atol=1e-10)
    np.testing.assert_allclose(ours, sk, atol=1e-6)
    np.testing.assert_allclose(ours, sp, atol=1e-6)
    np.testing.assert_allclose(omp(x, d, 3, selection="ormp").numpy(), sp, atol=1e-6)


@pytest.mark.parametrize("selection", ["omp", "ormp"])
def test_as_many_atoms_as_dimensions_is_least_squares(selection):
    x, d = random_problem(n=20, p=16, k=24, seed=5)
    codes = omp(x, d, 16, selection=selection)
    torch.testing.assert_close(codes @ d, x, atol=1e-9, rtol=0)
    # On the chosen support the coefficients are the least-squares solution.
    for n in range(3):
        support = codes[n].nonzero().squeeze(1)
        ls = torch.linalg.lstsq(d[support].T, x[n].unsqueeze(1)).solution.squeeze(1)
        torch.testing.assert_close(codes[n, support], ls, atol=1e-8, rtol=0)


def test_zero_sample_gets_zero_code():
    x, d = random_problem(n=5)
    x[2] = 0
    codes = omp(x, d, 4)
    assert (codes[2] == 0).all() and (codes[0] != 0).sum() == 4


def test_dependent_atom_warns_and_stays_finite():
    # d2 lies 1e-9 away from d1: picking both would need coefficients ~1e9.
    d = torch.tensor([[1.0, 0.0, 0.0], [1.0, 1e-9, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    d = torch.nn.functional.normalize(d, dim=1)
    x = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 2.0]], dtype=torch.float64)
    with pytest.warns(NumericalWarning, match="1 of 2 samples"):
        codes = omp(x, d, 2)
    assert torch.isfinite(codes).all()
    assert (codes[0] != 0).sum() == 1


def test_chunking_does_not_change_codes():
    x, d = random_problem(n=37)
    torch.testing.assert_close(omp(x, d, 6, chunk_size=5), omp(x, d, 6), atol=1e-12, rtol=0)


def test_omp_gram_equals_omp():
    x, d = random_problem()
    torch.testing.assert_close(omp_gram(x @ d.T, d @ d.T, 6), omp(x, d, 6), atol=1e-12, rtol=0)
    norms = x.square().sum(1)
    torch.testing.assert_close(
        omp_gram(x @ d.T, d @ d.T, 20, norms, tol=10.0), omp(x, d, 20, tol=10.0), atol=1e-12, rtol=0
    )


def test_module_equals_function():
    x, d = random_problem()
    module = OMP(4, chunk_size=7)
    torch.testing.assert_close(module(x, d), omp(x, d, 4))
    assert "n_nonzero_coefs=4" in repr(module)
    torch.testing.assert_close(OMP(4, selection="ormp")(x, d), omp(x, d, 4, selection="ormp"))


def _check_compiled_equals_eager(dtype, tol, selection):
    from dlsr_torch import _compile

    if "failed" in _compile._COMPILE_STATE:
        pytest.skip(f"torch.compile failed earlier in this process: {_compile._COMPILE_STATE['failed']}")
    x, d = random_problem(n=41, p=48, k=80, seed=2)
    xs, ds = x.to(dtype), d.to(dtype)
    eager = omp(xs, ds, 6, tol=tol, chunk_size=20, selection=selection, compile=False)
    got = omp(xs, ds, 6, tol=tol, chunk_size=20, selection=selection, compile=True)
    assert "failed" not in _compile._COMPILE_STATE, _compile._COMPILE_STATE.get("failed")
    assert got.dtype == dtype and ((got != 0) == (eager != 0)).all()
    atol = 1e-12 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(got, eager, atol=atol, rtol=0)
    norms = xs.square().sum(1) if tol is not None else None
    torch.testing.assert_close(omp_gram(xs @ ds.T, ds @ ds.T, 6, norms, tol=tol, selection=selection, compile=True), eager, atol=atol, rtol=0)


def test_compiled_equals_eager():
    """``compile=True`` (torch.compile of the kernel's export form) gives the eager codes: the same
    atoms, coefficients to float32 rounding, over chunks of 20 rows and a last one of 1 (run
    eagerly); :func:`omp_gram` as well. One compiled graph: the other variants are slow."""
    _check_compiled_equals_eager(torch.float32, None, "omp")


def test_compiled_row_max_keeps_the_first_of_tied_maxima():
    """The kernel's atom pick as torch.compile traces it (the smallest index equal to the row's
    maximum, :func:`dlsr_torch.coding.omp._row_max`) is ``max(dim=1)``'s: the same values and, on
    exact ties, the first index; a row with a NaN still gives an index inside the row."""
    from dlsr_torch import _compile
    from dlsr_torch.coding.omp import _row_max

    if "failed" in _compile._COMPILE_STATE:
        pytest.skip(f"torch.compile failed earlier in this process: {_compile._COMPILE_STATE['failed']}")
    score = torch.tensor([[1.0, 3.0, 3.0, 2.0, 0.0], [5.0, 5.0, 5.0, 5.0, 5.0], [0.0, -1.0, 0.0, 4.0, 4.0],
                          [-2.0, -3.0, -1.0, -1.0, -4.0]])
    score = torch.cat([score, torch.rand(60, 5)])
    score[-1, 2:] = score[-1, 1]  # a random row with a tie at its maximum
    traced = torch.compile(_row_max, dynamic=True)
    # float32 keys, negative entries and absolute values; float64's two reductions
    for rows, first in ((score, [1, 0, 3, 2]), (score.abs(), [1, 0, 3, 4]), (score.double(), [1, 0, 3, 2])):
        values, index = traced(rows)
        expected = rows.max(dim=1)
        assert index.tolist()[:4] == first
        assert torch.equal(index, expected.indices) and torch.equal(values, expected.values)
    assert torch.equal(_row_max(score)[1], expected.indices)  # eagerly: max itself
    with_nan = score[:3].clone()
    with_nan[0, 2] = float("nan")
    assert 0 <= int(traced(with_nan)[1][0]) < score.shape[1]


@pytest.mark.slow
@pytest.mark.parametrize("selection", ["omp", "ormp"])
@pytest.mark.parametrize("tol", [None, 5.0])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_compiled_equals_eager_in_every_variant(dtype, tol, selection):
    """As above for float64, ``tol`` and ORMP (each its own compiled graph, ~20 s each), and the
    dependent-atom count."""
    _check_compiled_equals_eager(dtype, tol, selection)
    dd = torch.nn.functional.normalize(torch.tensor([[1.0, 0.0, 0.0], [1.0, 1e-9, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64), dim=1)
    xd = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 2.0]], dtype=torch.float64)
    with pytest.warns(NumericalWarning, match="1 of 2 samples"):
        torch.testing.assert_close(omp(xd, dd, 2, compile=True, selection=selection), omp(xd, dd, 2, selection=selection))


@pytest.mark.slow
def test_compiled_kernels_build_once_for_every_dictionary_size_and_row_count(monkeypatch):
    """Batched OMP's and LARS's compiled kernels have every size symbolic: a sweep over dictionary
    sizes (Fig. 5) and chunks of any row count reuse one build each (a constant K cost one build
    of 38-55 s per size for the OMP kernel)."""
    from torch._dynamo.utils import counters

    from dlsr_torch import _compile
    from dlsr_torch.coding import lasso_lars

    monkeypatch.setattr(_compile, "_COMPILE_STATE", {})
    g = torch.Generator().manual_seed(0)
    for name, code in (("omp", lambda x, d: omp(x, d, 4, compile=True)), ("lars", lambda x, d: lasso_lars(x, d, 0.1, compile=True))):
        frames = []
        for k, n in ((40, 2100), (64, 2500), (40, 3000), (100, 2200)):
            d = torch.nn.functional.normalize(torch.randn(k, 24, generator=g, dtype=torch.float64), dim=1)
            x = torch.randn(n, 24, generator=g, dtype=torch.float64)
            code(x, d)
            frames.append(counters["frames"]["total"])
        assert frames[1:] == frames[:1] * 3, (name, frames)


def test_compile_default_follows_the_environment_and_failure_falls_back(monkeypatch):
    """``compile=None`` compiles only where ``DLSR_COMPILE=1`` says so; a compile that fails warns
    once and gives the eager codes, and later calls stay eager."""
    from dlsr_torch import _compile

    x, d = random_problem(n=9)
    eager = omp(x, d, 3, compile=False)
    calls = []

    def broken(*args):
        calls.append(1)
        raise RuntimeError("no C++ compiler")

    monkeypatch.setattr(_compile, "_COMPILE_STATE", {"omp_codes": broken})
    monkeypatch.delenv("DLSR_COMPILE", raising=False)
    torch.testing.assert_close(omp(x, d, 3), eager, atol=0, rtol=0)
    assert not calls  # unset: not compiled
    monkeypatch.setenv("DLSR_COMPILE", "1")
    with pytest.warns(RuntimeWarning, match="torch.compile of batched OMP failed .*no C\\+\\+ compiler.*eagerly"):
        torch.testing.assert_close(omp(x, d, 3, selection="ormp"), omp(x, d, 3, selection="ormp", compile=False), atol=0, rtol=0)
    assert len(calls) == 1 and "failed" in _compile._COMPILE_STATE
    torch.testing.assert_close(omp(x, d, 3, compile=True), eager, atol=0, rtol=0)
    assert len(calls) == 1  # no second try
    with pytest.raises(ConfigError, match="compile must be"):
        omp(x, d, 3, compile="yes")


def test_float32_agrees_with_float64():
    x, d = random_problem(n=50, p=64, k=100)
    c64 = omp(x, d, 5)
    c32 = omp(x.float(), d.float(), 5)
    assert c32.dtype == torch.float32
    assert ((c32 != 0) == (c64 != 0)).all()
    torch.testing.assert_close(c32.double(), c64, atol=1e-4, rtol=0)


def test_errors():
    x, d = random_problem()
    with pytest.raises(ShapeError, match=r"P differs \(32 vs 31\)"):
        omp(x, d[:, :31], 3)
    with pytest.raises(ShapeError, match="x must have shape"):
        omp(x[0], d, 3)
    with pytest.raises(ShapeError, match="dictionary must have shape"):
        omp(x, d.unsqueeze(0), 3)
    with pytest.raises(DTypeError, match="x must be float32 or float64"):
        omp(x.long(), d, 3)
    with pytest.raises(DTypeError, match="dictionary has dtype torch.float32"):
        omp(x, d.float(), 3)
    with pytest.raises(DeviceError, match="dictionary is on meta"):
        omp(x, d.to("meta"), 3)
    with pytest.raises(ConfigError, match="exceeds the number of atoms K = 60"):
        omp(x, d, 61)
    with pytest.raises(ConfigError, match="exceeds the patch length P = 32"):
        omp(x, d, 33)
    with pytest.raises(ConfigError, match="must be >= 1"):
        omp(x, d, 0)
    with pytest.raises(ConfigError, match="must be an int"):
        omp(x, d, 2.0)
    with pytest.raises(ConfigError, match="tol must be"):
        omp(x, d, 2, tol=-1.0)
    with pytest.raises(ConfigError, match="chunk_size"):
        omp(x, d, 2, chunk_size=0)
    with pytest.raises(ConfigError, match="selection must be"):
        omp(x, d, 2, selection="lars")
    with pytest.raises(TypeError, match="x must be a torch.Tensor"):
        omp(x.numpy(), d, 2)
    bad = x.clone()
    bad[3, 4] = float("nan")
    with pytest.raises(ValueError, match="x has 1 NaN/inf"):
        omp(bad, d, 2)
    with pytest.raises(ConfigError, match="tol needs norms_sq"):
        omp_gram(x @ d.T, d @ d.T, 2, tol=1.0)
    with pytest.raises(ShapeError, match="gram must be"):
        omp_gram(x @ d.T, (d @ d.T)[:50, :50], 2)
    with pytest.raises(ConfigError, match="positive int"):
        OMP(0)


def test_compiling_context_decides_for_calls_that_leave_it_to_the_library(monkeypatch):
    """Inside ``_compile.compiling(on)``, ``omp(compile=None)`` compiles exactly when ``on``,
    whatever ``DLSR_COMPILE`` says; an explicit ``compile=`` still wins; the setting before comes
    back after, and a failed compile keeps everything eager."""
    from dlsr_torch import _compile
    from dlsr_torch.coding.omp import _omp_codes

    x, d = random_problem(n=9)
    eager = omp(x, d, 3, compile=False)
    calls = []

    def recording(*args):  # stands in for the compiled kernel: the same codes, counted
        calls.append(1)
        return _omp_codes(*args)

    monkeypatch.setattr(_compile, "_COMPILE_STATE", {"omp_codes": recording})
    monkeypatch.setenv("DLSR_COMPILE", "0")
    with _compile.compiling(True):
        torch.testing.assert_close(omp(x, d, 3), eager, atol=1e-12, rtol=0)
        assert calls and _compile.default_compile(torch.device("cpu"))
        assert not _compile.default_compile(torch.device("meta"))  # CPU only
        n = len(calls)
        omp(x, d, 3, compile=False)
        assert len(calls) == n  # an explicit choice wins
        with _compile.compiling(False):
            omp(x, d, 3)
            assert len(calls) == n
        omp(x, d, 3)
        assert len(calls) > n  # the outer choice is back
    n = len(calls)
    omp(x, d, 3)
    assert len(calls) == n and not _compile.default_compile(torch.device("cpu"))  # DLSR_COMPILE=0 again
    monkeypatch.setattr(_compile, "_COMPILE_STATE", {"failed": "no compiler"})
    with _compile.compiling(True):
        assert not _compile.default_compile(torch.device("cpu"))


@pytest.mark.parametrize("tol", [None, 5.0])
def test_residual_kernel_equals_the_rank_one_kernel(tol):
    """The compiled path's kernel (residual correlations recomputed from the chosen atoms' Gram
    rows, no ``V`` rows) runs the rank-one kernel's steps: the same atoms, coefficients and
    dependent-atom count, on samples that stop early (a zero sample, one made of two atoms, the
    ``tol`` stop) and on a linearly dependent atom, eagerly in float64."""
    from dlsr_torch.coding.omp import _gram_rows, _omp_kernel, _omp_residual_kernel

    def both(x, d, gamma):
        alpha, gram, norms = x @ d.T, d @ d.T, x.square().sum(1)
        ref = _omp_kernel(alpha, _gram_rows(gram), gamma, norms_sq=norms, tol=tol, early_exit=False)[:3]
        return ref, _omp_residual_kernel(alpha, gram, gamma, norms_sq=norms, tol=tol)

    x, d = random_problem(n=40, p=24, k=50, seed=3)
    x[0] = 0.0
    x[1] = 1.5 * d[5] - 0.5 * d[9]  # two atoms: stops after them (‖x‖² < tol: at once)
    (index, coef, dep), (got_index, got_coef, got_dep) = both(x, d, 6)
    live = coef != 0  # a stopped step's index is its argmax's, with coefficient 0
    assert torch.equal(got_coef != 0, live) and torch.equal(got_index[live], index[live])
    torch.testing.assert_close(got_coef, coef, atol=1e-10, rtol=0)
    assert int(got_dep) == int(dep) == 0
    assert (got_coef[0] == 0).all()
    if tol is None:
        assert int(live[1].sum()) == 2 and bool(live[2:].all())
    else:
        assert not live[1].any() and int((live.sum(1) < 6).sum()) > 2
    codes = torch.zeros(40, 50, dtype=x.dtype).scatter_add_(1, got_index, got_coef)
    torch.testing.assert_close(codes, omp(x, d, 6, tol=tol, compile=False), atol=1e-10, rtol=0)
    if tol is not None:
        return
    # atom 1 lies 1e-9 from atom 0: the second step of sample 0 would need it
    dd = torch.nn.functional.normalize(torch.tensor([[1.0, 0.0, 0.0], [1.0, 1e-9, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64), dim=1)
    xd = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 2.0]], dtype=torch.float64)
    (index, coef, dep), (got_index, got_coef, got_dep) = both(xd, dd, 2)
    assert int(dep) == int(got_dep) == 1
    torch.testing.assert_close(got_coef, coef, atol=1e-12, rtol=0)
