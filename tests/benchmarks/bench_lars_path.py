"""Benchmark: one LARS homotopy for the nested CV's lambda grid, against one run per lambda.

The nested cross-validation of Table 1 codes every training patch at each lambda of its grid
(0.25, 0.5, 1.0) before choosing one on the inner folds. ``lasso_lars_path`` (and
``masked_lasso_lars_path``) follow each patch's path once, down to the smallest lambda, and cut
it exactly at every grid value; the reference is ``lasso_lars`` (``masked_lasso_lars``) run once
per lambda, in the same run, on the same patches. SPAMS (``spams.lasso``, one lambda per call)
is timed the same way when it imports.

Patches: real Cornell patches around positive-rectangle centres, standardized and ZCA-whitened
as in ``bench_coding.py``; the dictionary is K = 300 random whitened patches, unit norm. The
masked rows use the masks of real rectangle crops (``dlsr_torch.pipeline.labelled_crops``): the
padding band of a rectangle whose sides differ, and missing depth.

    python tests/benchmarks/bench_lars_path.py --threads 1     # writes BENCHMARKS.md
    python tests/benchmarks/bench_lars_path.py --quick         # smoke run, prints only
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from dlsr_torch.coding import lasso_lars, lasso_lars_path, masked_lasso_lars, masked_lasso_lars_path  # noqa: E402
from tests.benchmarks._report import markdown_table, write_section  # noqa: E402
from tests.benchmarks.bench_coding import K, cornell_patches, whiten  # noqa: E402
from tests.conftest import cornell_path  # noqa: E402

SECTION = "core: LARS path for the lambda grid"
GRID = (0.25, 0.5, 1.0)  # dlsr_torch.evaluation.recognition.CVGrid.alpha


def crop_patch_masks(root: Path, n: int, rng: np.random.Generator) -> torch.Tensor:
    """``(n, P)`` bool masks of 6x6 patches of real 24x24 rectangle crops, drawn at random."""
    from dlsr_torch.data import CornellDataset
    from dlsr_torch.patches import extract_patches
    from dlsr_torch.pipeline import labelled_crops

    ds = CornellDataset(root)
    crops, mask, _, _ = labelled_crops(ds[i] for i in range(min(len(ds), 20)))
    _, m = extract_patches(crops, mask, 6)
    m = m.reshape(-1, m.shape[-1])
    return m[torch.from_numpy(rng.choice(m.shape[0], n, replace=m.shape[0] < n))]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patches", type=int, default=8192)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="1,024 patches; does not write BENCHMARKS.md")
    ap.add_argument("--dry-run", action="store_true", help="print the section instead of writing it")
    ap.add_argument("--note", default="", help="a sentence on the run's conditions (e.g. other jobs on the machine)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    warnings.simplefilter("ignore")  # random-patch atoms: some join linearly dependent at small lambda
    n = 1024 if args.quick else args.patches
    rng = np.random.default_rng(0)
    x64 = whiten(cornell_patches(cornell_path(), n, rng))
    atoms = x64[rng.choice(len(x64), K, replace=False)]
    atoms = atoms / np.linalg.norm(atoms, axis=1, keepdims=True)
    x, d = torch.from_numpy(x64).float(), torch.from_numpy(atoms).float()
    m = crop_patch_masks(cornell_path(), x.shape[0], rng)
    n = x.shape[0]
    try:
        import spams
    except ImportError:
        spams = None

    def timed(fn):
        t = time.perf_counter()
        out = fn()
        return out, time.perf_counter() - t

    rows, ratios, t_paths = [], {}, {}
    lasso_lars(x[:256], d, GRID[0], compile=False)  # warm-up
    lasso_lars(x[:1024], d, GRID[0], compile=True)  # builds the compiled join step (steps of 512 samples or more), untimed
    for name, one, path in (
        ("LARS-lasso", lambda a: lasso_lars(x, d, a, compile=False), lambda c: lasso_lars_path(x, d, GRID, compile=c)),
        ("masked LARS", lambda a: masked_lasso_lars(x, d, a, m, compile=False),
         lambda c: masked_lasso_lars_path(x, d, GRID, m, compile=c)),
    ):
        sep, t_sep = timed(lambda: [one(a) for a in GRID])
        codes, t_path = timed(lambda: path(False))
        codes_c, t_path_c = timed(lambda: path(True))  # as cross-validation runs it (8 images or more)
        same = "the same codes" if torch.equal(codes_c, codes) else f"codes within {float((codes_c - codes).abs().max()):.1e}"
        diff = torch.stack([(s - c).abs().amax(dim=1) for s, c in zip(sep, codes)]).amax(dim=0)  # (N,)
        off = torch.nonzero(diff > 1e-3).flatten()
        ratios[name], t_paths[name] = t_sep / t_path, t_path
        note = ""
        if off.numel():
            # float32 roundoff can change a near-degenerate path (active sets of 100+ atoms); in
            # float64 the two must agree
            xs, ms = x[off].double(), m[off]
            fn = (lambda a: masked_lasso_lars(xs, d.double(), a, ms)) if "masked" in name else (lambda a: lasso_lars(xs, d.double(), a))
            pn = (lambda: masked_lasso_lars_path(xs, d.double(), GRID, ms)) if "masked" in name else (lambda: lasso_lars_path(xs, d.double(), GRID))
            d64 = max(float((fn(a) - c).abs().max()) for a, c in zip(GRID, pn()))
            note = f" ({off.numel()} patches above 1e-3; in float64 they agree to {d64:.0e})"
        rows.append([name, f"{n / t_sep:,.0f}", f"{n / t_path:,.0f}", f"{t_sep / t_path:.2f}", f"{float(diff.max()):.1e}{note}",
                     f"{n / t_path_c:,.0f} ({t_path / t_path_c:.2f}x the eager path's rate, {same})"])
        print(rows[-1], flush=True)
    # the masked coder before it sent fully observed patches to the shared Gram: every patch
    # through the per-sample Gram operator
    from dlsr_torch.coding.lars import _CHUNK, _run_chunks
    from dlsr_torch.coding.masked_lars import _MaskedGram

    x0 = torch.where(m, x, torch.zeros(()))
    _, t_all = timed(lambda: _run_chunks(x0 @ d.T, _MaskedGram(d, m.float()), list(GRID), 4 * K + 10, _CHUNK, "bench"))
    rows.append(["masked LARS, every patch through the per-sample Gram", "", f"{n / t_all:,.0f}", "", "", ""])
    print(rows[-1], flush=True)
    sp_line = (f" Sending the fully observed patches to the shared Gram makes the masked path {t_all / t_paths['masked LARS']:.2f}x "
               "faster than coding every patch with its own Gram operator.")
    if spams is not None:
        xf, df = np.asfortranarray(x.numpy().T), np.asfortranarray(d.numpy().T)
        _, t_sp = timed(lambda: [spams.lasso(xf, df, lambda1=a, mode=2, numThreads=args.threads) for a in GRID])
        sp_line += (f" SPAMS `spams.lasso` (mode 2, one call per lambda, {args.threads} threads): {n / t_sp:,.0f} patches/s "
                   f"for the grid; our LARS path's rate over SPAMS's: {t_sp / t_paths['LARS-lasso']:.2f}x.")
    frac = m.all(dim=1).double().mean().item(), (~m.any(dim=1)).double().mean().item()
    body = "\n\n".join([
        f"{n:,} real whitened Cornell patches (P = 288), K = {K} random whitened patches (unit norm), float32, "
        f"{args.threads} thread(s); lambda grid {list(GRID)} (the nested CV's). Masks of the masked rows from real 24x24 "
        f"rectangle crops: {frac[0]:.0%} of the patches fully observed, {frac[1]:.0%} not at all. Rates in patches/second "
        "for the whole grid.",
        markdown_table(["coder", "one run per lambda", "one path (lasso_lars_path)", "ratio", "max |codes diff|",
                        "one path, compile=True"], rows),
        f"One homotopy per patch codes the grid {ratios['LARS-lasso']:.2f}x faster than one LARS run per lambda "
        f"({ratios['masked LARS']:.2f}x for masked LARS), with the same codes up to float32 roundoff (the 'max |codes diff|' "
        "column). `compile=True` (each step's join search as one torch.compile kernel, built before the timing) is how "
        f"cross-validation over 8 images or more codes the grid; the other columns run eagerly.{sp_line}"
        + (f" {args.note}" if args.note else ""),
    ])
    if args.quick:
        print(body)
        return
    write_section(SECTION, body, dry_run=args.dry_run)


if __name__ == "__main__":
    main()
