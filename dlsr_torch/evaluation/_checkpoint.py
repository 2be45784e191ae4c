"""Checkpoint files of resumable cross-validation runs."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def write_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Write ``state`` as JSON atomically (a temporary file, then a rename), so an interrupted
    run never leaves a half-written checkpoint behind."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(state, indent=1))
    tmp.replace(path)


_FIRST_DATA_KEYS = ("n_images", "sha1")  # what every fingerprint has held: always checked


def _depth_files_read(dataset) -> dict[str, Any] | None:
    """Which depth file each image of a Cornell-layout dataset is read from: ``n_tiff`` and
    ``n_pcd`` (images read from a ``pcdXXXXd.tiff`` / a point cloud ``pcdXXXX.txt``), ``n_none``
    (neither exists) and a SHA-1 of the files' paths under the root, image by image. None for a
    dataset without :meth:`~dlsr_torch.data.CornellDataset.depth_path` and a ``depth_source``."""
    import hashlib

    if not isinstance(getattr(dataset, "depth_source", None), str) or not hasattr(dataset, "depth_path"):
        return None
    root = Path(dataset.root)
    h = hashlib.sha1()
    counts = {"n_tiff": 0, "n_pcd": 0, "n_none": 0}
    for i in range(len(dataset)):
        path = dataset.depth_path(i)  # the file dataset[i] reads
        kind = "none" if path is None else "tiff" if path == dataset.paths(i)["tiff"] else "pcd"
        counts[f"n_{kind}"] += 1
        h.update(f"{'-' if path is None else path.relative_to(root).as_posix()}\n".encode())
    return {**counts, "sha1": h.hexdigest()}


def data_fingerprint(dataset) -> dict[str, Any]:
    """What a checkpoint records of the data it was computed on: ``n_images``, a SHA-1 of the
    image ids and every labelled rectangle (:meth:`~dlsr_torch.data.CornellDataset.rectangles`,
    read without decoding an image; other datasets: their samples' ids and rectangles), and,
    where the dataset has them, a SHA-1 of its ``object_ids`` (the object-wise folds follow
    them), its ``depth_source`` (a tiff and a point cloud give other depths), its ``root``
    (resolved, absolute) and the depth file each image is read from (``depth_files``:
    :func:`_depth_files_read`; with ``auto``, a tiff added beside a cloud changes it). A run
    resumed on other data (another root, an edited label or mapping file, another depth reader
    or other depth files) is then refused instead of reporting the old folds as its own."""
    import hashlib

    h = hashlib.sha1()
    n = len(dataset)
    ids = getattr(dataset, "image_ids", None)
    for i in range(n):
        if hasattr(dataset, "rectangles"):
            pos, neg = dataset.rectangles(i)
            image_id = ids[i] if ids is not None else str(i)
        else:
            sample = dataset[i]
            pos, neg, image_id = sample.positives, sample.negatives, getattr(sample, "image_id", str(i))
        h.update(str(image_id).encode())
        for r in (pos, neg):
            h.update(str(tuple(r.shape)).encode())
            h.update(r.detach().to("cpu").double().contiguous().numpy().tobytes())
    out: dict[str, Any] = {"n_images": n, "sha1": h.hexdigest()}
    objects = getattr(dataset, "object_ids", None)
    if objects is not None:
        out["objects_sha1"] = hashlib.sha1(json.dumps([None if o is None else int(o) for o in objects]).encode()).hexdigest()
    source = getattr(dataset, "depth_source", None)
    if isinstance(source, str):
        out["depth_source"] = source
    root = getattr(dataset, "root", None)
    if root is not None:
        out["root"] = str(Path(root).resolve())
    depth = _depth_files_read(dataset)
    if depth is not None:
        out["depth_files"] = depth
    return out


def _data_differences(previous: dict[str, Any], now: dict[str, Any]) -> str:
    """What differs between two fingerprints (:func:`data_fingerprint`), in words."""
    said = []
    for key in sorted(set(previous) | set(now), key=lambda k: (k not in ("root", "depth_source", "depth_files"), k)):
        old, new = previous.get(key), now.get(key)
        if old == new:
            continue
        if key == "root":
            said.append(f"root {old} in the checkpoint, {new} now")
        elif key == "depth_source":
            said.append(f"depth_source {old!r} in the checkpoint, {new!r} now")
        elif key == "depth_files" and isinstance(old, dict) and isinstance(new, dict):
            def files(d):
                return f"{d.get('n_tiff')} tiff, {d.get('n_pcd')} point cloud" + (f", {d['n_none']} none" if d.get("n_none") else "")

            same = "the same counts, other files" if {k: v for k, v in old.items() if k != "sha1"} == \
                {k: v for k, v in new.items() if k != "sha1"} else f"{files(old)} in the checkpoint, {files(new)} now"
            said.append(f"the depth files read ({same})")
        elif key == "n_images":
            said.append(f"n_images {old} in the checkpoint, {new} now")
        elif key == "sha1":
            said.append("the image ids or rectangles")
        elif key == "objects_sha1":
            said.append("the object mapping")
        else:
            said.append(key)
    return "; ".join(said)


def resume_folds(path: Path | None, state: dict[str, Any], keys: tuple[str, ...], defaults: dict[str, Any] | None = None) -> dict[str, Any]:
    """The finished folds recorded in the checkpoint at ``path`` (none if it does not exist).

    ``defaults``: the value a key had before it existed, for checkpoints written without it.
    Likewise a ``config`` (a :class:`~dlsr_torch.pipeline.PipelineConfig` dict) written before
    some pipeline option existed reads as having that option's default, since a new option's
    default keeps the behaviour from before it. A ``data`` key (:func:`data_fingerprint`)
    absent from an older checkpoint is not checked.

    Raises:
        ConfigError: the checkpoint was written by a run whose ``keys`` (config, split, folds,
            grid, seed, data, ...) differ from ``state``'s.
        DataFormatError: the checkpoint is not a readable JSON object with ``folds``.
    """
    from dlsr_torch.errors import ConfigError, DataFormatError

    if path is None or not path.is_file():
        return {}
    try:
        previous = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataFormatError(f"cannot read this checkpoint ({exc.__class__.__name__}: {exc}); remove it to start the run afresh", path) from exc
    if not isinstance(previous, dict) or not isinstance(previous.get("folds"), dict):
        raise DataFormatError("not a cross-validation checkpoint (a JSON object with 'folds'); remove it to start the run afresh", path)
    broken = [k for k, f in previous["folds"].items() if not isinstance(f, dict) or not isinstance(f.get("accuracy"), (int, float))]
    if broken:
        raise DataFormatError(f"fold(s) {', '.join(broken)} of this checkpoint have no accuracy; remove it to start the run afresh", path)
    defaults = dict(defaults or {})
    if "data" in keys:
        defaults.setdefault("data", state["data"])
        if isinstance(previous.get("data"), dict) and isinstance(state["data"], dict):
            # the entries a fingerprint gained later (objects_sha1, depth_source, root, depth_files) are checked
            # only where both sides have them: a checkpoint written before them, or data
            # without object ids or a depth reader (samples in a list), is not refused for them
            prev, now = previous["data"], state["data"]
            previous["data"] = {k: v for k, v in prev.items() if k in _FIRST_DATA_KEYS or k in now}
            state = {**state, "data": {k: v for k, v in now.items() if k in _FIRST_DATA_KEYS or k in prev}}
    if "config" in keys and isinstance(previous.get("config"), dict):
        from dlsr_torch.pipeline import PipelineConfig

        base = PipelineConfig().to_dict()
        previous["config"] = {**{k: v for k, v in base.items() if k not in previous["config"]}, **previous["config"]}
    differ = [k for k in keys if previous.get(k, defaults.get(k)) != state[k]]
    if differ:
        detail = ""
        if "data" in differ and isinstance(previous.get("data"), dict) and isinstance(state["data"], dict):
            detail = f": {_data_differences(previous['data'], state['data'])}"
        raise ConfigError(f"checkpoint {path} belongs to another run ({', '.join(differ)} differ{detail}); remove it or pick another path")
    return previous["folds"]


def pending_folds(outer, done: dict[str, Any], stop_after: int | None = None):
    """``(k, train_images, test_images)`` of the outer folds not in ``done`` (a checkpoint's
    ``folds``), stopping after ``stop_after`` of them (to test resuming)."""
    computed = 0
    for k, (train_img, test_img) in enumerate(outer):
        if str(k) in done:
            continue
        if stop_after is not None and computed >= stop_after:
            return
        yield k, train_img, test_img
        computed += 1


def fold_bar(enabled: bool, total: int, done: int, desc: str):
    """A tqdm bar over outer folds that starts at the folds already done, or None."""
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=done, desc=desc, unit="fold")
