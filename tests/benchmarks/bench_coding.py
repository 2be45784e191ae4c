"""Benchmark: sparse coding throughput on real whitened Cornell patches, against SPAMS and sklearn.

Patches per second of our OMP (γ = 1, 5, 10; plain OMP and the ORMP rule SPAMS uses), LARS-lasso
(two α, if ``dlsr_torch.coding.lasso_lars`` imports), soft threshold (τ = 0.5) and k-means
triangle, and of ``spams.omp`` / ``spams.lasso`` (numThreads=2) and scikit-learn's
``sparse_encode`` (run on a subset and scaled), all in the same run on the same patches; plus the
soft threshold's GFLOP/s against a plain ``x @ D.T`` of the same shape.

Patches are built here, independent of the library's data code: for each real Cornell image,
8 channels (R, G, B, gray, depth, and the unit normal of the depth surface from ``np.gradient``),
random 6×6×8 patches (P = 288) within ±9 px of the positive rectangles' centres (NaN rectangles
skipped), standardized per channel, then ZCA-whitened with ε = 0.1 added to the eigenvalues of
the covariance of the standardized data (Coates & Ng's regulariser). The dictionary is K = 300
random whitened patches normalised to unit norm.

    python tests/benchmarks/bench_coding.py           # full run (50,000 patches), writes BENCHMARKS.md
    python tests/benchmarks/bench_coding.py --quick   # smoke run, prints only
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import cv2
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from dlsr_torch.coding import kmeans_triangle, omp, soft_threshold  # noqa: E402
from tests.benchmarks._report import markdown_table, write_section  # noqa: E402
from tests.conftest import cornell_path  # noqa: E402

SECTION = "core: sparse coding throughput"
SIDE, CHANNELS, K = 6, 8, 300
ZCA_EPS = 0.1  # on standardized data, as in Coates & Ng's whitening


def image_channels(png: Path, tiff: Path) -> np.ndarray:
    """(8, H, W) float32: R, G, B, gray, depth, normal x, y, z."""
    bgr = cv2.imread(str(png), cv2.IMREAD_COLOR)
    depth = cv2.imread(str(tiff), cv2.IMREAD_UNCHANGED).astype(np.float32)
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
    gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.float32) / 255.0
    gy, gx = np.gradient(depth)
    normal = np.stack([-gx, -gy, np.full_like(depth, 1e-3)])  # depth in metres, ~1 mm pixels
    normal /= np.linalg.norm(normal, axis=0, keepdims=True)
    return np.concatenate([rgb.transpose(2, 0, 1), gray[None], depth[None], normal]).astype(np.float32)


def rectangle_centres(path: Path) -> np.ndarray:
    corners = np.loadtxt(path).reshape(-1, 4, 2)
    corners = corners[~np.isnan(corners).any(axis=(1, 2))]
    return corners.mean(axis=1)


def cornell_patches(root: Path, n_patches: int, rng: np.random.Generator) -> np.ndarray:
    """(N, 288) float64 raw patches around the positive rectangles' centres."""
    images = sorted(root.glob("*/pcd*r.png"))
    if not images:
        raise SystemExit(f"no Cornell images under {root}")
    per_image = int(np.ceil(n_patches / len(images)))
    out = []
    for png in images:
        stem = png.name[: -len("r.png")]
        channels = image_channels(png, png.with_name(stem + "d.tiff"))
        centres = rectangle_centres(png.with_name(stem + "cpos.txt"))
        if len(centres) == 0:
            continue
        _, h, w = channels.shape
        pick = centres[rng.integers(0, len(centres), per_image)]
        cx = np.clip(np.round(pick[:, 0] + rng.integers(-9, 10, per_image)).astype(int), 0, w - SIDE)
        cy = np.clip(np.round(pick[:, 1] + rng.integers(-9, 10, per_image)).astype(int), 0, h - SIDE)
        for x0, y0 in zip(cx, cy):
            out.append(channels[:, y0 : y0 + SIDE, x0 : x0 + SIDE].reshape(-1))
    patches = np.stack(out)[:n_patches].astype(np.float64)
    return patches


def whiten(patches: np.ndarray) -> np.ndarray:
    """Standardize per channel, then ZCA with ε = 0.1."""
    per_channel = patches.reshape(len(patches), CHANNELS, SIDE * SIDE)
    mean = per_channel.mean(axis=(0, 2), keepdims=True)
    std = per_channel.std(axis=(0, 2), keepdims=True) + 1e-8
    x = ((per_channel - mean) / std).reshape(len(patches), -1)
    x -= x.mean(axis=0)
    cov = x.T @ x / len(x)
    s, u = np.linalg.eigh(cov)
    zca = (u / np.sqrt(s + ZCA_EPS)) @ u.T
    return x @ zca


def timed(fn, repeats: int = 1) -> float:
    """Best wall time of ``repeats`` runs (after the caller's warm-up)."""
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small smoke run; does not write BENCHMARKS.md")
    parser.add_argument("--patches", type=int, default=50_000)
    parser.add_argument("--sklearn-patches", type=int, default=5_000)
    parser.add_argument("--alphas", type=float, nargs=2, default=[0.5, 0.1], help="two LARS/lasso α")
    args = parser.parse_args()
    torch.set_num_threads(2)
    n = 2_000 if args.quick else args.patches
    n_sk = 300 if args.quick else min(args.sklearn_patches, n)
    rng = np.random.default_rng(0)
    raw = cornell_patches(cornell_path(), n, rng)
    x64 = whiten(raw)
    atoms = x64[rng.choice(len(x64), K, replace=False)]
    atoms = atoms / np.linalg.norm(atoms, axis=1, keepdims=True)
    x = torch.from_numpy(x64).float()
    d = torch.from_numpy(atoms).float()
    n = len(x)
    xf, df = np.asfortranarray(x.numpy().T), np.asfortranarray(d.numpy().T)  # SPAMS: atoms as columns
    print(f"{n} whitened patches (P = {x.shape[1]}), K = {K}, float32, {torch.get_num_threads()} threads")

    try:
        import spams
    except ImportError:
        spams = None
    try:
        from sklearn.decomposition import sparse_encode
    except ImportError:
        sparse_encode = None
    try:
        from dlsr_torch.coding import lasso_lars
    except ImportError as err:
        lasso_lars = None
        print(f"LARS rows skipped: {err}")

    def sk_rate(**kw) -> float | None:
        if sparse_encode is None:
            return None
        xs, ds = x[:n_sk].numpy().astype(np.float64), d.numpy().astype(np.float64)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return n_sk / timed(lambda: sparse_encode(xs, ds, n_jobs=None, **kw))

    rows = []

    def add(name, ours, sp, sk):
        def fmt(v):
            return "—" if v is None else f"{v:,.0f}"

        def ratio(a, b):
            return "—" if a is None or b is None else f"{a / b:.2f}"

        rows.append([name, fmt(ours), fmt(sp), fmt(sk), ratio(ours, sp), ratio(ours, sk)])
        print(rows[-1])

    for gamma in (1, 5, 10):
        omp(x[:256], d, gamma, compile=False)  # warm-up
        ours = n / timed(lambda: omp(x, d, gamma, compile=False), 2)
        ours_ormp = n / timed(lambda: omp(x, d, gamma, selection="ormp", compile=False), 2)
        # compiled kernels (dlsr_torch._compile): built by the warm-up calls, outside the timing
        omp(x[:256], d, gamma, compile=True)
        omp(x[:256], d, gamma, selection="ormp", compile=True)
        ours_c = n / timed(lambda: omp(x, d, gamma, compile=True), 2)
        ours_ormp_c = n / timed(lambda: omp(x, d, gamma, selection="ormp", compile=True), 2)
        sp = n / timed(lambda: spams.omp(xf, df, L=gamma, numThreads=2)) if spams else None
        sk = sk_rate(algorithm="omp", n_nonzero_coefs=gamma)
        add(f"OMP γ = {gamma}", ours, sp, sk)
        add(f"OMP γ = {gamma}, selection='ormp' (SPAMS's rule)", ours_ormp, sp, None)
        add(f"OMP γ = {gamma}, compile=True", ours_c, sp, sk)
        add(f"OMP γ = {gamma}, selection='ormp', compile=True", ours_ormp_c, sp, None)
    for alpha in args.alphas:
        ours = ours_c = None
        if lasso_lars is not None:
            lasso_lars(x[:256], d, alpha, compile=False)
            ours = n / timed(lambda: lasso_lars(x, d, alpha, compile=False))
            # builds the compiled join step, outside the timing (steps of 512 samples or more use it)
            lasso_lars(x[:1024], d, alpha, compile=True)
            ours_c = n / timed(lambda: lasso_lars(x, d, alpha, compile=True))
        sp = n / timed(lambda: spams.lasso(xf, df, lambda1=alpha, mode=2, numThreads=2)) if spams else None
        sk = sk_rate(algorithm="lasso_lars", alpha=alpha)
        add(f"LARS-lasso α = {alpha}", ours, sp, sk)
        add(f"LARS-lasso α = {alpha}, compile=True", ours_c, sp, sk)
    soft_threshold(x[:256], d, 0.5)
    t_st = timed(lambda: soft_threshold(x, d, 0.5), 3)
    add("soft threshold τ = 0.5", n / t_st, None, sk_rate(algorithm="threshold", alpha=0.5))
    kmeans_triangle(x[:256], d)
    add("k-means triangle", n / timed(lambda: kmeans_triangle(x, d), 3), None, None)

    t_mm = timed(lambda: x @ d.T, 3)
    flops = 2.0 * n * x.shape[1] * K
    st_line = (
        f"Soft threshold: {flops / t_st / 1e9:.1f} GFLOP/s against {flops / t_mm / 1e9:.1f} GFLOP/s for a plain "
        f"`x @ D.T` of the same shape ({n} × {x.shape[1]} @ {x.shape[1]} × {K}, float32): "
        f"{t_mm / t_st:.0%} of the matmul rate (target ≥ 70 %)."
    )
    print(st_line)
    body = "\n\n".join(
        [
            f"{n:,} real Cornell patches (6×6×8, P = 288) around positive-rectangle centres, standardized per "
            f"channel and ZCA-whitened (ε = {ZCA_EPS} on standardized data); dictionary K = {K} random whitened "
            "patches, unit norm; float32 for ours and SPAMS, float64 for scikit-learn (its own default), "
            f"{torch.get_num_threads()} threads; scikit-learn timed on {n_sk:,} patches and scaled. "
            "Rates in patches/second.",
            markdown_table(["coder", "ours", "SPAMS", "scikit-learn", "ours/SPAMS", "ours/sklearn"], rows),
            "spams.omp selects by the largest residual decrease (ORMP, forward selection), scikit-learn "
            "and our default by the largest correlation (OMP); `selection='ormp'` computes SPAMS's codes. "
            "`compile=True`: OMP runs each chunk through torch.compile of its kernel (every step fused, "
            "`dlsr_torch._compile`; the same codes to float32 rounding), LARS each step's join search "
            "(one fused pass; the same codes bit for bit); built before the timing. The other rows are "
            "eager, the default of a single call unless `DLSR_COMPILE=1`; cross-validation and training "
            "runs over 8 images or more compile.",
            st_line,
        ]
    )
    write_section(SECTION, body, dry_run=args.quick)


if __name__ == "__main__":
    main()
