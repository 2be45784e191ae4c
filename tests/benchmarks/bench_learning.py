"""Benchmark: wall time of dictionary learning on real whitened Cornell patches.

Normalized k-means (K=300) against scikit-learn's KMeans (n_init=1, same max_iter, same initial
centres), and ODL-1 (K=300) against SPAMS ``trainDL`` (mode=2, lambda1=alpha, numThreads=2,
same batch size and number of iterations) and scikit-learn's MiniBatchDictionaryLearning
(same alpha, batch size and number of steps).

Patches are built self-contained from ``../shared/cornell``: 8 channels (R, G, B, gray, depth,
three normals from ``np.gradient`` of depth), random 6x6 patches near the centres of the positive
rectangles, then :class:`ChannelStandardizer` and :class:`ZCAWhitening`.

    python tests/benchmarks/bench_learning.py            # full run, writes BENCHMARKS.md
    python tests/benchmarks/bench_learning.py --quick    # smoke run, prints only
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from dlsr_torch.coding import lasso_lars  # noqa: E402
from dlsr_torch.dictionaries import NormalizedKMeans, ODL1, kmeans_plusplus  # noqa: E402
from dlsr_torch.patches import ChannelStandardizer, ZCAWhitening  # noqa: E402
from tests.benchmarks._report import markdown_table, write_section  # noqa: E402

SECTION = "core: dictionary learning wall time"


def channels(stem: Path) -> np.ndarray:
    """(8, H, W) float32: R, G, B, gray in [0, 1], depth in metres, unit normals."""
    bgr = cv2.imread(str(stem) + "r.png", cv2.IMREAD_COLOR)
    depth = cv2.imread(str(stem) + "d.tiff", cv2.IMREAD_UNCHANGED).astype(np.float32)
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
    gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.float32) / 255.0
    dy, dx = np.gradient(depth)
    n = np.stack([-dx, -dy, np.ones_like(depth)])
    n /= np.linalg.norm(n, axis=0, keepdims=True)
    return np.concatenate([rgb.transpose(2, 0, 1), gray[None], depth[None], n]).astype(np.float32)


def centres(path: Path) -> np.ndarray:
    pts = np.loadtxt(path).reshape(-1, 4, 2)
    pts = pts[~np.isnan(pts).any(axis=(1, 2))]
    return pts.mean(axis=1)  # (M, 2) x, y


def cornell_patches(root: Path, n: int, seed: int = 0, p: int = 6, spread: int = 12) -> torch.Tensor:
    """``(n, 8*p*p)`` raw patches near positive-rectangle centres, in conv order."""
    rng = np.random.default_rng(seed)
    stems = sorted(f.with_name(f.name[:-8]) for f in root.glob("*/pcd*cpos.txt"))
    per = int(np.ceil(n / len(stems)))
    out = []
    for stem in stems:
        c = centres(Path(str(stem) + "cpos.txt"))
        if len(c) == 0:
            continue
        img = channels(stem)
        _, h, w = img.shape
        pick = c[rng.integers(0, len(c), per)]
        off = rng.integers(-spread, spread + 1, (per, 2))
        col = np.clip(np.round(pick[:, 0]).astype(int) + off[:, 0] - p // 2, 0, w - p)
        row = np.clip(np.round(pick[:, 1]).astype(int) + off[:, 1] - p // 2, 0, h - p)
        rr = row[:, None, None] + np.arange(p)[None, :, None]
        cc = col[:, None, None] + np.arange(p)[None, None, :]
        out.append(img[:, rr, cc].transpose(1, 0, 2, 3).reshape(per, -1))
    x = np.concatenate(out)[:n]
    return torch.from_numpy(x[rng.permutation(len(x))])


def whiten(x: torch.Tensor) -> torch.Tensor:
    st = ChannelStandardizer(8, 6).fit(x)
    z = st.transform(x)
    return ZCAWhitening(eps=0.1).fit(z.double()).transform(z.double()).float()


def timed(fn):
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small smoke run; does not write BENCHMARKS.md")
    ap.add_argument("--cornell", type=Path, default=ROOT.parent / "shared" / "cornell")
    ap.add_argument("--n", type=int, default=200_000)
    ap.add_argument("--k", type=int, default=300)
    ap.add_argument("--kmeans-iter", type=int, default=20)
    ap.add_argument("--odl-steps", type=int, default=200)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--alpha", type=float, default=0.1)
    args = ap.parse_args()
    if args.quick:
        args.n, args.k, args.kmeans_iter, args.odl_steps = 4000, 32, 3, 5
    torch.set_num_threads(2)
    t_prep, x = timed(lambda: whiten(cornell_patches(args.cornell, args.n)))
    xn = x.double().numpy()
    rows = []

    # --- normalized k-means vs scikit-learn KMeans, same initial centres --------------------
    init = kmeans_plusplus(x[: 10 * args.k], args.k, torch.Generator().manual_seed(0))
    t_ours, _ = timed(lambda: NormalizedKMeans(args.k, init=init, max_iter=args.kmeans_iter, tol=0.0).fit(x))
    from sklearn.cluster import KMeans

    km = KMeans(args.k, init=init.numpy(), n_init=1, max_iter=args.kmeans_iter, tol=0.0, algorithm="lloyd")
    t_sk, _ = timed(lambda: km.fit(x.numpy()))
    seen = args.n * args.kmeans_iter
    rows.append([f"NKM K={args.k}, {args.kmeans_iter} Lloyd passes", f"{t_ours:.2f}", f"{seen / t_ours:,.0f}", "sklearn KMeans (float32)", f"{t_sk:.2f}", f"{t_sk / t_ours:.2f}"])
    # A Lloyd pass is essentially one (N, P) @ (P, K) matmul: time it in the same run so a
    # loaded machine shows up as a slow matmul, not as learner overhead.
    t_mm = min(timed(lambda: x @ init.T)[0] for _ in range(3))
    rows.append([f"NKM K={args.k}, {args.kmeans_iter} Lloyd passes", f"{t_ours:.2f}", f"{seen / t_ours:,.0f}", f"{args.kmeans_iter} x plain (N, P) @ (P, K) matmul", f"{t_mm * args.kmeans_iter:.2f}", f"{t_mm * args.kmeans_iter / t_ours:.2f}"])
    t_pp, _ = timed(lambda: NormalizedKMeans(args.k, max_iter=args.kmeans_iter, tol=0.0).fit(x))
    rows.append([f"NKM K={args.k}, k-means++ on 10K + {args.kmeans_iter} passes", f"{t_pp:.2f}", f"{seen / t_pp:,.0f}", "-", "-", "-"])

    # --- ODL-1 vs SPAMS trainDL and scikit-learn MiniBatchDictionaryLearning ---------------
    n_odl = args.odl_steps * args.batch_size
    xo = x[:n_odl].double()
    d0 = xo[torch.randperm(n_odl, generator=torch.Generator().manual_seed(0))[: args.k]]
    t_code = [0.0]

    def lasso_timed(xb, d):  # ODL-1's own coder, timed: the learner's overhead is the rest
        t, out = timed(lambda: lasso_lars(xb, d, args.alpha))
        t_code[0] += t
        return out

    odl = ODL1(args.k, alpha=args.alpha, batch_size=args.batch_size, max_iter=1, shuffle=False, dict_init=d0, code_fn=lasso_timed)
    t_odl, _ = timed(lambda: odl.fit(xo))
    seen = n_odl
    refs = []
    try:
        import spams

        xf = np.asfortranarray(xo.numpy().T)
        df = np.asfortranarray(torch.nn.functional.normalize(d0, dim=1).numpy().T)
        t_sp, _ = timed(lambda: spams.trainDL(xf, D=df, lambda1=args.alpha, mode=2, numThreads=2, batchsize=args.batch_size, iter=args.odl_steps, verbose=False))
        refs.append(("SPAMS trainDL mode=2", t_sp))
    except ImportError:
        refs.append(("SPAMS (not installed)", float("nan")))
    from sklearn.decomposition import MiniBatchDictionaryLearning

    mb = MiniBatchDictionaryLearning(args.k, alpha=args.alpha, batch_size=args.batch_size, max_iter=1, fit_algorithm="lars", shuffle=False, dict_init=d0.numpy(), random_state=0)
    t_mb, _ = timed(lambda: mb.fit(xo.numpy()))
    refs.append(("sklearn MiniBatchDictionaryLearning (lars)", t_mb))
    for name, t_ref in refs:
        rows.append([f"ODL-1 K={args.k}, alpha={args.alpha}, {args.odl_steps} steps x {args.batch_size}", f"{t_odl:.2f}", f"{seen / t_odl:,.0f}", name, f"{t_ref:.2f}", f"{t_ref / t_odl:.2f}"])

    body = (
        f"{args.n:,} real whitened Cornell patches (P=288; built and whitened in {t_prep:.1f} s), "
        "float32 for k-means, float64 for ODL. Ratio = reference time / ours (> 1: ours faster). "
        f"ODL-1: {t_code[0]:.2f} s of its {t_odl:.2f} s in lasso_lars coding, "
        f"{t_odl - t_code[0]:.2f} s ({1e3 * (t_odl - t_code[0]) / args.odl_steps:.1f} ms/step) in the learner "
        "(statistics, Algorithm 2, re-draws).\n\n"
        + markdown_table(["ours", "time (s)", "samples/s", "reference", "ref time (s)", "ratio"], rows)
    )
    write_section(SECTION, body, dry_run=args.quick)


if __name__ == "__main__":
    main()
