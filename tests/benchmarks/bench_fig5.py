"""Fig. 5 of Trottier et al. (WACV 2017) on the real Cornell subset, written to BENCHMARKS.md:
NKM-N recognition accuracy (nested 5x5 CV) against the dictionary size d.

    python tests/benchmarks/bench_fig5.py [--split image] [--sizes 25,50,100,200,300,400] [--threads 1]

Runs `dlsr_torch.evaluation.tables.run_dictionary_size_sweep` (the code behind `dlsr-grasp fig5`)
with resumable per-size checkpoints under results/fig5/, then writes the table. The paper's
curve is not encoded here (only its d = 300 best cell, NKM-LARS 96.86 %, is known with
certainty: `dlsr_torch.evaluation.paper`), so the table has no reference column.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from tests.benchmarks._report import write_section  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "cornell"))
    ap.add_argument("--config", default=str(ROOT / "configs" / "recognition" / "nkm_n.yaml"))
    ap.add_argument("--split", default="image", choices=["image", "object"])
    ap.add_argument("--sizes", default="25,50,100,200,300,400")
    ap.add_argument("--out", default=str(ROOT / "results" / "fig5"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--dry-run", action="store_true", help="print the section instead of writing it")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    warnings.simplefilter("ignore")
    from dlsr_torch.data import CornellDataset
    from dlsr_torch.evaluation.tables import run_dictionary_size_sweep
    from dlsr_torch.pipeline import PipelineConfig

    ds = CornellDataset(args.data)
    config = PipelineConfig.from_yaml(args.config)
    res = run_dictionary_size_sweep(ds, config, [int(d) for d in args.sizes.split(",")], args.out, split=args.split)
    md = (Path(args.out) / f"fig5_{args.split}.md").read_text()
    best = max(res["points"], key=lambda p: p["accuracy_mean"])
    body = md + (
        f"\nBest: d = {best['n_components']} ({100 * best['accuracy_mean']:.2f} %). Grid searched on the inner folds as in "
        "Table 1 (C only: the natural coder keeps the learner's parameter). The paper's best Table 1 cell, for reference: "
        f"96.86 % (NKM-LARS, d = 300, 885 images). Config: `{Path(args.config).name}` (patch_norm {config.patch_norm}).\n"
    )
    write_section(f"recognition: Fig. 5, {args.split}-wise", body, dry_run=args.dry_run)


if __name__ == "__main__":
    main()
