"""Table 1 of Trottier et al. (WACV 2017) on the real Cornell subset, written to BENCHMARKS.md.

    python tests/benchmarks/bench_table1.py --split image [--only nkm_n,rp_n] [--folds 5 --inner-folds 5] [--threads 1]

Runs `dlsr_torch.evaluation.tables.run_recognition_table` (the code behind `dlsr-grasp table1`)
with resumable per-combination checkpoints under results/table1/, then writes the markdown
table with the paper's reference beside it. The paper reports 96.86 % for NKM-LARS on the full
885 images (its best); this subset has 80 images.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from tests.benchmarks._report import section_patch_norm, write_section  # noqa: E402
from dlsr_torch.cli import add_grid_arguments, grid_from_arguments  # noqa: E402
from dlsr_torch.evaluation.tables import patch_norm_suffix  # noqa: E402
from dlsr_torch.patches import PATCH_NORMS  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "cornell"))
    ap.add_argument("--configs", default=str(ROOT / "configs" / "recognition"))
    ap.add_argument("--only", help="comma-separated combinations (default: all 36)")
    ap.add_argument("--split", default="image", choices=["image", "object"])
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--inner-folds", type=int, default=5)
    ap.add_argument("--out", default=str(ROOT / "results" / "table1"))
    ap.add_argument("--threads", type=int, default=2, help="torch threads (1 for a background run beside other work)")
    ap.add_argument("--quick", action="store_true", help="2x2 folds, d = 32; no BENCHMARKS.md")
    ap.add_argument("--dry-run", action="store_true", help="print the section instead of writing it")
    ap.add_argument("--report-only", action="store_true", help="compute nothing: the table from the checkpoints (unfinished cells partial)")
    ap.add_argument("--note", default="", help="a sentence on the runs' conditions, appended to the section")
    ap.add_argument("--augment", default="",
                    help="comma-separated symmetry copies of the training crops (turn,mirror; PipelineConfig.augment): "
                         "checkpoints under <out>_<copies>, and a section of its own")
    ap.add_argument("--patch-norm", choices=PATCH_NORMS,
                    help="per-patch normalization before ZCA (PipelineConfig.patch_norm), replacing the configs' own (default: theirs); runs with one other than none get checkpoints under <out>_<mode> and a section of their own")
    add_grid_arguments(ap, "checkpoints under <out>_grid, and a section of its own: ")  # as `dlsr-grasp cv`
    ap.add_argument("--keep-measured", action="store_true",
                    help="cells with no finished fold in the checkpoints keep their value from this split's section of BENCHMARKS.md "
                         "(e.g. on a machine without the earlier runs' checkpoints); the note names them")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    warnings.simplefilter("ignore")
    from dlsr_torch.data import CornellDataset
    from dlsr_torch.evaluation.tables import (combination_label, load_table_configs, read_benchmark_tables,
                                              run_recognition_table, table_markdown)

    ds = CornellDataset(args.data)
    configs = load_table_configs(args.configs, only=args.only.split(",") if args.only else None)
    augment = [a for a in args.augment.split(",") if a]
    if augment:
        configs = {k: v.replace(augment=augment) for k, v in configs.items()}
        args.out += "_" + "_".join(configs[next(iter(configs))].augment)
    if args.patch_norm:
        configs = {k: v.replace(patch_norm=args.patch_norm) for k, v in configs.items()}
    args.patch_norm = section_patch_norm(configs.values())  # from here on: None for the paper's setting
    if args.patch_norm:
        args.out += "_" + args.patch_norm
    grid = grid_from_arguments(args)
    searched = [name for name in ("zca_eps", "augment") if getattr(grid, name)]
    if searched:
        args.out += "_grid"
    if args.quick:
        configs = {k: v.replace(n_components=32, max_train_patches=20_000) for k, v in configs.items()}
        args.folds, args.inner_folds, args.out = 2, 2, args.out + "_quick"
    if args.keep_measured and (augment or searched or args.patch_norm):
        raise SystemExit("--keep-measured keeps cells of the main Table 1 sections, not of the --augment, --patch-norm or --grid-* ones")
    table = run_recognition_table(ds, configs, args.out, split=args.split, n_folds=args.folds, n_inner_folds=args.inner_folds,
                                  grid=grid, stop_after=0 if args.report_only else None)
    kept = ""
    if args.keep_measured:
        earlier = read_benchmark_tables(ROOT / "BENCHMARKS.md").get(args.split)
        if earlier is None:
            raise SystemExit(f"--keep-measured: BENCHMARKS.md has no Table 1 {args.split}-wise section")
        carried = sorted(n for n, r in earlier["results"].items() if n in configs and not table["results"].get(n, {}).get("folds"))
        table["results"].update({n: earlier["results"][n] for n in carried})
        ran = [combination_label(configs[n].learner, configs[n].coder)  # Table 1's names: R-mLARS
               for n, r in sorted(table["results"].items()) if n not in carried and r.get("folds")]
        kept = (f" {'The cells other than ' + ', '.join(ran) + ' are' if ran else 'All cells are'} kept from this section as it was "
                "before this run (their runs' checkpoints were not on this machine; when they ran is in the note and the git "
                "history of BENCHMARKS.md).")
    md = table_markdown(table)
    n_done = sum(r["complete"] for r in table["results"].values())
    partial = [f"{n} ({len(r['folds'])} of {args.folds} outer folds)" for n, r in table["results"].items() if not r["complete"] and r.get("folds")]
    body = (
        md
        + f"\n{n_done} of the 36 combinations measured here. Grid searched on the inner folds: "
        + f"C in {table['grid']['C']}, LARS lambda in {table['grid']['alpha']}, OMP gamma in {table['grid']['n_nonzero_coefs']}, "
        + f"ST tau in {table['grid']['tau']} (natural coders keep the learner's own parameter). "
        + "Paper (full 885 images, image-wise): 96.86 % for NKM-LARS, its best combination. "
        + "Each inner fold's SVMs are fitted along the C grid from small to large, each L-BFGS run warm-started from "
        + "the previous C's solution (the same optimum and stopping rule, `fit_l2svm(init=)`); each learner's "
        + "dictionaries are learned once per outer fold and shared by its coders, and a combination's wall time "
        + "includes them."
        + (f" Every training crop (inner and outer folds) is used with its symmetry copies ({' and '.join(augment)}; "
           "`PipelineConfig.augment`, `dlsr_torch.crops.symmetry`): the 180-degree turn and the mirror image with the normals "
           "reflected, 4 crops per training rectangle with both; the test rectangles are scored as labelled. The paper trains "
           "on the labelled rectangles only, so the main Table 1 sections do too." if augment else "")
        + (_PATCH_NORM_TEXT[args.patch_norm].format(eps=configs[next(iter(configs))].patch_norm_eps) if args.patch_norm else "")
        + (" Beyond the paper, the inner folds also choose "
           + " and ".join(f"{name} in {table['grid'][name]}" for name in searched)
           + (" (every pair)" if len(searched) == 2 else "")
           + ": each setting learns its own standardization, ZCA and dictionary on the outer training part and is searched "
           "with every C and coder setting (`CVGrid`, `dlsr-grasp cv --grid-zca-eps / --grid-augment`); inner folds are "
           "scored on their labelled crops only, never on symmetry copies. The chosen settings per outer fold: "
           + "; ".join(f"{n}: " + ", ".join(_chosen_text(f["chosen"], searched) for f in r["folds"]) for n, r in sorted(table["results"].items()))
           + "." if searched else "")
        + (f" Partial cells (the run was stopped): {', '.join(partial)}." if partial else "")
        + (" Reported from the checkpoints of earlier runs of this script (same grid, folds and seed; their threads as "
           "on the machine line)." if args.report_only else "")
        + kept
        + (f" {args.note}" if args.note else "")
    )
    title = (f"recognition: Table 1, {args.split}-wise" + (", with symmetry copies" if augment else "")
             + patch_norm_suffix(args.patch_norm)
             + (", " + " and ".join("copies" if n == "augment" else n for n in searched) + " chosen on the inner folds" if searched else ""))
    write_section(title, body, dry_run=args.quick or args.dry_run)


_PATCH_NORM_TEXT = {
    "center": (" Every patch, after the per-channel standardization with the training statistics, has its own per-channel "
               "mean over its valid pixels removed before ZCA (`patch_norm: center`, `dlsr_torch.patches.normalize_patches`)."),
    "standardize": (" Every patch, after the per-channel standardization with the training statistics, is standardized on its "
                    "own, per channel over its valid pixels, before ZCA: its mean removed and divided by sqrt(variance + {eps:g}) "
                    "(`patch_norm: standardize`, `dlsr_torch.patches.normalize_patches`; the per-patch normalization of Coates, "
                    "Lee, Ng 2011, channel by channel). The main Table 1 sections use the training statistics only."),
}


def _chosen_text(chosen: dict, searched: list[str]) -> str:
    """One fold's chosen learning settings, e.g. ``zca_eps 0.01 / turn+mirror``."""
    parts = []
    for name in searched:
        v = chosen[name]
        parts.append(f"zca_eps {v:g}" if name == "zca_eps" else ("+".join(v) or "no copies"))
    return " / ".join(parts)


if __name__ == "__main__":
    main()
