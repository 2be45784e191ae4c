"""Benchmark: the command line on a dataset of the full Cornell size and layout.

The real subset has 80 images; a user has all 885, in folders 01-10, often with the ASCII point
clouds (``pcdXXXX.txt``) instead of depth tiffs. This script writes that layout with the
synthetic generator (:func:`dlsr_torch.data.write_synthetic_dataset`: ``--n`` images, ids and
folders as Cornell's), replaces the depth tiffs of the last folders by point clouds
(``--pcd-folders``, :func:`dlsr_torch.data.pcd.write_pcd` of the same depth), and runs the
commands a user runs on it, each as its own ``dlsr-grasp`` process:

1. ``data-info --check`` (decodes every image);
2. ``train`` on an evenly spaced subset of ``--subset`` images of the same root (the same mix
   of tiffs and clouds): the reference for how the time grows with the images;
3. ``train`` on all of them;
4. ``evaluate --task detection --detector fast`` of that model on ``--held`` new scenes (another
   seed: other objects), half of them with point clouds.

Per step: wall seconds, seconds per image and the process's peak resident memory
(``os.wait4``). The ratio is the full training's seconds per image over the subset's, measured in
the same run, from the seconds ``train`` reports (1.0: the time grows linearly with the images).

    python tests/benchmarks/bench_scale.py                # 885 images, writes BENCHMARKS.md (~15 min)
    python tests/benchmarks/bench_scale.py --quick        # 24 small images, tiny config; prints only
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from dlsr_torch.data import CornellDataset, read_depth_tiff, write_synthetic_dataset  # noqa: E402
from dlsr_torch.data.pcd import write_pcd  # noqa: E402
from tests.benchmarks._report import markdown_table, write_section  # noqa: E402

SECTION = "data: the full Cornell size and layout, synthetic"


def run_step(args: list[str], log: Path) -> tuple[float, float, dict | None]:
    """Run ``dlsr-grasp ARGS`` as a process of its own: its wall seconds, its peak resident
    memory in GiB (``ru_maxrss`` from ``os.wait4``) and the JSON it wrote (``--json``), if any.
    Exits naming the log when the command fails."""
    cmd = [sys.executable, "-m", "dlsr_torch.cli", *args]
    t = time.perf_counter()
    with open(log, "w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, cwd=ROOT)
        _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)  # reaped here, so Popen does not wait again
    seconds = time.perf_counter() - t
    if proc.returncode != 0:
        sys.exit(f"`dlsr-grasp {' '.join(args)}` failed (exit {proc.returncode}); its output: {log}")
    out_json = args[args.index("--json") + 1] if "--json" in args else None
    return seconds, usage.ru_maxrss / 2**20, json.loads(Path(out_json).read_text()) if out_json else None


def clouds_for_tiffs(root: Path, folders: list[str] | None = None, ids: list[str] | None = None) -> int:
    """Replace the depth tiffs of ``folders`` (or of ``ids``) by ASCII point clouds of the same
    depth; returns how many."""
    n = 0
    for tif in sorted(root.glob("*/pcd*d.tiff")):
        if (folders is not None and tif.parent.name not in folders) or (ids is not None and tif.name[3:7] not in ids):
            continue
        depth, mask = read_depth_tiff(tif)
        write_pcd(tif.with_name(tif.name[:7] + ".txt"), depth, mask)
        tif.unlink()
        n += 1
    return n


def subset_root(root: Path, out: Path, ids: list[str]) -> Path:
    """A root of links to the files of ``ids`` (their folders kept) and the object mapping."""
    for f in root.glob("*/pcd*"):
        if f.name[3:7] in ids:
            (out / f.parent.name).mkdir(parents=True, exist_ok=True)
            (out / f.parent.name / f.name).symlink_to(f)
    (out / "cgd_objects.txt").write_text("".join(ln + "\n" for ln in (root / "cgd_objects.txt").read_text().splitlines()
                                                 if ln.split()[0] in ids))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=885, help="images of the full-size root (Cornell: 885)")
    ap.add_argument("--pcd-folders", default="06,07,08,09,10", help="folders whose depth is point clouds")
    ap.add_argument("--subset", type=int, default=80, help="images of the subset trained on first (the reference)")
    ap.add_argument("--held", type=int, default=40, help="new scenes detected on (half with point clouds)")
    ap.add_argument("--config", default=str(ROOT / "configs" / "recognition" / "nkm_n.yaml"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", default=None, help="where to write the datasets and models (default: a temporary folder, removed)")
    ap.add_argument("--quick", action="store_true", help="24 small images, tiny config; prints only")
    args = ap.parse_args()
    size = {}
    if args.quick:
        args.n, args.subset, args.held, args.pcd_folders = 24, 12, 4, "01"
        args.config = str(ROOT / "configs" / "recognition" / "tiny.yaml")
        size = {"height": 240, "width": 320}
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="dlsr_scale_"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        rows, notes = measure(args, work, size)
    finally:
        if not args.work:
            shutil.rmtree(work, ignore_errors=True)
    write_section(SECTION, rows + notes, dry_run=args.quick)


def measure(args, work: Path, size: dict) -> tuple[str, str]:
    folders = [f for f in args.pcd_folders.split(",") if f]
    full = work / "full"
    t = time.perf_counter()
    write_synthetic_dataset(full, args.n, seed=args.seed, **size)
    t_synth = time.perf_counter() - t
    t = time.perf_counter()
    n_pcd = clouds_for_tiffs(full, folders=folders)
    t_pcd = time.perf_counter() - t
    ds = CornellDataset(full)
    summary, depth = ds.summary(), ds.depth_files()
    ids = list(ds.image_ids)
    step = len(ids) / args.subset
    sub_ids = [ids[int(i * step)] for i in range(args.subset)]
    sub = subset_root(full, work / "subset", sub_ids)
    sub_depth = CornellDataset(sub).depth_files()

    held = work / "held"
    write_synthetic_dataset(held, args.held, seed=args.seed + 1, **size)
    held_ids = list(CornellDataset(held).image_ids)
    clouds_for_tiffs(held, ids=held_ids[len(held_ids) // 2 :])

    steps = []
    info_s, info_gb, info = run_step(["data-info", "--data", str(full), "--check", "--no-progress", "--json", str(work / "info.json")],
                                     work / "info.log")
    assert not info["check"]["unreadable"], info["check"]
    steps.append(["`data-info --check`", args.n, info_s, info_gb])
    train = {}
    for name, root, n in (("subset", sub, args.subset), ("full", full, args.n)):
        s, gb, summary_json = run_step(["train", "--data", str(root), "--config", args.config, "--out", str(work / f"model_{name}"),
                                       "--no-progress", "--json", str(work / f"train_{name}.json")], work / f"train_{name}.log")
        train[name] = (s, summary_json)
        steps.append([f"`train`, {'the subset' if name == 'subset' else 'every image'}", n, s, gb])
    det_s, det_gb, det = run_step(["evaluate", "--task", "detection", "--model", str(work / "model_full"), "--data", str(held),
                                   "--detector", "fast", "--no-progress", "--json", str(work / "det.json")], work / "det.log")
    steps.append(["`evaluate --task detection --detector fast`, new scenes", args.held, det_s, det_gb])

    table = markdown_table(["step", "images", "wall s", "s per image", "peak memory (GiB)"],
                           [[name, n, f"{s:.1f}", f"{s / n:.2f}", f"{gb:.2f}"] for name, n, s, gb in steps])
    (s_sub, j_sub), (s_full, j_full) = train["subset"], train["full"]
    # in-process seconds (the JSON's): the process's start (imports, ~5 s) would weigh on the subset
    t_sub, t_full = j_sub["seconds"]["total"], j_full["seconds"]["total"]
    ratio = (t_full / args.n) / (t_sub / args.subset)
    phases = j_full["seconds"]
    config = Path(args.config).relative_to(ROOT) if Path(args.config).is_relative_to(ROOT) else args.config
    head = (
        f"A synthetic root in the full Cornell layout (`write_synthetic_dataset`, seed {args.seed}, written in {t_synth:.0f} s): "
        f"{summary['n_images']} images in folders {', '.join(sorted({p.parent.name for p in full.glob('*/pcd*r.png')}))}, "
        f"{summary['n_positive']} positive and {summary['n_negative']} negative rectangles, {summary['n_objects']} objects; "
        f"the depth of folders {', '.join(folders)} as ASCII point clouds ({n_pcd} clouds written in {t_pcd:.0f} s), the others "
        f"as tiffs (read: {depth['n_tiff']} tiffs, {depth['n_pcd']} clouds; the subset: {sub_depth['n_tiff']} and "
        f"{sub_depth['n_pcd']}). Config `{config}`. Each step is one `dlsr-grasp` process."
    )
    # runs over 8 images or more compile the coder first (evaluate_detection), and time it apart
    warm = f" after a {det['warmup_seconds']:.0f} s warm-up (compiling)" if "warmup_seconds" in det else ""
    notes = "\n".join([
        "", "",
        f"- training time per image, every image against the subset of {args.subset} (same run, same mix of tiffs and clouds): "
        f"**{ratio:.2f}x** ({t_full / args.n:.3f} against {t_sub / args.subset:.3f} s per image, the seconds `train` reports, without "
        "the process's start; 1.0 is linear growth)",
        f"- the full training's phases: crops (read, 8 channels, crop) {phases['crops']:.0f} s, dictionary {phases['dictionary']:.0f} s, "
        f"features and SVM {phases['features_and_svm']:.0f} s, for {j_full['n_training_crops']} training crops "
        f"(training accuracy {100 * j_full['train_accuracy']:.2f} %)",
        f"- detection on {det['n_images']} new scenes of other objects (seed {args.seed + 1}): {det['seconds_per_image']:.2f} s per "
        f"image{warm}, top-1 right on {100 * det['accuracy']:.1f} % (synthetic scenes: a check that the pipeline runs at this "
        "size, not an accuracy to compare with Cornell's)",
    ])
    return head + "\n\n" + table, notes


if __name__ == "__main__":
    main()
