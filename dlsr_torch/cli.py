"""The ``dlsr-grasp`` command line.

Verbs:
    data-info  count images, rectangles, dropped rectangles and objects of a Cornell-layout root
    synth      write a synthetic RGB-D grasp dataset in the Cornell layout
    draw       render an image with its grasp rectangles to PNG
    train      learn a recognition model (dictionary + SVM) on every labelled rectangle of a root (with
               --random-negatives 20 --hard-negatives 20: Table 2's detection models)
    evaluate   score a trained model on a root: recognition accuracy, or with --task detection
               top-1 detection accuracy under the rectangle metric
    table1     Table 1: nested-CV recognition accuracy of every learner x coder
    fig5       Fig. 5: nested-CV recognition accuracy against the dictionary size
    detect     detect grasps in one RGB-D image, write an overlay and the top-k rectangles
    cv         cross-validated accuracy of a config: nested recognition CV (Table 1) or
               detection CV under the rectangle metric (Table 2)
    demo       the main job on the embedded synthetic default
    export     write a trained model as a conv, a torchvision first layer, safetensors or ONNX

export:
    dlsr-grasp export --model MODEL_DIR --format conv|torchvision|safetensors|onnx --out PATH
    conv         Conv2d(8, K, 6) with standardization + ZCA folded in (torch.save, weights-only;
                 dlsr_torch.export.load_conv2d reads it)
    torchvision  a ResNet (--arch, default resnet18, random init) whose conv1/bn1 hold the atoms;
                 conv1 takes 3 channels, so --channels replace (an 8-input conv1) or rgb (the
                 atoms' R, G, B slice) is required; --atoms picks the atoms of the 64 filters
    safetensors  the folded conv (or, with --unfolded, standardization, ZCA and dictionary) with
                 shapes and preprocessing in the metadata
    onnx         the fast detector's per-position model (coders st, kmt, omp; LARS and the
                 masked coders are refused)
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from pathlib import Path
from typing import Sequence

__all__ = ["main", "build_parser"]


def _write_json(path: str | None, payload: dict) -> None:
    from dlsr_torch.io import strict_json

    text = strict_json(payload)  # NaN / inf as null: the file is for other programs to read
    if path:
        out = Path(path)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
    print(text)


def _usage_error(message: str) -> Exception:
    """A wrong combination or value of flags: a ConfigError, which :func:`main` prints as one
    ``error:`` line with exit status 2 (argparse's own usage errors exit 2 as well)."""
    from dlsr_torch.errors import ConfigError

    return ConfigError(message)


#: what each verb's ``--out`` names: a folder, or a file (with the suffix it must have, or None)
_OUT_KINDS = {"synth": "folder", "train": "folder", "table1": "folder", "fig5": "folder", "demo": "folder",
              "draw": ".png", "detect": ".png", "export": None}


def _check_output(path: str, flag: str, kind: str | None) -> None:
    """Refuse an output path that cannot be written, before any work: a file where a folder is
    wanted or the reverse, a wrong suffix, or a parent that is a file (ConfigError naming the
    flag). ``kind``: ``"folder"``, a suffix such as ``".png"``, or None (any file)."""
    from dlsr_torch.errors import ConfigError

    out = Path(path)
    if kind == "folder":
        if out.exists() and not out.is_dir():
            raise ConfigError(f"{flag} {path} is a file; name a folder to write into")
    else:
        if out.is_dir():
            raise ConfigError(f"{flag} {path} is a folder; name the file to write")
        if kind is not None and out.suffix.lower() != kind:
            raise ConfigError(f"{flag} {path}: the file is written as {kind[1:].upper()}; name a file ending in {kind}")
    for parent in out.absolute().parents:  # the nearest existing folder above must be a folder
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError(f"{flag} {path}: {parent} is a file, not a folder")
            break


def _check_outputs(args: argparse.Namespace) -> None:
    """``--json``, ``--checkpoint`` and ``--out`` of a verb, checked by :func:`_check_output` before it runs."""
    if getattr(args, "json", None):
        _check_output(args.json, "--json", None)
    if getattr(args, "checkpoint", None):
        _check_output(args.checkpoint, "--checkpoint", None)
        if getattr(args, "json", None) and Path(args.checkpoint).absolute() == Path(args.json).absolute():
            raise _usage_error(f"--checkpoint {args.checkpoint} is the --json file; the result would overwrite the checkpoint it resumes from")
    if getattr(args, "out", None) and args.verb in _OUT_KINDS:
        _check_output(args.out, "--out", _OUT_KINDS[args.verb])
    _refuse_overwrite(args)


#: the flags (dest: flag) that name a file a verb reads
_INPUT_FILES = {"rgb": "--rgb", "depth": "--depth", "pos": "--pos", "neg": "--neg", "config": "--config"}


def _default_checkpoint(json_path: str | Path) -> Path:
    """cv's resume file when ``--checkpoint`` is not given: ``OUT.ckpt.json`` beside ``--json OUT.json``."""
    return Path(json_path).with_suffix(".ckpt.json")


def _refuse_overwrite(args: argparse.Namespace) -> None:
    """Refuse, before any work, an output file (``--out`` of a file, ``--json``, ``--checkpoint``)
    that is another of them or a file the verb reads, paths compared resolved: an input file flag
    (``--rgb``, ``--depth``, ``--pos``, ``--neg``, ``--config``), a dataset file of the ``--data``
    root (a ``pcdXXXX...`` name under it, existing or not: a new one would join the dataset; the
    object mapping) or the model files of ``--model``; for ``cv``, also its default checkpoint
    beside ``--json``. Other new files, in those folders too, may be written (ConfigError otherwise)."""
    from dlsr_torch.data.cornell import CORNELL_FILE_NAME
    from dlsr_torch.data.mapping import find_mapping_file
    from dlsr_torch.io import CONFIG_FILE, WEIGHTS_FILE

    written: dict[Path, str] = {}
    outputs = [(flag, getattr(args, flag[2:], None)) for flag in ("--out", "--json", "--checkpoint")]
    if args.verb == "cv" and args.json and not args.checkpoint:  # cmd_cv's default checkpoint, beside --json
        outputs.append((f"the default --checkpoint (beside --json {args.json})", str(_default_checkpoint(args.json))))
    for flag, path in outputs:
        if not path or (flag == "--out" and _OUT_KINDS.get(args.verb) == "folder"):
            continue
        out = Path(path).resolve()
        if out in written:
            raise _usage_error(f"{flag} {path} is also the {written[out]} file: one output would overwrite the other")
        written[out] = flag
        reads = [(Path(getattr(args, dest)).resolve(), f"the {name} input")
                 for dest, name in _INPUT_FILES.items() if getattr(args, dest, None)]
        if getattr(args, "data", None):
            root = Path(args.data).resolve()
            mapping = find_mapping_file(root)
            if root in out.parents and CORNELL_FILE_NAME.match(out.name) and not out.exists():
                raise _usage_error(f"{flag} {path} has a dataset file's name inside the --data root {args.data}: the next "
                                   "read of the root would take it for part of the dataset; name another file")
            if root in out.parents and CORNELL_FILE_NAME.match(out.name):
                reads.append((out, f"a file of the --data root {args.data}"))
            elif mapping is not None and out == mapping.resolve():
                reads.append((out, f"a file of the --data root {args.data}"))
        if getattr(args, "model", None):
            model = Path(args.model).resolve()
            reads += [(folder / name, f"a file of the --model folder {args.model}")
                      for folder in (model, model / PROPOSALS_DIR) for name in (CONFIG_FILE, WEIGHTS_FILE)]
        for source, what in reads:
            if out == source:
                raise _usage_error(f"{flag} {path} is {what}: writing it would overwrite what {args.verb} reads; name another file")


def _show_warnings() -> None:
    """Print warnings as ``warning: <message>`` on stderr (counts, no source line)."""

    def _fmt(message, category, filename, lineno, line=None):  # noqa: ARG001
        return f"warning: {message}\n"

    warnings.formatwarning = _fmt  # type: ignore[assignment]


# --------------------------------------------------------------------------------------------
def cmd_data_info(args: argparse.Namespace) -> int:
    from dlsr_torch.data import CornellDataset
    from dlsr_torch.errors import DataWarning

    ds = CornellDataset(args.data, depth_source=args.depth_source)
    info: dict = ds.summary()
    stats = ds.rectangle_stats()
    info["rectangles"] = {"n_nan": sum(s.n_nan for s in stats), "n_unscorable": sum(s.n_unscorable for s in stats),
                          "n_not_rectangular": sum(s.n_not_rectangular for s in stats),
                          "missing_files": [Path(s.path).name for s in stats if s.missing],
                          # a corner off the image: partly off (kept, crops padded) or the centre off too
                          # (dropped, in n_dropped, and counted in n_centre_off_image)
                          "n_off_image": sum(s.n_off_image for s in stats),
                          "n_centre_off_image": sum(s.n_outside for s in stats)}
    info["skipped_ids"] = list(ds.skipped_ids)
    depth = ds.depth_files()
    info["depth"] = depth
    if depth["without_depth"]:
        ids = depth["without_depth"]
        warnings.warn(f"{len(ids)} image(s) have no depth file that depth_source={depth['depth_source']!r} reads "
                      f"({', '.join(ids[:10])}{' ...' if len(ids) > 10 else ''}); reading them will fail", DataWarning)
    if args.check:
        bad = ds.unreadable(progress=_progress(not args.no_progress, len(ds), "check"))
        info["check"] = {"n_read": len(ds) - len(bad), "unreadable": bad}
        if bad:
            warnings.warn(f"{len(bad)} of {len(ds)} image(s) cannot be read: " + "; ".join(b["error"] for b in bad[:5])
                          + (f"; ... ({len(bad) - 5} more in the JSON)" if len(bad) > 5 else ""), DataWarning)
    _write_json(args.json, info)
    return 1 if args.check and info["check"]["unreadable"] else 0


def cmd_synth(args: argparse.Namespace) -> int:
    from dlsr_torch.data import CornellDataset, write_synthetic_dataset

    t0 = time.perf_counter()
    root = write_synthetic_dataset(args.out, n_images=args.n, seed=args.seed, depth_format=args.depth_format)
    summary = CornellDataset(root).summary()
    summary["seconds"] = round(time.perf_counter() - t0, 3)
    summary["root"] = str(root)
    _write_json(args.json, summary)
    return 0


def _find_image(ds, image_id: str | None) -> int:
    if image_id is None:
        return 0
    ids = list(ds.image_ids)
    key = image_id.removeprefix("pcd").removesuffix("r.png").zfill(4)
    if key not in ids:
        raise _usage_error(f"image id {image_id!r} is not in {ds.root} (it has {len(ids)} images, e.g. {ids[:3]})")
    return ids.index(key)


def cmd_draw(args: argparse.Namespace) -> int:
    import torch

    from dlsr_torch.viz import draw_grasps, save_png

    files = [flag for flag, value in (("--rgb", args.rgb), ("--pos", args.pos), ("--neg", args.neg)) if value]
    if args.data and files:  # one source of the image and its rectangles, not one silently dropped
        raise _usage_error(f"{', '.join(files)} and --data both name what to draw: give --data DIR [--id ID] for an image "
                           "of a root, or --rgb R.png [--pos cpos.txt] [--neg cneg.txt] for files, not both")
    if args.id is not None and not args.data:
        raise _usage_error(f"--id {args.id} picks an image of a --data root; with --rgb the image drawn is that file")
    if args.depth_source is not None:
        print("note: draw reads no depth (the RGB image and its rectangles only): --depth-source has no effect", file=sys.stderr)
    if args.data:
        from dlsr_torch.data import CornellDataset, read_rgb

        ds = CornellDataset(args.data)
        i = _find_image(ds, args.id)
        # the RGB image and the rectangles alone: a root without depth files, or a corrupt one, draws
        rgb = read_rgb(ds.paths(i)["rgb"])
        pos, neg = ds.rectangles(i)
    elif args.rgb:
        from dlsr_torch.data import read_rectangles, read_rgb

        rgb = read_rgb(args.rgb)
        pos = read_rectangles(args.pos)[0] if args.pos else torch.zeros(0, 4, 2, dtype=torch.float64)
        neg = read_rectangles(args.neg)[0] if args.neg else torch.zeros(0, 4, 2, dtype=torch.float64)
    else:
        raise _usage_error("draw needs --data DIR [--id ID] or --rgb R.png [--pos cpos.txt] [--neg cneg.txt]")
    picture = rgb
    if args.which in ("neg", "both") and len(neg):
        # negatives in grey, so the positives stand out
        picture = draw_grasps(picture, neg, plate_colour=(160, 160, 160), opening_colour=(90, 90, 90), thickness=1)
    if args.which in ("pos", "both"):
        picture = draw_grasps(picture, pos)
    path = save_png(args.out, picture)
    print(f"wrote {path} ({len(pos)} positive, {len(neg)} negative rectangles)")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """Synthesize scenes, train on some, detect grasps on the unseen others, draw and score."""
    import torch

    from dlsr_torch.data import CornellDataset, write_synthetic_dataset
    from dlsr_torch.evaluation.detection import detection_ranking, evaluate_detection
    from dlsr_torch.io import save_model, strict_json
    from dlsr_torch.pipeline import GraspRecognizer, PipelineConfig, labelled_crops
    from dlsr_torch.viz import draw_grasps, save_png

    if args.n - args.test < 2 or args.test < 1:
        raise _usage_error(f"need --test >= 1 and at least 2 training scenes, got --n {args.n} --test {args.test}")
    out = Path(args.out)
    t0 = time.perf_counter()
    root = write_synthetic_dataset(out / "data", n_images=args.n, seed=args.seed, depth_format="tiff")
    ds = CornellDataset(root)
    summary = ds.summary()
    print(f"1/4 synthesized {summary['n_images']} RGB-D scenes in {root} ({summary['n_positive']} positive, "
          f"{summary['n_negative']} negative rectangles, {summary['n_objects']} objects) [{time.perf_counter() - t0:.1f} s]")

    n_train = args.n - args.test
    train_idx, test_idx = list(range(n_train)), list(range(n_train, args.n))
    # random negatives: the detector scores rectangles of every size and angle, most unlike any
    # labelled one, so the demo model also learns from non-grasps drawn like the detector's grid
    config = PipelineConfig(learner="nkm", coder="n", n_components=args.n_components, max_train_patches=50_000, C=0.01,
                            random_negatives=20, seed=args.seed)
    crops, mask, labels, _ = labelled_crops((ds[i] for i in train_idx), random_negatives=config.random_negatives, seed=args.seed,
                                            rotated_negatives=config.rotated_negatives, augment=config.augment)
    model = GraspRecognizer(config).fit(crops, mask, labels)
    # the ranking of the detection verbs: SVM score + the (w, h) prior of the training labels only,
    # then the top-1 by expected rectangle-metric success among the best 300 (consensus)
    ranking = detection_ranking(ds, train_idx)
    prior = ranking["size_prior"]
    save_model(model, out / "model", extra={"demo": {"train_images": [ds.image_ids[i] for i in train_idx]}, "size_prior": prior.to_dict()})
    t_train = time.perf_counter()
    print(f"2/4 trained NKM-N (d = {config.n_components}) on {len(labels)} rectangles of {n_train} scenes -> {out / 'model'} "
          f"[{t_train - t0:.1f} s]")

    tc, tm, tl, _ = labelled_crops(ds[i] for i in test_idx)  # labelled rectangles only
    rec_acc = float((model.predict(tc, tm) == tl).double().mean())
    print(f"3/4 recognition accuracy on the {len(tl)} rectangles of {len(test_idx)} unseen scenes: {100 * rec_acc:.1f} %")

    # The paper's grid without its 10 px side: at 10 px a candidate's patches are 0.4 px apart,
    # and that one size is two thirds of the convolution work (sum over L of (24 / L)^2).
    grid = {"sizes": tuple(range(20, 91, 10)), **ranking}
    det = evaluate_detection(model, ds, detector="fast", indices=test_idx, progress=False, **grid)
    first, top1 = ds[test_idx[0]], det["per_image"][0]
    picture = draw_grasps(first.rgb, first.positives, plate_colour=(150, 150, 150), opening_colour=(90, 90, 90), thickness=1)
    verdict = "hit" if top1["success"] else "miss"
    picture = draw_grasps(picture, torch.tensor([top1["top1"]], dtype=torch.float64), labels=[f"top-1 {top1['score']:.2f} ({verdict})"], thickness=3)
    overlay = save_png(out / "overlay.png", picture)
    print(f"4/4 fast detection on {det['n_images']} unseen scenes: top-1 accuracy {100 * det['accuracy']:.1f} % under the "
          f"rectangle metric, {det['seconds_per_image']:.2f} s per image; overlay of scene {first.image_id} -> {overlay}")
    result = {"n_train_images": n_train, "n_test_images": len(test_idx), "recognition_accuracy": rec_acc,
              "detection_accuracy": det["accuracy"], "detection_seconds_per_image": det["seconds_per_image"],
              "overlay": str(overlay), "model": str(out / "model"), "seconds": round(time.perf_counter() - t0, 2)}
    (out / "demo.json").write_text(strict_json(result) + "\n")
    print(f"done in {result['seconds']:.1f} s; results in {out / 'demo.json'}")
    return 0


def _progress(enabled: bool, total: int, desc: str):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return lambda it: tqdm(it, total=total, desc=desc, unit="img", leave=False)


def _dataset(data: str, depth_source: str = "auto", config=None):
    """The Cornell-layout root ``data`` for a verb that reads every image (train, evaluate, cv,
    table1, fig5), checked before the run: every image has a depth file ``depth_source`` reads
    (a missing one would otherwise stop the run at that image, minutes in on the full dataset's
    point clouds), and with ``config``, that it wants the 8 channels made from RGB-D images.

    Raises:
        DataFormatError: images without depth (all of them named). ConfigError: ``n_channels`` is not 8.
    """
    from dlsr_torch.channels import CHANNEL_NAMES
    from dlsr_torch.data import CornellDataset
    from dlsr_torch.errors import ConfigError, DataFormatError

    if config is not None and config.n_channels != len(CHANNEL_NAMES):
        raise ConfigError(f"n_channels: {config.n_channels} in the config, but crops of RGB-D images have the "
                          f"{len(CHANNEL_NAMES)} channels {', '.join(CHANNEL_NAMES)} (dlsr_torch.channels)")
    ds = CornellDataset(data, depth_source=depth_source)
    missing = ds.depth_files()["without_depth"]
    if missing:
        wanted = {"auto": "neither pcdXXXXd.tiff nor the point cloud pcdXXXX.txt", "tiff": "no pcdXXXXd.tiff",
                  "pcd": "no point cloud pcdXXXX.txt"}[ds.depth_source]
        shown = ", ".join(missing[:20]) + (f" and {len(missing) - 20} more" if len(missing) > 20 else "")
        raise DataFormatError(f"{len(missing)} of {len(ds)} images have {wanted} (--depth-source {ds.depth_source}): {shown}", ds.root)
    return ds


def train_recognizer(data: str, config, *, progress: bool = True, depth_source: str = "auto", device: str = "cpu",
                     hard_negatives: int = 0, mine_top: int = 0):
    """Train a GraspRecognizer on every labelled rectangle of the root ``data`` (and the
    config's random non-grasps); returns (model, info dict). For a coder without a matmul path
    (LARS, masked LARS, masked OMP), ``info["proposals"]`` holds its proposal model
    (:mod:`dlsr_torch.detection.cascade`), fitted here because the training crops are;
    :func:`cmd_train` saves it and puts its folder there. The crops are cut on the CPU and the
    model learns on ``device``, where it is returned.

    ``hard_negatives``: then mine that many non-grasps per image among random candidates
    (:func:`dlsr_torch.detection.mining.fit_with_hard_negatives`, the random source) and refit
    the SVM, as ``cv --task detection --hard-negatives`` trains each fold (Table 2's models);
    ``mine_top`` (a proposal model's coder only): the proposal model ranks each image's random
    candidates and the model scores its best ``mine_top``. The images are read and their
    candidates cut on the CPU, and scored and coded on ``device``."""
    from dlsr_torch.crops import n_copies
    from dlsr_torch.errors import ConfigError, DataFormatError, resolve_device
    from dlsr_torch.pipeline import GraspRecognizer, labelled_crops

    dev = resolve_device(device)
    t0 = time.perf_counter()
    ds = _dataset(data, depth_source, config)
    counts = ds.summary()
    if counts["n_positive"] == 0:
        raise DataFormatError("no grasp rectangle (pcdXXXXcpos.txt) to learn from: every cpos file is empty or missing", ds.root)
    if counts["n_negative"] == 0 and not config.random_negatives and not config.rotated_negatives:
        raise DataFormatError("no non-grasp rectangle (pcdXXXXcneg.txt) to learn from, and the config makes none "
                              "(random_negatives: 0, rotated_negatives: 0)", ds.root)
    from dlsr_torch.detection.cascade import PROPOSAL_CODERS, fit_proposal_model

    model = GraspRecognizer(config).to(dev)
    if mine_top and model.features.coder.name not in PROPOSAL_CODERS:
        raise ConfigError(f"--mine-top ranks the random candidates by the proposal model of a {', '.join(sorted(PROPOSAL_CODERS))} "
                          f"coder; the {model.features.coder.name} coder has none (its model scores every candidate)")
    samples = (ds[i] for i in range(len(ds)))
    crops, mask, labels, _ = labelled_crops(samples, size=config.crop_size, progress=_progress(progress, len(ds), "crops"),
                                            random_negatives=config.random_negatives, seed=config.seed,
                                            rotated_negatives=config.rotated_negatives, augment=config.augment)
    crops, mask, labels = crops.to(dev), mask.to(dev), labels.to(dev)
    t_crops = time.perf_counter()
    from dlsr_torch import _compile

    # training on 8 images or more compiles the batched coders (LARS, OMP) and learners that use
    # them, unless DLSR_COMPILE=0: the same codes, the one-off build paid once
    with _compile.compiling(_compile.default_compile(dev, len(ds))):
        model.features.fit(crops, mask)
        t_dict = time.perf_counter()
        feats = model.features(crops, mask)
    model.fit_head(feats, labels)
    t_end = time.perf_counter()
    proposals = None
    if model.features.coder.name in PROPOSAL_CODERS:
        # the fast detector's first stage for a coder without a matmul path (detection.cascade),
        # on the crops before mining, as the detection CV fits it
        proposals = fit_proposal_model(model, crops, mask, labels)
    t_proposals = time.perf_counter()
    mined = None
    if hard_negatives:
        from dlsr_torch.detection.mining import fit_with_hard_negatives

        cascade = {"proposals": proposals, "rescore_top": max(mine_top, hard_negatives)} if mine_top else {}
        with _compile.compiling(_compile.default_compile(dev, len(ds))):
            # the dataset is read again, an image at a time; the SVM is refitted on the training
            # crops' features and the mined ones'
            mined = fit_with_hard_negatives(model, crops, mask, labels, ds, rounds=1, per_image=hard_negatives, seed=config.seed,
                                            source="random", features=(feats, labels), **cascade)
        mined.pop("features")
    t_mined = time.perf_counter()
    # on the training crops (labelled, and random ones), by the final SVM
    train_acc = float(((model.svm.decision_function(feats.double()) > 0) == labels).double().mean().cpu())
    from dlsr_torch.detection.prior import SizePrior

    # the detectors' size prior, from the same training labels (stored beside the model)
    prior = SizePrior.from_dataset(ds).to_dict()
    info = {
        "data": str(Path(data).resolve()),
        "n_images": len(ds),
        # rectangles, not crops: with symmetry copies (config.augment) each rectangle gives n_copies crops
        "n_rectangles": int(labels.numel()) // n_copies(config.augment),
        "n_positive": int(labels.sum()) // n_copies(config.augment),
        "n_training_crops": int(labels.numel()),
        # label lines not learned from (NaN corners, no convex quadrilateral, centre off the
        # image), each file's count also warned when the dataset was read
        "n_dropped_rectangles": counts["n_dropped"],
        "train_accuracy": train_acc,
        "seconds": {"crops": t_crops - t0, "dictionary": t_dict - t_crops, "features_and_svm": t_end - t_dict},
        "size_prior": prior,
    }
    if proposals is not None:
        info["proposals"] = proposals
        info["seconds"]["proposals"] = t_proposals - t_end
    if mined is not None:
        # mined non-grasps (rectangles; their symmetry copies are training crops too) and how many
        # of them the first SVM took for grasps
        info["hard_negatives"] = {"per_image": hard_negatives, "mine_top": mine_top, "mined": sum(mined["mined"]),
                                  "false_positives": sum(mined["false_positives"]), "n_training_crops": mined["n_train"]}
        info["seconds"]["hard_negatives"] = t_mined - t_proposals
    info["seconds"]["total"] = t_mined - t0
    return model, info


def cmd_train(args: argparse.Namespace) -> int:
    from dlsr_torch.io import save_model, weights_checksum
    from dlsr_torch.pipeline import PipelineConfig

    device = _device(args)
    config = PipelineConfig.from_yaml(args.config)
    if args.n_components is not None:
        config = config.replace(n_components=args.n_components)
    config = _with_patch_norm(_with_augment(config, args.augment), args.patch_norm)
    config = _with_random_negatives(config, args.random_negatives)
    if args.mine_top and not args.hard_negatives:
        raise _usage_error("--mine-top picks the candidates --hard-negatives mines from; --hard-negatives is 0")
    mine_top = args.mine_top
    if mine_top is None:  # a cascade's mining scores the proposals' best (PROPOSAL_CODERS), the others score all
        from dlsr_torch.detection.cascade import PROPOSAL_CODERS

        cascade = config.coder_spec().name in PROPOSAL_CODERS
        mine_top = DETECTION_TRAINING["mine_top"] if cascade and args.hard_negatives else 0
    model, info = train_recognizer(args.data, config, progress=not args.no_progress, depth_source=args.depth_source,
                                   device=device, hard_negatives=args.hard_negatives, mine_top=mine_top)
    info["config_file"] = str(args.config)
    info["device"] = str(device)
    prior = info.pop("size_prior")
    proposals = info.pop("proposals", None)
    save_model(model.cpu(), args.out, extra={"training": info, "size_prior": prior})  # saved from the CPU, loaded anywhere
    stale = Path(args.out) / PROPOSALS_DIR
    if proposals is not None:  # read back by the fast detection verbs, which check it is this model's
        save_model(proposals.cpu(), stale, extra={"proposals_for": str(args.out), "model_weights_sha256": weights_checksum(args.out)})
        info["proposals"] = str(stale)
    elif stale.is_dir():  # from an earlier model trained into this folder: the detectors would rank by it
        import shutil

        shutil.rmtree(stale)
        print(f"note: removed {stale}, the proposal model of the model this one replaces", file=sys.stderr)
    _write_json(args.json, {"model": str(args.out), **info})
    return 0


#: the flags of evaluate and cv that only --task detection reads (dests); parsed to None unless
#: given, so that --task recognition refuses them, given or not the default (_defer_defaults)
_EVALUATE_DETECTION_DESTS = ("detector", "top_k", "rescore_top", "size_prior", "stride", "sizes", "angles_deg", "exact_band",
                             "min_spacing", "precision", "learned_sizes", "consensus", "consensus_temperature", "per_image")
_CV_DETECTION_DESTS = ("detector", "top_k", "rescore_top", "proposals", "mine_top", "max_test_images", "size_prior", "hard_negatives",
                       "detector_negatives", "detector_positives", "stride", "sizes", "angles_deg", "exact_band", "min_spacing",
                       "precision", "learned_sizes", "consensus", "consensus_temperature")


def _defer_defaults(p: argparse.ArgumentParser, dests: tuple[str, ...]) -> None:
    """Parse the options ``dests`` of ``p`` to None unless given, keeping their defaults and
    flags for :func:`_given_flags` (so a flag given with its default value is seen too)."""
    flags = {a.dest: a.option_strings[0] for a in p._actions if a.dest in dests}
    missing = set(dests) - set(flags)
    if missing:
        raise AssertionError(f"no option of {p.prog} has the dest(s) {sorted(missing)}")
    p.set_defaults(deferred={d: (flags[d], p.get_default(d)) for d in dests}, **dict.fromkeys(dests))


def _given_flags(args: argparse.Namespace) -> list[str]:
    """The deferred flags (:func:`_defer_defaults`) given on the command line; every one not
    given then gets its default."""
    given = [flag for dest, (flag, _) in args.deferred.items() if getattr(args, dest) is not None]
    for dest, (_, default) in args.deferred.items():
        if getattr(args, dest) is None:
            setattr(args, dest, default)
    return given


def cmd_evaluate(args: argparse.Namespace) -> int:
    from dlsr_torch.errors import DataFormatError
    from dlsr_torch.io import load_model
    from dlsr_torch.pipeline import labelled_crops

    given = _given_flags(args)
    if args.task == "recognition" and given:
        raise _usage_error(f"{', '.join(given)} {'applies' if len(given) == 1 else 'apply'} to --task detection only; "
                           "--task recognition (the default) scores the labelled rectangles")
    device = _device(args)
    if args.task == "detection":
        from dlsr_torch.evaluation.detection import evaluate_detection

        model = load_model(args.model, map_location=device)
        ds = _dataset(args.data, args.depth_source)
        if ds.summary()["n_positive"] == 0:
            raise DataFormatError("no image has a grasp rectangle (pcdXXXXcpos.txt): detection accuracy is undefined", ds.root)
        negatives = _training_negatives(args.model, model)
        result = evaluate_detection(model, ds, detector=args.detector, progress=not args.no_progress, **_detector_kwargs(args),
                                    **_consensus_kwargs(args))
        per_image = result.pop("per_image", None)
        payload = {k: result[k] for k in ("task", "detector", "n_images", "accuracy", "seconds_per_image")}
        payload["training_negatives"] = negatives
        # and what else the evaluation measured: warmup_seconds (a compiled detector's one-off
        # build), accuracy_score_top1 (with consensus: the same run's highest-score top-1s)
        payload.update({k: v for k, v in result.items() if k not in payload})
        if args.per_image and per_image is not None:
            payload["per_image"] = per_image
        _write_json(args.json, payload)
        return 0
    t0 = time.perf_counter()
    model = load_model(args.model, map_location=device)
    ds = _dataset(args.data, args.depth_source)
    counts = ds.summary()
    if counts["n_positive"] + counts["n_negative"] == 0:
        raise DataFormatError("no labelled rectangle (pcdXXXXcpos.txt / cneg.txt) to score: recognition accuracy is undefined", ds.root)
    samples = (ds[i] for i in range(len(ds)))
    crops, mask, labels, _ = labelled_crops(samples, size=model.config.crop_size, progress=_progress(not args.no_progress, len(ds), "crops"))
    from dlsr_torch import _compile

    with _compile.compiling(_compile.default_compile(model.device, len(ds))):  # 8 images or more: compiled coders
        pred = model.predict(crops.to(model.device), mask.to(model.device)).cpu()
    payload = {
        "task": "recognition",
        "n_images": len(ds),
        "n_rectangles": int(labels.numel()),
        "n_dropped_rectangles": counts["n_dropped"],  # label lines not scored (as data-info counts them)
        "accuracy": float((pred == labels).double().mean()),
        "seconds": round(time.perf_counter() - t0, 3),
    }
    _write_json(args.json, payload)
    return 0


def _model_size_prior(folder, weight: float):
    """The size prior stored beside a trained model (``dlsr-grasp train``), at ``weight``; None
    when the weight is 0 or the folder holds none (a warning then: scores are the SVM's alone)."""
    from dlsr_torch.detection.prior import SizePrior
    from dlsr_torch.errors import ConfigError, DataFormatError
    from dlsr_torch.io import CONFIG_FILE, model_extra

    if not weight:
        return None
    stored = model_extra(folder).get("size_prior")
    if stored is None:
        print(f"note: {folder} holds no size prior (trained before it was stored); ranking by SVM score alone", file=sys.stderr)
        return None
    try:
        return SizePrior.from_dict(stored).with_weight(weight)
    except ConfigError as exc:
        raise DataFormatError(f"extra.size_prior: {exc}", Path(folder) / CONFIG_FILE) from None


def _training_negatives(folder, model) -> dict:
    """The non-grasps a model folder's SVM learned from beyond the labelled ones, per training image:
    ``{"random": N, "rotated": R, "mined": M}`` (the config's ``random_negatives`` and
    ``rotated_negatives``; ``mined`` None when the folder does not say: a model saved by the
    library rather than ``train``). A detection model without any finds fewer grasps: ``train``'s
    default (the labelled rectangles only) gave 68.75 % image-wise in the detection CV against
    85.00 % with 20 random and 20 mined (README, "More negatives"), and a note says so."""
    from dlsr_torch.io import model_extra

    training = model_extra(folder).get("training")
    made = {name: int(getattr(model.config, f"{name}_negatives", 0) or 0) for name in ("random", "rotated")}
    mined = None
    if isinstance(training, dict):
        hard = training.get("hard_negatives")
        mined = int(hard.get("per_image", 0)) if isinstance(hard, dict) else 0
    if mined == 0 and not any(made.values()):
        print(f"note: {folder} was trained on the labelled rectangles only (no random, rotated or mined non-grasps), the "
              "weaker detector: train it with --random-negatives 20 --hard-negatives 20 for Table 2's model (README, More "
              "negatives)", file=sys.stderr)
    return {**made, "mined": mined}


#: the folder inside a model folder where `train` stores the proposal model of a LARS, masked
#: LARS or masked OMP model (dlsr_torch.detection.cascade)
PROPOSALS_DIR = "proposals"


def _detector_kwargs(args: argparse.Namespace) -> dict:
    kw = {}
    folder = getattr(args, "model", None)
    if folder is not None and getattr(args, "detector", None) == "fast" and (Path(folder) / PROPOSALS_DIR).is_dir():
        from dlsr_torch.detection.candidates import DEFAULT_TOP_K
        from dlsr_torch.errors import DataFormatError
        from dlsr_torch.io import load_model, model_extra, weights_checksum

        # a cascade: the proposal model ranks the grid, the model re-scores the consensus's candidates
        prop = Path(folder) / PROPOSALS_DIR
        kw["proposals"] = load_model(prop, map_location=getattr(args, "device", "cpu"))
        made_for = model_extra(prop).get("model_weights_sha256")  # absent in folders trained before it was stored
        if made_for is not None and made_for != weights_checksum(folder):
            raise DataFormatError(f"the proposal model was trained for another model than the one in {folder} (its weights' "
                                  "checksum differs); train the model again, or remove this folder to rank by the model alone", prop)
        kw["rescore_top"] = max(getattr(args, "rescore_top", 0) or 0, getattr(args, "consensus", 0) or 0, getattr(args, "top_k", None) or DEFAULT_TOP_K)
        print(f"note: {folder} has a proposal model: ranking by it, re-scoring the best {kw['rescore_top']} with the model",
              file=sys.stderr)
    if getattr(args, "model", None) is not None and getattr(args, "size_prior", None) is not None:
        prior = _model_size_prior(args.model, args.size_prior)
        if prior is not None:
            kw["size_prior"] = prior
    if getattr(args, "top_k", None) is not None:
        kw["top_k"] = args.top_k
    if getattr(args, "rescore_top", None) and args.detector != "fast":
        raise _usage_error("--rescore-top is an option of the fast detector (--detector fast); the exact detector's scores are exact already")
    if getattr(args, "rescore_top", None) and "proposals" not in kw:
        kw["rescore_top"] = args.rescore_top
    for name in ("stride", "sizes", "angles_deg"):
        if getattr(args, name, None) is not None:
            kw[name] = getattr(args, name)
    if getattr(args, "exact_band", False):
        if args.detector != "fast":
            raise _usage_error("--exact-band is an option of the fast detector (--detector fast); the exact detector masks the band itself")
        kw["exact_band"] = True
    if getattr(args, "min_spacing", None):
        if args.detector != "fast":
            raise _usage_error("--min-spacing is an option of the fast detector (--detector fast); the exact detector codes every patch")
        kw["min_spacing"] = args.min_spacing
    if getattr(args, "precision", None):
        if args.detector != "fast":
            raise _usage_error("--precision is an option of the fast detector (--detector fast); the exact detector crops "
                               "and codes in float32")
        kw["precision"] = args.precision
    if getattr(args, "learned_sizes", False):
        if not getattr(args, "size_prior", None):
            raise _usage_error("--learned-sizes scores the (w, h) pairs of the training grasps, which the size prior holds: "
                               "it needs a --size-prior weight > 0")
        if getattr(args, "model", None) is not None and "size_prior" not in kw:
            raise _usage_error(f"--learned-sizes needs the size prior stored with the model, and {args.model} holds none "
                               "(trained before it was stored): train the model again")
        kw["learned_sizes"] = True
    return kw


def _consensus_kwargs(args: argparse.Namespace) -> dict:
    """The detector's consensus arguments (none with ``--consensus 0``)."""
    return {"consensus": args.consensus, "consensus_temperature": args.consensus_temperature} if args.consensus else {}


def _weight(text: str) -> float:
    """argparse type of ``--size-prior``: a finite weight >= 0 (named by argparse, not blamed
    on a model file later)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite weight >= 0, got {text!r}")
    return value


def _count(text: str) -> int:
    """argparse type of a count such as ``--rescore-top``: an integer >= 0."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text!r}")
    return value


def _int_list(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    return values  # the detectors check the values


_TASK_HELP = ("recognition (default): classify the labelled rectangles; detection: search each image's candidate grid "
              "and judge its top-1 by the rectangle metric")
_DETECTOR_HELP = ("with --task detection: fast (default; the model as convolutions over shared maps, about a second per "
                  "image) or exact (every candidate cropped and scored; about a minute per image)")
_TOP_K_HELP = "detection: how many rectangles each detection keeps (default 5)"


def _add_detection_args(p: argparse.ArgumentParser) -> None:
    """The candidate grid (default: the paper's) and the consensus of the detection verbs."""
    from dlsr_torch.detection.consensus import DEFAULT_CONSENSUS_TOP, DEFAULT_TEMPERATURE
    from dlsr_torch.detection.scorer import PRECISIONS

    p.add_argument("--stride", type=int, default=None, help="detection: pixels between candidate centres (default 10)")
    p.add_argument("--sizes", type=_int_list, default=None, help="detection: candidate sides in pixels, e.g. 20,40,60 (default 10,20,...,90)")
    p.add_argument("--angles", dest="angles_deg", type=_int_list, default=None,
                   help="detection: candidate angles in degrees, e.g. 0,45,90,135 (default 0,15,...,165)")

    p.add_argument("--exact-band", action="store_true",
                   help="fast detector: code the patches on the edge of a candidate's padding band with the band masked, as "
                        "the exact crop does (the exact scores at the snapped centres; about 5x the positions coded)")
    p.add_argument("--min-spacing", type=float, default=None,
                   help="fast detector: on lattices finer than this many pixels (the small sides' maps), code only every "
                        "m-th position along each axis, standing for its m x m cell (an approximation; default 0: every position)")
    p.add_argument("--precision", choices=PRECISIONS, default=None,
                   help="fast detector: precision of its folded matmul (default auto: bf16x3 on CPUs with AMX, else float32; "
                        "bf16: one bfloat16 pass, about 4x float32's rate where the CPU has bfloat16 dot products, scores "
                        "off by ~1e-2 of their spread)")
    p.add_argument("--learned-sizes", action="store_true",
                   help="detection: score only the grid's (w, h) pairs that some training grasp has (from the size prior; "
                        "an approximation of the paper's grid: on Cornell it drops the 10 x 10 px squares and ~40%% of the "
                        "fast detector's flops)")
    p.add_argument("--consensus", type=int, default=DEFAULT_CONSENSUS_TOP,
                   help=f"detection: re-rank the best N candidates by expected rectangle-metric success (default "
                        f"{DEFAULT_CONSENSUS_TOP}; 0: by score alone). The top-k are then in that order, not by score")
    p.add_argument("--consensus-temperature", type=float, default=DEFAULT_TEMPERATURE,
                   help="detection: temperature T of the consensus weights exp((s - s_max) / T) (inf: equal weights)")


def cmd_detect(args: argparse.Namespace) -> int:
    from dlsr_torch.data import check_depth_normals, check_depth_values, read_depth_tiff, read_pcd, read_rgb
    from dlsr_torch.io import load_model
    from dlsr_torch.viz import draw_grasps, draw_legend, save_png

    device = _device(args)  # --out and --json were checked before (_check_outputs)
    model = load_model(args.model, map_location=device)
    rgb = read_rgb(args.rgb)
    if Path(args.depth).suffix.lower() in (".txt", ".pcd"):
        depth, mask = read_pcd(args.depth, height=rgb.shape[1], width=rgb.shape[2])
    else:
        depth, mask = read_depth_tiff(args.depth)
    if tuple(depth.shape) != tuple(rgb.shape[1:]):
        from dlsr_torch.errors import DataFormatError

        raise DataFormatError(f"the depth is {tuple(depth.shape)} but rgb {args.rgb} is {tuple(rgb.shape[1:])}", args.depth)
    check_depth_values(depth, mask, args.depth)
    check_depth_normals(depth, mask, args.depth)
    negatives = _training_negatives(args.model, model)
    if args.detector == "fast":
        from dlsr_torch.detection.fast import FastDetector as Detector
    else:
        from dlsr_torch.detection.exact import ExactDetector as Detector
    det = Detector(model, **_detector_kwargs(args), **_consensus_kwargs(args)).detect_arrays(rgb, depth, mask)
    det = det.to("cpu")
    ranks = [str(i + 1) for i in range(det.scores.numel())]
    # the best drawn last, so it is on top; each rectangle labelled with its rank, the scores in a legend
    picture = draw_grasps(rgb, det.corners.flip(0), labels=ranks[::-1])
    order = "consensus order" if det.info.get("consensus") else "by score"
    draw_legend(picture, [f"top-{len(ranks)}, {args.detector} ({order})"]
                + [f"{r}: score {s:.2f}" for r, s in zip(ranks, det.scores.tolist())])
    path = save_png(args.out, picture)
    payload = {"detector": args.detector, "overlay": str(path), "n_candidates": det.n_candidates, "seconds": det.seconds,
               "training_negatives": negatives,
               "top_k": [{"rank": i + 1, "score": float(s), "rect": r, "corners": c}
                         for i, (s, r, c) in enumerate(zip(det.scores.tolist(), det.rects.tolist(), det.corners.tolist()))]}
    if args.detector == "fast":  # what the fast detector coded
        payload.update(exact_band=det.info["exact_band"], min_spacing=det.info["min_spacing"], precision=det.info["precision"],
                       n_positions=det.info["n_positions"], gflop=det.info["gflop"], rescored=det.info["rescored"])
    # --learned-sizes: the grid's candidates of (w, h) pairs no training grasp has, left out
    payload.update(learned_sizes=bool(args.learned_sizes), skipped_sizes=det.info["skipped_sizes"])
    if det.info.get("proposals"):  # a cascade: ranked by the proposal model, the best re-scored with the model
        payload["proposals"] = det.info["proposals"]
    if "consensus" in det.info:
        payload["consensus"] = det.info["consensus"]
    _write_json(args.json, payload)
    return 0


def cmd_table1(args: argparse.Namespace) -> int:
    from dlsr_torch.evaluation.tables import load_table_configs, run_recognition_table

    ds = _dataset(args.data, args.depth_source)
    configs = load_table_configs(args.configs, only=args.only.split(",") if args.only else None)
    configs = {name: _with_patch_norm(c, args.patch_norm) for name, c in configs.items()}
    table = run_recognition_table(ds, configs, args.out, split=args.split, n_folds=args.folds, n_inner_folds=args.inner_folds,
                                  grid=grid_from_arguments(args), seed=args.seed, progress=not args.no_progress)
    print((Path(args.out) / f"table_{args.split}.md").read_text())
    print(f"wrote {Path(args.out) / f'table_{args.split}.json'} in {table['seconds']:.0f} s")
    return 0


def cmd_fig5(args: argparse.Namespace) -> int:
    from dlsr_torch.evaluation.tables import run_dictionary_size_sweep
    from dlsr_torch.pipeline import PipelineConfig

    config = PipelineConfig.from_yaml(args.config)
    ds = _dataset(args.data, args.depth_source, config)
    run_dictionary_size_sweep(ds, config, args.sizes, args.out, split=args.split, n_folds=args.folds,
                              n_inner_folds=args.inner_folds, seed=args.seed, progress=not args.no_progress)
    print((Path(args.out) / f"fig5_{args.split}.md").read_text())
    return 0


def _with_augment(config, augment: str | None):
    """``config`` with ``--augment turn,mirror`` (``none``: no copies) replacing its ``augment``."""
    if augment is None:
        return config
    return config.replace(augment=parse_copies(augment))


def _with_patch_norm(config, patch_norm: str | None):
    """``config`` with ``--patch-norm none|center|standardize`` replacing its ``patch_norm``."""
    return config if patch_norm is None else config.replace(patch_norm=patch_norm)


#: how ``cv --task detection`` trains its folds unless told otherwise: Table 2's protocol
#: (BENCHMARKS.md), 20 random and 20 mined non-grasps per training image; a LARS, masked-LARS or
#: masked-OMP model's mining scores the proposal model's best 60 of each image's random
#: candidates (Table 2's NKM-LARS row; ``train``'s ``--mine-top`` default too). On the 80
#: Cornell images, image-wise NKM-N, it gave 85.00 % with them and 68.75 % without (2026-12-25).
#: ``train`` learns from the labelled rectangles (issue 4's contract, the recognizer of Table 1);
#: ``train --random-negatives 20 --hard-negatives 20`` is a Table 2 fold's model.
DETECTION_TRAINING = {"random_negatives": 20, "hard_negatives": 20, "mine_top": 60}


def _with_random_negatives(config, random_negatives: int | None, detection: bool = False):
    """``config`` with ``--random-negatives N`` replacing its ``random_negatives``; not given, the
    detection CV's folds get :data:`DETECTION_TRAINING`'s where the config has none."""
    if random_negatives is None:
        if not detection or config.random_negatives:
            return config
        random_negatives = DETECTION_TRAINING["random_negatives"]
    return config.replace(random_negatives=random_negatives)


_RANDOM_NEGATIVES_HELP = ("per training image, this many random rectangles (the grid's sizes and angles, centres within 40 px of "
                          "a grasp) that fail the rectangle metric against every grasp, as extra non-grasps, replacing the "
                          "config's random_negatives (default: the config's; with cv --task detection, 20 where the config "
                          "has none, Table 2's protocol; 0: none)")


#: dlsr_torch.patches.PATCH_NORMS, spelled out so the parser builds without importing torch (a test keeps them equal)
_PATCH_NORMS = ("none", "center", "standardize")

_PATCH_NORM_HELP = ("normalize each patch on its own, per channel, before ZCA, replacing the config's patch_norm: none, center "
                    "(its mean removed) or standardize (and divided by sqrt(var + patch_norm_eps)); dlsr_torch.patches.normalize_patches")


def parse_copies(text: str) -> list[str]:
    """``"turn,mirror"`` -> ``["turn", "mirror"]``; ``"none"`` -> ``[]`` (the ``--augment`` and
    ``--grid-augment`` syntax; the names are checked where they are used)."""
    return [] if text == "none" else [a for a in text.split(",") if a]


_AUGMENT_HELP = ("symmetry copies of every training crop, replacing the config's augment: turn, mirror, turn,mirror or none "
                 "(dlsr_torch.crops.symmetry)")


def add_grid_arguments(p: argparse.ArgumentParser, scope: str = "") -> None:
    """``--grid-zca-eps`` and ``--grid-augment``: learning settings the nested CV also chooses."""
    p.add_argument("--grid-zca-eps", type=float, nargs="+", metavar="EPS",
                   help=f"{scope}also choose zca_eps among these on the inner folds (one dictionary each)")
    p.add_argument("--grid-augment", action="append", metavar="COPIES",
                   help=f"{scope}also choose the symmetry copies on the inner folds, one option per setting "
                        "(e.g. --grid-augment none --grid-augment turn,mirror; one dictionary each)")


def grid_from_arguments(args: argparse.Namespace):
    """The inner-fold grid of ``cv --task recognition`` and ``table1``: the default one, plus the
    ZCA regularizers and symmetry copies given by ``--grid-zca-eps`` / ``--grid-augment``
    (:func:`add_grid_arguments`)."""
    from dlsr_torch.evaluation.recognition import CVGrid

    augment = tuple(parse_copies(a) for a in (args.grid_augment or []))
    return CVGrid(zca_eps=tuple(args.grid_zca_eps or ()), augment=augment)


#: cv options that only detection reads (dest names; --angles is angles_deg)
def cmd_cv(args: argparse.Namespace) -> int:
    from dlsr_torch.evaluation.recognition import nested_cross_validation
    from dlsr_torch.pipeline import PipelineConfig

    given = _given_flags(args)
    if args.task == "recognition" and given:
        raise _usage_error(f"{', '.join(given)} {'applies' if len(given) == 1 else 'apply'} to --task detection only")
    config = _with_patch_norm(_with_augment(PipelineConfig.from_yaml(args.config), args.augment), args.patch_norm)
    config = _with_random_negatives(config, args.random_negatives, detection=args.task == "detection")
    ds = _dataset(args.data, args.depth_source, config)
    checkpoint = args.checkpoint or (str(_default_checkpoint(args.json)) if args.json else None)
    if args.task == "detection":
        from dlsr_torch.evaluation.detection import detection_cross_validation

        if args.grid_zca_eps or args.grid_augment:
            raise _usage_error("--grid-zca-eps and --grid-augment apply to --task recognition only")

        result = detection_cross_validation(
            ds, config, split=args.split, n_folds=args.folds, detector=args.detector, seed=args.seed,
            checkpoint=checkpoint, progress=not args.no_progress, max_test_images=args.max_test_images,
            hard_negatives=args.hard_negatives, size_prior=args.size_prior, detector_negatives=args.detector_negatives,
            detector_positives=args.detector_positives,
            detector_kwargs=_detector_kwargs(args), consensus=args.consensus, consensus_temperature=args.consensus_temperature,
            proposals=args.proposals,
            mine_top=args.mine_top if args.mine_top is not None else DETECTION_TRAINING["mine_top"] if args.proposals else 0,
        )
        result["config_file"] = str(args.config)
        if not args.verbose:
            for f in result.get("folds", []):
                f.pop("per_image", None)
        _write_json(args.json, result)
        return 0
    result = nested_cross_validation(
        ds, config, split=args.split, n_folds=args.folds, n_inner_folds=args.inner_folds, seed=args.seed,
        checkpoint=checkpoint, progress=not args.no_progress, grid=grid_from_arguments(args),
    )
    result["config_file"] = str(args.config)
    if not args.verbose:
        for f in result["folds"]:
            f.pop("trials", None)
    _write_json(args.json, result)
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from dlsr_torch.export import export
    from dlsr_torch.io import load_model

    # flags of another format are refused, not dropped (an --unfolded conv was a folded one)
    own = {"torchvision": ("arch", "channels", "atoms"), "safetensors": ("unfolded",)}
    stray = [f"--{name}" for fmt, names in own.items() if fmt != args.format for name in names
             if getattr(args, name) not in (None, False)]
    if stray:
        where = "; ".join(f"{', '.join('--' + n for n in names)}: {fmt}" for fmt, names in own.items())
        verb = "does" if len(stray) == 1 else "do"
        raise _usage_error(f"{', '.join(stray)} {verb} not apply to --format {args.format} ({where})")
    model = load_model(args.model)
    options: dict = {}
    if args.format == "torchvision":
        options = {"arch": args.arch or "resnet18", "channels": args.channels}
        if args.atoms:
            try:
                options["atoms"] = [int(a) for a in args.atoms.split(",")]
            except ValueError:
                raise _usage_error(f"--atoms must be comma-separated integers, got {args.atoms!r}") from None
    elif args.format == "safetensors":
        options = {"folded": not args.unfolded}
    if args.without_patch_norm:
        if args.format == "onnx":
            raise _usage_error("--without-patch-norm applies to conv, torchvision and safetensors; "
                               "the onnx graph normalizes each patch itself")
        options["without_patch_norm"] = True
    payload = {"model": str(args.model), **export(model, args.format, args.out, **options)}
    _write_json(args.json, payload)
    return 0


# --------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dlsr-grasp", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="verb", required=True, metavar="VERB")

    p = sub.add_parser("data-info", help="count images, rectangles and objects of a Cornell-layout root")
    p.add_argument("--data", required=True, help="Cornell-layout root (folders 01/..10/ or flat)")
    p.add_argument("--json", help="write the counts to this JSON file")
    p.add_argument("--check", action="store_true",
                   help="also read every image (RGB and depth, as training does) and list those that fail, with the file "
                        "and the reason, under \"check\"; exit status 1 if any does (ASCII point clouds: about 0.6 s each)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar for --check")
    _add_depth_source(p)
    p.set_defaults(func=cmd_data_info)

    p = sub.add_parser("synth", help="write a synthetic RGB-D grasp dataset in the Cornell layout")
    p.add_argument("--out", required=True)
    p.add_argument("--n", type=int, default=100, help="number of images")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--depth-format", default="tiff", choices=["tiff", "pcd", "both"])
    p.add_argument("--json", help="write the dataset summary to this JSON file")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("draw", help="render an image with its grasp rectangles to PNG")
    p.add_argument("--depth-source", default=None, choices=["auto", "tiff", "pcd"],
                   help="accepted as the other verbs take it, but draw reads no depth: it has no effect (a note says so)")
    p.add_argument("--data", help="Cornell-layout root")
    p.add_argument("--id", help="image id, e.g. 0100 (default: the first image)")
    p.add_argument("--rgb", help="an RGB png, instead of --data")
    p.add_argument("--pos", help="a cpos.txt rectangles file, with --rgb")
    p.add_argument("--neg", help="a cneg.txt rectangles file, with --rgb")
    p.add_argument("--which", default="both", choices=["pos", "neg", "both"])
    p.add_argument("--out", required=True, help="output PNG")
    p.set_defaults(func=cmd_draw)

    p = sub.add_parser("train", help="learn a recognition model on every labelled rectangle of a root (with "
                                     "--random-negatives 20 --hard-negatives 20: the detection model of Table 2's folds)")
    _add_depth_source(p)
    p.add_argument("--data", required=True, help="Cornell-layout root")
    p.add_argument("--config", required=True, help="YAML config, e.g. configs/recognition/nkm_n.yaml")
    p.add_argument("--out", required=True, help="model folder to write")
    p.add_argument("--n-components", type=int, help="override the dictionary size d")
    p.add_argument("--augment", help=_AUGMENT_HELP)
    p.add_argument("--patch-norm", choices=_PATCH_NORMS, help=_PATCH_NORM_HELP)
    p.add_argument("--random-negatives", type=_count, default=None, help=_RANDOM_NEGATIVES_HELP)
    p.add_argument("--hard-negatives", type=_count, default=0,
                   help="then mine N non-grasps per image, the model's highest-scoring of 300 random ones near its grasps, and "
                        "refit the SVM, as cv --task detection trains each fold (Table 2's models: --random-negatives 20 "
                        "--hard-negatives 20); default 0: the labelled rectangles only")
    p.add_argument("--mine-top", type=_count, default=None,
                   help="with --hard-negatives, for LARS, masked LARS and masked OMP configs: the proposal model ranks each "
                        "image's random candidates and the model scores its best N (default 60 for those, as Table 2's "
                        "NKM-LARS row; 0: the model scores them all)")
    p.add_argument("--json", help="write the training summary to this JSON file")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    _add_device(p)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("evaluate", help="score a trained model on a root: recognition accuracy, or with --task detection "
                                        "top-1 detection accuracy under the rectangle metric")
    _add_depth_source(p)
    p.add_argument("--task", default="recognition", choices=["recognition", "detection"], help=_TASK_HELP)
    p.add_argument("--model", required=True, help="model folder written by train")
    p.add_argument("--data", required=True, help="Cornell-layout root")
    p.add_argument("--detector", default="fast", choices=["fast", "exact"], help=_DETECTOR_HELP)
    p.add_argument("--top-k", type=int, default=None, help=_TOP_K_HELP)
    p.add_argument("--rescore-top", type=_count, default=0, help="fast detector: re-score the best K candidates exactly")
    p.add_argument("--size-prior", type=_weight, default=1.0,
                   help="detection: weight of the (w, h) prior stored with the model by `train` (0: SVM score alone)")
    _add_detection_args(p)
    p.add_argument("--per-image", action="store_true", help="with --task detection: keep per-image results in the JSON")
    p.add_argument("--json", help="write the result to this JSON file")
    p.add_argument("--no-progress", action="store_true")
    _add_device(p)
    p.set_defaults(func=cmd_evaluate)
    _defer_defaults(p, _EVALUATE_DETECTION_DESTS)

    p = sub.add_parser("detect", help="detect grasps in one RGB-D image and draw the best ones")
    p.add_argument("--model", required=True, help="model folder written by train")
    p.add_argument("--rgb", required=True, help="RGB png")
    p.add_argument("--depth", required=True,
                   help="depth TIFF (float metres, or uint16 millimetres) or Cornell point cloud pcdXXXX.txt (.pcd also read)")
    p.add_argument("--detector", default="fast", choices=["fast", "exact"], help=_DETECTOR_HELP.removeprefix("with --task detection: "))
    p.add_argument("--top-k", type=int, default=None, help="how many rectangles to return and draw (default: the detector's, 5)")
    p.add_argument("--rescore-top", type=_count, default=0, help="fast detector: re-score the best K candidates exactly")
    p.add_argument("--size-prior", type=_weight, default=1.0,
                   help="detection: weight of the (w, h) prior stored with the model by `train` (0: SVM score alone)")
    _add_detection_args(p)
    p.add_argument("--out", required=True, help="overlay PNG to write")
    p.add_argument("--json", help="write the top-k rectangles and scores to this JSON file")
    _add_device(p)
    p.set_defaults(func=cmd_detect)

    p = sub.add_parser("cv", help="cross-validated accuracy of a config: nested recognition CV (Table 1) or, with --task "
                                  "detection, detection CV under the rectangle metric (Table 2)")
    _add_depth_source(p)
    p.add_argument("--task", default="recognition", choices=["recognition", "detection"], help=_TASK_HELP)
    p.add_argument("--data", required=True, help="Cornell-layout root")
    p.add_argument("--config", required=True, help="YAML config, e.g. configs/recognition/nkm_n.yaml")
    p.add_argument("--split", default="image", choices=["image", "object"],
                   help="image-wise folds (default) or object-wise: no object in two folds (cgd_objects.txt)")
    p.add_argument("--folds", type=int, default=5, help="outer folds (default 5, at least 2)")
    p.add_argument("--inner-folds", type=int, default=5, help="inner folds for hyper-parameter choice")
    p.add_argument("--augment", help=_AUGMENT_HELP)
    p.add_argument("--patch-norm", choices=_PATCH_NORMS, help=_PATCH_NORM_HELP)
    p.add_argument("--random-negatives", type=_count, default=None, help=_RANDOM_NEGATIVES_HELP)
    add_grid_arguments(p, "with --task recognition: ")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="write the result to this JSON file")
    p.add_argument("--checkpoint", help="resume file (default: OUT.ckpt.json beside --json)")
    p.add_argument("--verbose", action="store_true", help="keep every inner-fold trial (per-image detections) in the JSON")
    p.add_argument("--detector", default="fast", choices=["fast", "exact"], help=_DETECTOR_HELP)
    p.add_argument("--top-k", type=int, default=None, help=_TOP_K_HELP)
    p.add_argument("--rescore-top", type=_count, default=0, help="fast detector: re-score the best K candidates exactly")
    p.add_argument("--proposals", type=int, default=0,
                   help="with --task detection --detector fast, for LARS, masked LARS and masked OMP configs: a cascade, a "
                        "proposal model per fold ranking the grid and the model re-scoring its best N (at least --consensus)")
    p.add_argument("--mine-top", type=_count, default=None,
                   help="with --proposals and --hard-negatives: the mining runs the cascade too, the proposal model ranking each "
                        "training image's random candidates and the model scoring its best N (default 60 with --proposals, "
                        "Table 2's NKM-LARS row; 0: the model scores them all)")
    p.add_argument("--max-test-images", type=int, default=None, help="with --task detection: detect on at most this many test images per fold (the first; each fold names the others in test_images_left_out)")
    p.add_argument("--size-prior", type=_weight, default=1.0,
                   help="with --task detection: weight of the (w, h) prior fitted on each fold's training grasps (0: SVM score alone)")
    p.add_argument("--hard-negatives", type=_count, default=DETECTION_TRAINING["hard_negatives"],
                   help="with --task detection: per training image, add this many mined non-grasps and refit the SVM "
                        "(default 20, Table 2's protocol; 0: none)")
    p.add_argument("--detector-negatives", type=int, default=0,
                   help="with --task detection: then add the fold's fast detector's N best false positives per training image and refit")
    p.add_argument("--detector-positives", type=int, default=0,
                   help="with --detector-negatives: also that detector's N best correct candidates (rectangle metric) per training image, as positives")
    _add_detection_args(p)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_cv)
    _defer_defaults(p, _CV_DETECTION_DESTS)

    p = sub.add_parser("table1", help="Table 1: nested-CV recognition accuracy of every learner x coder")
    _add_depth_source(p)
    p.add_argument("--data", required=True)
    p.add_argument("--configs", default="configs/recognition", help="folder of <learner>_<coder>.yaml")
    p.add_argument("--only", help="comma-separated combinations, e.g. nkm_n,nkm_lars (default: all 36)")
    p.add_argument("--split", default="image", choices=["image", "object"])
    p.add_argument("--folds", type=int, default=5)
    p.add_argument("--inner-folds", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output folder (JSON, markdown, resume checkpoints)")
    p.add_argument("--patch-norm", choices=_PATCH_NORMS, help=_PATCH_NORM_HELP)
    add_grid_arguments(p)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_table1)

    p = sub.add_parser("fig5", help="Fig. 5: nested-CV accuracy against the dictionary size")
    _add_depth_source(p)
    p.add_argument("--data", required=True)
    p.add_argument("--config", default="configs/recognition/nkm_n.yaml")
    p.add_argument("--sizes", type=int, nargs="+", default=[25, 50, 100, 200, 300, 400])
    p.add_argument("--split", default="image", choices=["image", "object"])
    p.add_argument("--folds", type=int, default=5)
    p.add_argument("--inner-folds", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_fig5)

    p = sub.add_parser("demo", help="the main job on the embedded synthetic default")
    p.add_argument("--out", default="demo_out", help="output folder (default: ./demo_out)")
    p.add_argument("--n", type=int, default=36, help="number of synthetic scenes")
    p.add_argument("--test", type=int, default=6, help="how many of them are held out for detection")
    p.add_argument("--n-components", type=int, default=100, help="dictionary size d of the demo model")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("export", help="write a trained model as a conv, a torchvision first layer, safetensors or ONNX")
    p.add_argument("--model", required=True, help="model folder written by train")
    p.add_argument("--format", required=True, choices=["conv", "torchvision", "safetensors", "onnx"])
    p.add_argument("--out", required=True, help="file to write, e.g. conv.pt, resnet18.pt, layer.safetensors, scorer.onnx")
    p.add_argument("--arch", help="torchvision: the model whose conv1/bn1 take the atoms (default: resnet18)")
    p.add_argument("--channels", choices=["replace", "rgb"], help="torchvision: replace conv1 by an 8-input conv, or keep 3 "
                   "inputs and use the atoms' R, G, B slice (required: conv1 takes 3 channels, the atoms 8)")
    p.add_argument("--atoms", help="torchvision: comma-separated atom indices for conv1's filters (default: the first 64)")
    p.add_argument("--unfolded", action="store_true", help="safetensors: store standardization, ZCA and dictionary, not the folded conv")
    p.add_argument("--without-patch-norm", action="store_true",
                   help="conv, torchvision, safetensors: export a model that normalizes each patch (patch_norm, as the "
                        "configs/recognition models do) all the same; the conv is then its map with each patch centred, not divided "
                        "by its spread (the metadata says so); onnx keeps the normalization and needs no flag")
    p.add_argument("--json", help="write the summary to this JSON file")
    p.set_defaults(func=cmd_export)
    return parser


def _add_device(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default="cpu",
                   help="where the model computes: cpu (default), cuda, cuda:1, mps, ...; checked before any work, and an "
                        "error names a device that cannot be used here (images are read on the CPU and moved there)")


def _device(args: argparse.Namespace):
    """``--device`` as a checked torch.device (a DeviceError naming the flag otherwise)."""
    from dlsr_torch.errors import resolve_device

    return resolve_device(args.device, "--device")


def _add_depth_source(p: argparse.ArgumentParser) -> None:
    p.add_argument("--depth-source", default="auto", choices=["auto", "tiff", "pcd"],
                   help="which depth each image is read from: auto (the d.tiff when present, else the point cloud pcdXXXX.txt), tiff, or pcd (the cloud: pixels without a point stay masked, where the tiff may be filled in)")


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _show_warnings()
    from dlsr_torch.errors import DLSRError

    try:
        _check_outputs(args)
        return int(args.func(args) or 0)
    except (DLSRError, OSError) as exc:  # OSError: a file that cannot be read or written (named by it)
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
