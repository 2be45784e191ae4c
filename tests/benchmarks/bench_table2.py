"""Benchmark: Table 2 of Trottier et al. (WACV 2017), detection under the rectangle metric.

5-fold cross-validation (image-wise or object-wise) on the real Cornell images
(``../shared/cornell``): per fold, a model of the combination (``configs/recognition/<name>.yaml``,
with ``--random-negatives`` random non-grasps per training image) is trained on the training
images only, ``--hard-negatives`` mined non-grasps per training image are added
(:func:`dlsr_torch.detection.mining.fit_with_hard_negatives`, one round, SVM refit), and the
fast detector (paper grid: stride 10 px, sides 10..90 px, angles every 15 deg) finds the top-1
of every test image. Each run checkpoints per fold in ``results/table2/`` and resumes.

With ``--exact-band`` the fast detector codes the patches on the edge of each candidate's padding
band with the band masked (``FastDetector(exact_band=True)``), and with ``--min-spacing M`` it
codes every m-th position of lattices finer than ``M`` px (``FastDetector(min_spacing=M)``), and
with ``--learned-sizes`` it scores only the grid's ``(w, h)`` pairs that the fold's training grasps
have (``FastDetector(learned_sizes=True)``), and with ``--precision P`` it multiplies in ``P``
(``FastDetector(precision=P)``, e.g. ``bf16``), each in checkpoints and a section of their own. With ``--exact``
the exact detector (``ExactDetector``, every candidate cropped and scored, ~40 s per image) runs
instead of the fast one (with ``--learned-sizes`` too, if given). The models do not depend on the detector, so such a
run is compared image by image with the default detector's run, as far as its checkpoint went:
how often each is right, and how often their top-1s agree under the rectangle metric.
``--test-images N`` detects on the first N test images of each fold only (the same models): the
documented subset on which the exact detector of a slow combination is compared with the fast one.

Combinations coded by LARS would run the library's LARS solver at every map position
(2-4 M per image, ~2k patches/s): they are listed as not run.

    python tests/benchmarks/bench_table2.py --split image
    python tests/benchmarks/bench_table2.py --split object --only nkm_n
"""

from __future__ import annotations

import argparse
import re
import statistics
import sys
import time
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from dlsr_torch.data import CornellDataset  # noqa: E402
from dlsr_torch.detection.scorer import PRECISIONS  # noqa: E402
from dlsr_torch.evaluation.detection import detection_cross_validation  # noqa: E402
from dlsr_torch.evaluation.tables import combination_label, patch_norm_suffix  # noqa: E402
from dlsr_torch.patches import PATCH_NORMS  # noqa: E402
from dlsr_torch.pipeline import ROTATED_NEGATIVE_TURNS_DEG, PipelineConfig  # noqa: E402
from tests.benchmarks._report import markdown_table, read_section, section_patch_norm, write_section  # noqa: E402

SELECTED = ("nkm_n", "rp_n", "gsvq_st", "nkm_lars", "odl0_n")
PAPER = {"image": 89.40, "object": 88.79}
NOT_FAST = ("lars", "mlars", "momp")


def _ckpt(out: Path, name: str, split: str, prior: bool, det: int, pos: int, cons: int = 0, temp: float = 1.0, rot: int = 0,
          aug: tuple = ()) -> Path:
    """Checkpoint of one run: ``_noprior`` without the size prior, ``_det{N}`` with detector-mined
    negatives, ``_pos{N}`` with detector-mined positives, ``_rot{N}`` with N turned copies of each
    positive as negatives, ``_aug-turn-mirror`` with symmetry copies of the training crops,
    ``_c{N}`` with consensus over the best N (``_T{t}`` at a temperature other than 1)."""
    tail = f"_c{cons}" + (f"_T{temp:g}" if temp != 1.0 else "") if cons else ""
    return out / (f"{name}_{split}{'' if prior else '_noprior'}{f'_det{det}' if det else ''}{f'_pos{pos}' if pos else ''}"
                  f"{f'_rot{rot}' if rot else ''}{'_aug-' + '-'.join(aug) if aug else ''}{tail}.json")


def _cv_folds(ds, config, args, ckpt: Path, *, size_prior: float, detector_negatives: int, compute: bool,
              detector_positives: int = 0, consensus: int = 0, variant: bool = True) -> list[dict]:
    """The run's finished folds: computed (resuming from ``ckpt``), or with ``compute=False``
    only read back from ``ckpt`` (``stop_after=0``), whose settings must match the run's.
    ``variant``: the detector with ``--exact``, ``--exact-band``, ``--min-spacing`` and
    ``--learned-sizes`` as given, on the first ``--test-images`` test images of each fold
    (False: the default, fast, detector on all of them)."""
    kwargs = _detector_variant(args) if variant else {}
    detector = "exact" if variant and getattr(args, "exact", False) else "fast"
    return detection_cross_validation(
        ds, config, split=args.split, n_folds=args.folds, detector=detector, seed=0, checkpoint=ckpt, progress=compute,
        proposals=args.proposals if config.coder in NOT_FAST else 0,
        mine_top=args.mine_top if config.coder in NOT_FAST else 0,
        hard_negatives=args.hard_negatives, size_prior=size_prior, detector_negatives=detector_negatives,
        detector_positives=detector_positives, stop_after=None if compute else 0,
        consensus=consensus, consensus_temperature=args.consensus_temperature if consensus else 1.0,
        detector_kwargs=kwargs or None, max_test_images=(getattr(args, "test_images", 0) or None) if variant else None,
    )["folds"]


def _detector_variant(args) -> dict:
    """The detector's options other than its defaults (``--exact-band``, ``--min-spacing``,
    ``--learned-sizes``; with ``--exact`` only the last, which both detectors take)."""
    kwargs = {}
    if args.exact_band:
        kwargs["exact_band"] = True
    if args.min_spacing:
        kwargs["min_spacing"] = float(args.min_spacing)
    if args.learned_sizes:
        kwargs["learned_sizes"] = True
    if getattr(args, "precision", None):
        kwargs["precision"] = args.precision
    if getattr(args, "rescore", 0):
        kwargs["rescore_top"] = int(args.rescore)
    return kwargs


def _variant_suffix(args) -> str:
    """The checkpoint-name suffix of the detector variant ('' for the default detector)."""
    return (("_exact" if getattr(args, "exact", False) else "") + ("_band" if args.exact_band else "")
            + (f"_ms{args.min_spacing:g}" if args.min_spacing else "") + ("_learned" if args.learned_sizes else "")
            + (f"_{args.precision}" if getattr(args, "precision", None) else "")
            + (f"_rs{args.rescore}" if getattr(args, "rescore", 0) else "")
            + (f"_first{args.test_images}" if getattr(args, "test_images", 0) else ""))


def _exact_twin(args, ckpt: Path) -> tuple[argparse.Namespace, Path]:
    """The exact detector's run that a fast variant's run (``args``, checkpoint ``ckpt``) is
    compared with: the same models and sizes (``--learned-sizes`` is both detectors'), none of the
    fast detector's own options; its arguments and checkpoint."""
    twin = argparse.Namespace(**{**vars(args), "exact": True, "exact_band": False, "min_spacing": 0.0, "precision": None,
                                 "rescore": 0})
    return twin, ckpt.with_name(ckpt.name.replace(f"{_variant_suffix(args)}.json", f"{_variant_suffix(twin)}.json"))


def _variant_words(args) -> str:
    return " and ".join((["the exact detector"] if getattr(args, "exact", False) else []) + (["exact_band"] if args.exact_band else [])
                        + ([f"min_spacing {args.min_spacing:g} px"] if args.min_spacing else [])
                        + (["learned sizes"] if args.learned_sizes else [])
                        + ([f"precision {args.precision}"] if getattr(args, "precision", None) else [])
                        + ([f"its best {args.rescore} re-scored exactly"] if getattr(args, "rescore", 0) else []))


def _other_row(what: str, folds: list[dict], n_folds: int) -> list[str]:
    """The table row of a combination's other run (``what``), as far as its ``folds`` went."""
    a = [100 * f["accuracy"] for f in folds]
    return [f"{what} ({len(a)} of {n_folds} folds)", f"{statistics.fmean(a):.2f}", " ".join(f"{x:.1f}" for x in a), _score_top1(folds),
            f"{statistics.fmean(f['seconds_per_image'] for f in folds):.1f}", f"{sum(f['seconds'] for f in folds):.0f}"]


def _on_images(plain: list[dict], variant: list[dict]) -> list[dict]:
    """``plain``'s folds restricted to the test images that ``variant`` (a ``--test-images`` run)
    detected on in the same fold, their accuracies (consensus and highest score) recomputed on
    those images, and its seconds per image too where its record has each image's (checkpoints
    written since 2026-12-24 evening; older ones keep the whole fold's mean); folds the variant
    did not reach are left out. The wall seconds stay the whole fold's (training included)."""
    seen = {f["fold"]: {p["image_id"] for p in f["per_image"]} for f in variant}
    out = []
    for f in plain:
        if f["fold"] not in seen:
            continue
        per = [p for p in f["per_image"] if p["image_id"] in seen[f["fold"]]]
        g = {**f, "per_image": per, "n_test_images": len(per),
             "accuracy": sum(bool(p["success"]) for p in per) / max(len(per), 1)}
        if per and all("seconds" in p for p in per):
            g["seconds_per_image"] = sum(p["seconds"] for p in per) / len(per)
        if "accuracy_score_top1" in f:
            g["accuracy_score_top1"] = sum(bool(p.get("success_score_top1")) for p in per) / max(len(per), 1)
        out.append(g)
    return out


def _paired(variant: list[dict], plain: list[dict], words: str, plain_words: str = "the default detector") -> str:
    """Image by image, the top-1 of ``variant`` (the detector variant ``words``: ``--exact``,
    ``--exact-band``, ``--min-spacing``, ``--learned-sizes``) against ``plain`` (the default
    detector, ``plain_words``), over the folds both runs finished: how often each is right, and
    how often their two top-1s agree under the rectangle metric (where both runs recorded them)."""
    from dlsr_torch.geometry.metric import rectangle_metric_batch

    right, top1 = {}, {}
    for run, folds in (("variant", variant), ("plain", plain)):
        for f in folds:
            for p in f["per_image"]:
                right.setdefault((f["fold"], p["image_id"]), {})[run] = bool(p["success"])
                if p.get("top1") is not None:
                    top1.setdefault((f["fold"], p["image_id"]), {})[run] = torch.tensor(p["top1"], dtype=torch.float64)
    both = [r for r in right.values() if len(r) == 2]
    n_variant, n_plain = sum(r["variant"] for r in both), sum(r["plain"] for r in both)
    only_variant = sum(r["variant"] and not r["plain"] for r in both)
    only_plain = sum(r["plain"] and not r["variant"] for r in both)
    pairs = [t for t in top1.values() if len(t) == 2]
    agree = sum(bool(rectangle_metric_batch(t["variant"][None], t["plain"][None])[0]) for t in pairs)
    return (f"on the {len(both)} test images both runs detected on, top-1 right {n_variant} times with {words} and {n_plain} "
            f"with {plain_words}; right only with {words} on {only_variant}, only with {plain_words} on "
            f"{only_plain}; the two top-1s agree (rectangle metric, one against the other) on {agree} of {len(pairs)}")


def _models_compared(args) -> str:
    """Whether a detector variant's run and the default detector's run share their models. The
    random non-grasps are mined by the model's own crop scores (or the proposal model's, for a
    cascade), which the variant leaves alone; ``--detector-negatives`` mines with the fold's fast
    detector, the variant in one run and the default in the other, so the models differ."""
    if args.detector_negatives:
        return (f"not the same models: each run mined its {args.detector_negatives} detector negatives per training image "
                "with its own detector, so the difference is not the detector's alone")
    return "the same models (the detector takes no part in their training), so the difference is the detector's"


def _score_top1(folds: list[dict]) -> str:
    """Mean accuracy of the runs' highest-score top-1 (consensus runs record it), else empty."""
    if not folds or any("accuracy_score_top1" not in f for f in folds):
        return ""
    return f"{statistics.fmean(100 * f['accuracy_score_top1'] for f in folds):.2f}"


def _run_label(label: str) -> str:
    """A row's label without the "(k of n folds)" an other run's row carries, so that the row
    of a run that went further replaces the row of its earlier state."""
    return re.sub(r" \(\d+ of \d+ folds\)$", "", label)


def _keep_measured(rows: list[list], head: str, title: str) -> tuple[list[list], list[str]]:
    """Merge the rows of BENCHMARKS.md's section ``title`` into ``rows``: a row that this run
    could not fill ("not run", or absent because its checkpoint is missing or its combination is
    not in ``--only``) takes the section's value. The section must describe the same main run
    (the same paragraph ``head``), since the rows' labels are relative to it. Returns the merged
    rows and the kept rows' labels."""
    section = read_section(title)
    if section is None:
        raise SystemExit(f"--keep-measured: BENCHMARKS.md has no section {title!r}")
    if head not in section:
        raise SystemExit(f"--keep-measured: the section {title!r} describes another main run; run with its settings")
    lines = [ln for ln in section.splitlines() if ln.startswith("| ")]
    old = [[c.strip() for c in ln.strip().strip("|").split("|")] for ln in lines[1:]]  # skip the header
    old = [r for r in old if not set(r[0]) <= set("-") and r[1] != "not run"]
    measured = {_run_label(r[0]) for r in rows if r[1] != "not run"}
    keep = [r for r in old if _run_label(r[0]) not in measured]  # in the section's order
    keep_by_run = {_run_label(r[0]): r for r in keep}
    merged, used = [], set()

    def take(r: list) -> None:
        run = _run_label(r[0])
        if run in used:
            return
        used.add(run)
        merged.append(keep_by_run.get(run, r) if r[1] == "not run" else r)

    for r in rows:  # each combination's main row, then its other runs, kept ones after its own
        take(r)
        if "," not in r[0]:  # a combination's main row: its other runs kept from the section
            for o in keep:
                if o[0].startswith(r[0] + ", ") and _run_label(o[0]) not in {_run_label(x[0]) for x in rows}:
                    take(o)
    for o in keep:  # combinations this run did not compute at all (not in --only)
        take(o)
    return merged, [r[0] for r in merged if r in keep]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", default=str(ROOT.parent / "shared" / "cornell"))
    ap.add_argument("--split", default="image", choices=["image", "object"])
    ap.add_argument("--only", default=",".join(SELECTED), help="comma-separated combinations")
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--random-negatives", type=int, default=20)
    ap.add_argument("--hard-negatives", type=int, default=20)
    ap.add_argument("--detector-negatives", type=int, default=0, help="then the fold detector's N best false positives per training image")
    ap.add_argument("--detector-positives", type=int, default=0,
                    help="with --detector-negatives: also that detector's N best correct candidates per training image, as positives")
    ap.add_argument("--compare-positives", type=int, default=0,
                    help="also report, as other rows, the runs with N detector positives (as far as their checkpoints went)")
    ap.add_argument("--size-prior", type=float, default=1.0, help="weight of the (w, h) prior from the fold's training grasps")
    ap.add_argument("--consensus", type=int, default=0,
                    help="re-rank the best N candidates by expected rectangle-metric success (dlsr_torch.detection.consensus); "
                         "the same run also records its highest-score top-1")
    ap.add_argument("--consensus-temperature", type=float, default=1.0)
    ap.add_argument("--rotated-negatives", type=int, default=0,
                    help="per labelled grasp, this many copies turned by 90, 45, 135 deg as non-grasps (PipelineConfig.rotated_negatives)")
    ap.add_argument("--compare-rotated", type=int, default=0,
                    help="also report, as other rows, the runs with N turned negatives (as far as their checkpoints went)")
    ap.add_argument("--augment", default="",
                    help="comma-separated symmetry copies of every training crop (turn,mirror; PipelineConfig.augment)")
    ap.add_argument("--compare-augment", action="store_true",
                    help="also report, as other rows, the runs without (or with) the --augment copies (as far as their checkpoints went)")
    ap.add_argument("--patch-norm", choices=PATCH_NORMS,
                    help="per-patch normalization before ZCA (PipelineConfig.patch_norm), replacing the configs' own (default: theirs); runs with one other than none get checkpoints under <out>_<mode> and a section of their own")
    ap.add_argument("--exact-band", action="store_true",
                    help="the fast detector codes the patches on the edge of a candidate's padding band with the band masked, as "
                         "the exact crop does (FastDetector(exact_band=True), 4-5x the detection time); checkpoints end in _band "
                         "and the section is one of its own")
    ap.add_argument("--min-spacing", type=float, default=0.0,
                    help="the fast detector codes every m-th position of lattices finer than this many pixels (FastDetector(min_spacing=...), "
                         "an approximation); checkpoints end in _ms<M> and the section is one of its own (0: every position)")
    ap.add_argument("--learned-sizes", action="store_true",
                    help="the fast detector scores only the grid's (w, h) pairs that the fold's training grasps have "
                         "(FastDetector(learned_sizes=True), an approximation of the paper's grid); checkpoints end in _learned "
                         "and the section is one of its own")
    ap.add_argument("--precision", default=None, choices=[p for p in PRECISIONS if p not in ("auto", "float32")],
                    help="the fast detector's matmul precision (FastDetector(precision=...); default: auto, which is float32 "
                         "without AMX); checkpoints end in _<precision>, the section is one of its own, and the run is compared "
                         "image by image with the default detector's")
    ap.add_argument("--rescore", type=int, default=0,
                    help="the fast detector re-scores its best N candidates exactly (FastDetector(rescore_top=N): cropped and "
                         "scored by the recognition pipeline, before consensus); checkpoints end in _rs<N>, the section is one "
                         "of its own, and the run is compared image by image with the default detector's and the exact one's")
    ap.add_argument("--test-images", type=int, default=0,
                    help="detect on the first N test images of each fold only (a documented subset, e.g. for --exact; "
                         "detection_cross_validation(max_test_images=N)); checkpoints end in _first<N>, the section is one of "
                         "its own, and the run is compared image by image with the default detector's on those images")
    ap.add_argument("--exact", action="store_true",
                    help="the exact detector (ExactDetector: every candidate cropped and scored by the recognition pipeline, "
                         "~40 s per image on 2 cores) instead of the fast one, with the same models; checkpoints end in _exact, "
                         "the section is one of its own, and the run is compared image by image with the fast detector's")
    ap.add_argument("--proposals", type=int, default=0,
                    help="run the LARS / masked rows as a cascade: a proposal model ranks the grid, the model re-scores its "
                         "best N (at least --consensus); checkpoints end in _prop<N>")
    ap.add_argument("--mine-top", type=int, default=0,
                    help="with --proposals, the cascade rows' hard-negative mining runs the cascade too: the proposal model ranks "
                         "each training image's random candidates and the model scores its best N (0: all of them); "
                         "checkpoints end in _mine<N>")
    ap.add_argument("--keep-measured", action="store_true",
                    help="rows whose checkpoints are not here keep their values from the run's section of BENCHMARKS.md "
                         "(this split's, with its --patch-norm, --exact-band or --augment), which must describe the same main "
                         "run; the section says which rows were kept")
    ap.add_argument("--out", default=str(ROOT / "results" / "table2"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--dry-run", action="store_true", help="print the section instead of writing it")
    ap.add_argument("--note", default="", help="a sentence on how the runs were made, appended to the section")
    ap.add_argument("--report-only", action="store_true",
                    help="compute nothing: the table from the checkpoints as far as they went (missing runs: 'not run')")
    args = ap.parse_args()
    if args.exact and (args.exact_band or args.min_spacing or args.precision or args.rescore):
        ap.error("--exact-band, --min-spacing, --precision and --rescore are options of the fast detector, not of --exact")
    if args.rescore < 0:
        ap.error("--rescore must be >= 0")
    if args.test_images < 0:
        ap.error("--test-images must be >= 0 (0: every test image)")
    torch.set_num_threads(args.threads)
    warnings.simplefilter("ignore")
    ds = CornellDataset(args.root)
    names = args.only.split(",")
    base = {name: PipelineConfig.from_yaml(ROOT / "configs" / "recognition" / f"{name}.yaml") for name in names}
    args.patch_norm = section_patch_norm(base.values(), args.patch_norm)  # from here on: None for the paper's setting
    out = Path(args.out + (f"_{args.patch_norm}" if args.patch_norm else ""))
    out.mkdir(parents=True, exist_ok=True)
    rows, notes = [], []
    from dlsr_torch.crops import check_augment

    augment = tuple(check_augment([a for a in args.augment.split(",") if a]))
    augments = {augment, ()} if args.compare_augment else {augment}
    for name in names:
        config = base[name].replace(random_negatives=args.random_negatives, patch_norm=args.patch_norm or "none")
        configs = {(rot, aug): config.replace(rotated_negatives=rot, augment=list(aug))
                   for rot in {args.rotated_negatives, args.compare_rotated, 0} for aug in augments}
        config = configs[args.rotated_negatives, augment]
        label = combination_label(config.learner, config.coder)  # Table 1's names: ODL-0-N, NKM-LARS
        if args.exact and config.coder in NOT_FAST:
            raise SystemExit(f"--exact: {label} would run the {config.coder} solver on the 361 patches of every candidate "
                             "(minutes per image); leave it out of --only")
        if config.coder in NOT_FAST and not args.proposals:
            if args.keep_measured:
                # its kept row would be a cascade's, beside a note that it was not run at all
                raise SystemExit(f"--keep-measured: {label} runs as a cascade only; pass --proposals (and --mine-top) as its run had, "
                                 "or leave it out of --only")
            rows.append([label, "not run", "", "", "", ""])
            notes.append(f"{label}: the fast detector would run the {config.coder} solver at every map position (2-4 M per image); "
                         "--proposals N runs it as a cascade (dlsr_torch.detection.cascade)")
            continue
        if config.coder in NOT_FAST:
            notes.append(f"{label}: a cascade, a proposal model per fold (the same dictionary, soft thresholding or OMP and its "
                         f"own SVM, dlsr_torch.detection.cascade) ranking the grid and the model re-scoring its best {args.proposals}"
                         + (f"; its hard negatives mined the same way, the model scoring the proposals' best {args.mine_top} of each "
                            "training image's random candidates" if args.mine_top else ""))
        t = time.perf_counter()
        ckpt = _ckpt(out, name, args.split, bool(args.size_prior), args.detector_negatives, args.detector_positives,
                     args.consensus, args.consensus_temperature, args.rotated_negatives, augment)
        if config.coder in NOT_FAST:
            ckpt = ckpt.with_name(f"{ckpt.stem}_prop{args.proposals}{f'_mine{args.mine_top}' if args.mine_top else ''}.json")
        if _variant_suffix(args):
            ckpt = ckpt.with_name(f"{ckpt.stem}{_variant_suffix(args)}.json")
        folds = _cv_folds(ds, config, args, ckpt, size_prior=args.size_prior, detector_negatives=args.detector_negatives,
                          detector_positives=args.detector_positives, consensus=args.consensus, compute=not args.report_only)
        main_folds = folds
        if not folds:
            rows.append([label, "not run", "", "", "", ""])
        else:
            accs = [100 * f["accuracy"] for f in folds]
            rows.append([
                label,
                f"{statistics.fmean(accs):.2f} ± {statistics.pstdev(accs) if len(accs) > 1 else 0.0:.2f}"
                + ("" if len(accs) == args.folds else f" ({len(accs)} of {args.folds} folds)"),
                " ".join(f"{a:.1f}" for a in accs),
                _score_top1(folds),
                f"{statistics.fmean(f['seconds_per_image'] for f in folds):.1f}",
                f"{sum(f['seconds'] for f in folds):.0f}",
            ])
        print(label, rows[-1], f"[{time.perf_counter() - t:.0f} s this call]", flush=True)
        # the same combination's other runs (with or without the prior, the detector negatives and
        # positives), as far as they went
        main_run = (bool(args.size_prior), args.detector_negatives, args.detector_positives, args.consensus, args.rotated_negatives,
                    augment)
        # (without the prior there are no learned sizes: no such run of a --learned-sizes variant)
        runs = {(p, d, q, c, r, a) for p in ((True,) if args.learned_sizes else (True, False)) for d in (args.detector_negatives, 0)
                for q in {args.detector_positives, args.compare_positives, 0} for c in {args.consensus, 0}
                for r in {args.rotated_negatives, args.compare_rotated, 0} for a in augments if d or not q}
        ablations = []
        for prior, det, pos, cons, rot, aug in sorted(runs - {main_run}, reverse=True):
            what = []
            if prior != main_run[0]:
                what.append("with the size prior" if prior else "no size prior")
            if det != main_run[1]:
                what.append(f"with {det} detector negatives" if det else "no detector negatives")
            if pos != main_run[2] and det:
                what.append(f"with {pos} detector positives" if pos else "no detector positives")
            if rot != main_run[4]:
                what.append(f"with {rot} turned copies of each positive as negatives" if rot else "no turned negatives")
            if aug != main_run[5]:
                what.append(f"with {' and '.join(aug)} copies of the training crops" if aug else "no symmetry copies")
            if cons != main_run[3]:
                what.append(f"consensus over {cons}" if cons else "no consensus")
            path = _ckpt(out, name, args.split, prior, det, pos, cons, args.consensus_temperature, rot, aug)
            if config.coder in NOT_FAST:  # named as the main run's cascade checkpoint is
                path = path.with_name(f"{path.stem}_prop{args.proposals}{f'_mine{args.mine_top}' if args.mine_top else ''}.json")
            ablations.append((", ".join(what), prior, det, pos, cons, rot, aug,
                              path.with_name(f"{path.stem}{_variant_suffix(args)}.json")))
        for what, prior, det, pos, cons, rot, aug, path in ablations:
            folds = _cv_folds(ds, configs[rot, aug], args, path, size_prior=(args.size_prior or 1.0) if prior else 0.0,
                              detector_negatives=det, detector_positives=pos, consensus=cons, compute=False)
            if folds:
                rows.append(_other_row(f"{label}, {what}", folds, args.folds))
        if _variant_suffix(args) and main_folds:
            # the same run with the default detector, as far as its checkpoint went (--report-only
            # reads it), image by image; the same models unless detector negatives were mined
            # (_models_compared)
            plain = _cv_folds(ds, config, args, ckpt.with_name(ckpt.name.replace(f"{_variant_suffix(args)}.json", ".json")),
                              size_prior=args.size_prior, detector_negatives=args.detector_negatives,
                              detector_positives=args.detector_positives, consensus=args.consensus, compute=False, variant=False)
            if plain and args.test_images:
                plain = _on_images(plain, main_folds)  # its row on the images this run detected on
            if plain:
                plain_words = "the fast detector" if args.exact else "the default detector"
                rows.append(_other_row(f"{label}, {plain_words}" + (" on the same images" if args.test_images else ""), plain,
                                       args.folds))
                notes.append(f"{label}: {_paired(main_folds, plain, _variant_words(args), plain_words)}; {_models_compared(args)}")
            if not args.exact:
                # and with the exact detector (with the variant's sizes), where that run's checkpoint is here
                exact_args, exact_ckpt = _exact_twin(args, ckpt)
                exact = _cv_folds(ds, config, exact_args, exact_ckpt,
                                  size_prior=args.size_prior, detector_negatives=args.detector_negatives,
                                  detector_positives=args.detector_positives, consensus=args.consensus, compute=False)
                if exact:
                    rows.append(_other_row(f"{label}, the exact detector", exact, args.folds))
                    notes.append(f"{label}: {_paired(main_folds, exact, _variant_words(args), 'the exact detector')}; "
                                 f"{_models_compared(args)}")
    head = (
        f"Top-1 detection accuracy, {args.split}-wise {args.folds}-fold CV on {len(ds)} real Cornell images, "
        + ("exact detector (`ExactDetector`: every candidate cropped, turned upright and scored by the recognition pipeline, "
           "no centre snapping and the padding band masked, the paper's detector) " if args.exact else "fast detector ")
        + ("with `exact_band=True` (the patches on the edge of a candidate's padding band coded with the band masked, as the "
           "exact crop masks it, so its scores differ from the exact pipeline's by centre snapping alone) " if args.exact_band else "")
        + (f"with `min_spacing={args.min_spacing:g}` (on lattices finer than {args.min_spacing:g} px only every m-th position along each "
           "axis is coded and stands for its m x m cell, an approximation of the sum pooling) " if args.min_spacing else "")
        + ("with learned sizes (`learned_sizes=True`: only the grid's (w, h) pairs that some training grasp of the fold has are "
           "scored, `dlsr_torch.detection.prior`) " if args.learned_sizes else "")
        + (f"with `precision={args.precision}` (its folded matmul in {args.precision}, `FastDetector(precision=...)`) " if args.precision else "")
        + (f"with its best {args.rescore} candidates re-scored exactly (`rescore_top={args.rescore}`: cropped, turned upright and "
           "scored by the recognition pipeline, as the exact detector scores them; consensus then reads their exact scores) "
           if args.rescore else "")
        + (f"on the first {args.test_images} test images of each fold (`max_test_images`; the accuracy is theirs) "
           if args.test_images else "")
        + "(paper grid: stride 10 px, w and h 10..90 px, angles 0..165 deg every 15; search region from depth and colour, "
        f"no ground truth); per fold a model trained on the training images only, with {args.random_negatives} random and "
        f"{args.hard_negatives} mined non-grasps per training image"
        + (f", then the fold detector's {args.detector_negatives} best false positives per training image" if args.detector_negatives else "")
        + (f" and its {args.detector_positives} best correct candidates (rectangle metric) as positives" if args.detector_positives else "")
        + (" (one more SVM refit)" if args.detector_negatives else "")
        + (f", and each labelled grasp turned about its centre by {', '.join(f'{a:g}' for a in ROTATED_NEGATIVE_TURNS_DEG[:args.rotated_negatives])} "
           "deg as a non-grasp where it fails the rectangle metric (`rotated_negatives`)" if args.rotated_negatives else "")
        + (f", every training crop (labelled, random and mined) with its {' and '.join(augment)} copies (`PipelineConfig.augment`, "
           "`dlsr_torch.crops.symmetry`: the 180-degree turn, and the mirror image with the normals reflected)" if augment else "")
        + (f"; every patch {'centred' if args.patch_norm == 'center' else 'standardized'} on its own, per channel over its valid "
           "pixels, after the per-channel standardization and before ZCA (`patch_norm: " + args.patch_norm + "`, "
           "`dlsr_torch.patches.normalize_patches`; both detectors normalize each patch they code)" if args.patch_norm else "")
        + ", candidates ranked by SVM score + "
        f"{args.size_prior:g} x the log (w, h) prior of the fold's training grasps (`dlsr_torch.detection.prior`)"
        + (f"; then the best {args.consensus} re-ranked by expected rectangle-metric success (consensus, T = "
           f"{args.consensus_temperature:g}, `dlsr_torch.detection.consensus`)" if args.consensus else "")
        + f". Paper ({args.split}-wise, 885 images): {PAPER[args.split]:.2f} %. The column 'highest score' is the accuracy of the "
        "same run's highest-ranked candidate before consensus (same models; runs without consensus leave it empty)."
    )
    kept = ""
    # runs with symmetry copies get a section of their own: the main sections' rows are relative to their main run
    title = (f"detection: Table 2, {args.split}-wise" + (", with symmetry copies" if augment else "")
             + patch_norm_suffix(args.patch_norm) + (", exact detector" if args.exact else "") + (", exact band" if args.exact_band else "")
             + (f", min spacing {args.min_spacing:g} px" if args.min_spacing else "") + (", learned sizes" if args.learned_sizes else "")
             + (f", {args.precision} matmul" if args.precision else "") + (f", best {args.rescore} re-scored" if args.rescore else "")
             + (f", first {args.test_images} test images per fold" if args.test_images else ""))
    if args.keep_measured:
        rows, kept_labels = _keep_measured(rows, head, title)
        if kept_labels:
            kept = ("\n\nRows kept from this section as it was before this run (their checkpoints were not on this machine; "
                    f"their commands and dates are in the git history of BENCHMARKS.md): {'; '.join(kept_labels)}.")
    body = (
        head + "\n\n"
        + markdown_table(["combination", "accuracy %", "per fold", "highest score %", f"s per image ({'exact' if args.exact else 'fast'})",
                          "wall s (train + mine + detect)"], rows)
        + ("\n\n" + "\n".join(f"- {n}" for n in notes) if notes else "")
        + kept
        + (f"\n\n{args.note}\n" if args.note else "")
    )
    write_section(title, body, dry_run=args.dry_run)


if __name__ == "__main__":
    main()
