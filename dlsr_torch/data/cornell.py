"""The Cornell Grasping Dataset (Jiang, Moseson, Saxena, "Efficient grasping from RGBD images:
Learning using a new rectangle representation", ICRA 2011) as a lazy torch ``Dataset``.

Layout of ``root`` (the dataset as downloaded, or a flat folder of the same files)::

    root/01/pcd0100r.png  pcd0100cpos.txt  pcd0100cneg.txt  pcd0100d.tiff and/or pcd0100.txt
    root/02/...           (folders 01/ ... 10/, ids 0100-0949 and 1000-1034)
    root/cgd_objects.txt  (or processedData/z.txt, in root or its parent; optional)

The constructor lists the files and reads the small rectangle files (and the mapping); images
and depth are decoded only in ``__getitem__``. Rectangles with NaN corners are dropped and the
dataset emits one :class:`~dlsr_torch.errors.DroppedRectangleWarning` summarising them.
"""

from __future__ import annotations

import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
from torch.utils.data import Dataset

from dlsr_torch.data.images import check_depth_normals, check_depth_values, read_depth_tiff, read_rgb
from dlsr_torch.data.mapping import find_mapping_file, read_object_mapping
from dlsr_torch.data.pcd import read_pcd
from dlsr_torch.data.rectangles_io import (
    RECTANGULARITY_TOLERANCE,
    RectangleStats,
    dropped_rectangles_message,
    read_rectangles,
)
from dlsr_torch.errors import ConfigError, DataFormatError, DataWarning, DroppedRectangleWarning
from dlsr_torch.geometry.formats import rectangularity_error

__all__ = ["GraspSample", "CornellDataset", "DepthSource"]

DepthSource = Literal["auto", "tiff", "pcd"]
#: the files of one Cornell image: ``pcdXXXX`` + ``r.png`` (RGB), ``cpos.txt`` / ``cneg.txt``
#: (rectangles), ``d.tiff`` (depth) or ``.txt`` (point cloud); group 1 the id, group 2 the kind
CORNELL_FILE_NAME = re.compile(r"^pcd(\d{4})(r\.png|cpos\.txt|cneg\.txt|d\.tiff|\.txt)$")


@dataclass
class GraspSample:
    """One image of a Cornell-layout dataset.

    Attributes:
        image_id: the 4-digit id, e.g. ``"0100"``.
        rgb: ``(3, H, W)`` uint8 colour, RGB order.
        depth: ``(H, W)`` float32 depth in metres, 0 where missing.
        depth_mask: ``(H, W)`` bool, True where ``depth`` is valid.
        positives: ``(Np, 4, 2)`` float64 graspable rectangles (corners, see
            :mod:`dlsr_torch.geometry.formats`).
        negatives: ``(Nn, 4, 2)`` float64 non-graspable rectangles.
        object_id: the object shown, from the mapping file; None without one.
        category: the object's category (e.g. ``"Remote_Controller"``); None without a mapping.
        rgb_path, depth_path, positives_path, negatives_path: the files read.
    """

    image_id: str
    rgb: torch.Tensor
    depth: torch.Tensor
    depth_mask: torch.Tensor
    positives: torch.Tensor
    negatives: torch.Tensor
    object_id: int | None
    category: str | None
    rgb_path: Path
    depth_path: Path
    positives_path: Path
    negatives_path: Path


def _png_size(path: Path) -> tuple[int, int] | None:
    """``(width, height)`` from a PNG's IHDR chunk (the first 24 bytes), without decoding it;
    None when the file is not a readable PNG (reading the image then raises, naming it)."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError:
        return None
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


class CornellDataset(Dataset):
    """Lazy dataset over a Cornell-layout folder; items are :class:`GraspSample`.

    Args:
        root: the dataset folder (with ``01/`` ... ``10/`` or the files directly).
        depth_source: ``"tiff"`` reads ``pcdXXXXd.tiff``, ``"pcd"`` the point cloud
            ``pcdXXXX.txt`` (missing pixels masked), ``"auto"`` the tiff when present, else the
            cloud.
        mapping_path: the object mapping; default: ``cgd_objects.txt`` or
            ``processedData/z.txt`` in ``root`` or its parent when present. Without a mapping,
            ``object_id`` and ``category`` are None.
        tolerance: rectangularity error above which a rectangle is reported as not rectangular
            (it is kept).

    Raises:
        DataFormatError: no ``pcdXXXXr.png`` under ``root``; a rectangle file malformed; an id
            present twice; an image id the mapping file does not list.
        ConfigError: unknown ``depth_source``.

    Warns:
        DataWarning: a ``cpos`` / ``cneg`` file is missing (read as no rectangles of that kind,
            counted); files of an image id without its ``pcdXXXXr.png`` (skipped, counted; the
            ids are in ``skipped_ids``).
        DroppedRectangleWarning: rectangles dropped or not rectangular, counted per file.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        depth_source: DepthSource = "auto",
        mapping_path: str | os.PathLike | None = None,
        tolerance: float = RECTANGULARITY_TOLERANCE,
    ):
        if depth_source not in ("auto", "tiff", "pcd"):
            raise ConfigError(f"depth_source must be 'auto', 'tiff' or 'pcd', got {depth_source!r}")
        self.root = Path(root)
        self.depth_source = depth_source
        if not self.root.is_dir():
            raise DataFormatError("dataset root is not a folder", self.root)

        found: dict[str, Path] = {}
        others: dict[str, Path] = {}  # an image's other files, to find those without an RGB image
        for folder in [self.root, *sorted(p for p in self.root.iterdir() if p.is_dir())]:
            for entry in folder.iterdir():
                match = CORNELL_FILE_NAME.match(entry.name)
                if match is None:
                    continue
                if match.group(2) != "r.png":
                    others.setdefault(match.group(1), entry)
                    continue
                image_id = match.group(1)
                if image_id in found:
                    raise DataFormatError(f"image id {image_id} appears twice: {found[image_id]} and {entry}", self.root)
                found[image_id] = entry
        if not found:
            raise DataFormatError(
                "no Cornell images (pcdXXXXr.png) found in this folder or its subfolders 01/ ... 10/; "
                "point root at the downloaded dataset",
                self.root,
            )
        self._ids = sorted(found)
        self._folders = [found[i].parent for i in self._ids]
        orphans = sorted(set(others) - set(found))
        if orphans:
            shown = ", ".join(str(others[i].relative_to(self.root)) for i in orphans[:5]) + (" ..." if len(orphans) > 5 else "")
            warnings.warn(
                f"{self.root}: {len(orphans)} image id(s) have files but no RGB image pcdXXXXr.png and are skipped ({shown})",
                DataWarning,
                stacklevel=2,
            )
        self.skipped_ids = orphans

        stats: list[RectangleStats] = []
        self._positives: list[torch.Tensor] = []
        self._negatives: list[torch.Tensor] = []
        missing: list[str] = []
        for image_id, folder in zip(self._ids, self._folders):
            size = _png_size(found[image_id])  # (W, H) from the header, once per image
            for kind, store in (("cpos", self._positives), ("cneg", self._negatives)):
                path = folder / f"pcd{image_id}{kind}.txt"
                if not path.exists():  # no labels of this kind: counted, read as none
                    missing.append(path.name)
                    store.append(torch.zeros(0, 4, 2, dtype=torch.float64))
                    stats.append(RectangleStats(path=str(path), missing=True))
                    continue
                rects, s = read_rectangles(path, tolerance=tolerance, warn=False)
                if size is not None and rects.shape[0]:
                    x, y = rects[..., 0], rects[..., 1]
                    on = (x >= 0) & (x < size[0]) & (y >= 0) & (y < size[1])
                    s.n_off_image = int((~on.all(dim=1)).sum())  # a corner off the image (counted, for data-info)
                    # a rectangle whose centre is off the image crops padding alone: dropped, counted
                    c = rects.mean(dim=1)
                    inside = (c[:, 0] >= 0) & (c[:, 0] < size[0]) & (c[:, 1] >= 0) & (c[:, 1] < size[1])
                    if not bool(inside.all()):
                        s.n_outside = int((~inside).sum())
                        s.n_kept -= s.n_outside
                        rects = rects[inside]
                        # counted among the kept only if still kept: a dropped one is counted once
                        s.n_not_rectangular = int((rectangularity_error(rects) > tolerance).sum())
                store.append(rects)
                stats.append(s)
        self._stats = stats
        message = dropped_rectangles_message(stats, tolerance)
        if message:
            warnings.warn(f"{self.root}: {message}", DroppedRectangleWarning, stacklevel=2)
        if missing:
            shown = ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else "")
            warnings.warn(f"{self.root}: {len(missing)} rectangle file(s) missing, read as no rectangles ({shown})",
                          DataWarning, stacklevel=2)

        self.mapping_path = Path(mapping_path) if mapping_path is not None else find_mapping_file(self.root)
        self._objects: list[tuple[int, str] | tuple[None, None]]
        if self.mapping_path is None:
            self._objects = [(None, None)] * len(self._ids)
        else:
            mapping = read_object_mapping(self.mapping_path)
            unknown = [i for i in self._ids if i not in mapping]
            if unknown:
                shown = ", ".join(unknown[:10]) + (" ..." if len(unknown) > 10 else "")
                raise DataFormatError(
                    f"unknown mapping id: {len(unknown)} image id(s) are not in the mapping file ({shown}); "
                    "the mapping file found (cgd_objects.txt or processedData/z.txt, in the root or its parent) is not "
                    "this dataset's: replace it, or pass the right one with CornellDataset(mapping_path=...)",
                    self.mapping_path,
                )
            self._objects = [mapping[i] for i in self._ids]

    # ------------------------------------------------------------------ listing, no decoding
    def __len__(self) -> int:
        return len(self._ids)

    @property
    def image_ids(self) -> list[str]:
        """The 4-digit image ids, sorted."""
        return list(self._ids)

    @property
    def object_ids(self) -> list[int | None]:
        """The object of each image (None without a mapping), in :attr:`image_ids` order."""
        return [o for o, _ in self._objects]

    @property
    def categories(self) -> list[str | None]:
        """The category of each image (None without a mapping)."""
        return [c for _, c in self._objects]

    def index_of(self, image_id: str) -> int:
        """Position of ``image_id`` (e.g. ``"0100"``) in the dataset."""
        try:
            return self._ids.index(image_id)
        except ValueError:
            raise KeyError(f"image id {image_id!r} is not in the dataset at {self.root}") from None

    def rectangles(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Positive ``(Np, 4, 2)`` and negative ``(Nn, 4, 2)`` float64 rectangles of image ``i``,
        without reading the image."""
        i = self._check_index(i)
        return self._positives[i].clone(), self._negatives[i].clone()

    def summary(self) -> dict[str, int | None]:
        """Counts over the dataset, without decoding any image.

        Returns:
            ``n_images``, ``n_positive``, ``n_negative`` (kept rectangles), ``n_dropped``
            (rectangles with NaN corners, no convex quadrilateral, or the centre off the image) and ``n_objects`` (distinct object ids; None without a
            mapping). Rectangles kept although not rectangular are counted by
            :meth:`rectangle_stats`.
        """
        has_mapping = self.mapping_path is not None
        return {
            "n_images": len(self._ids),
            "n_positive": sum(int(p.shape[0]) for p in self._positives),
            "n_negative": sum(int(n.shape[0]) for n in self._negatives),
            "n_dropped": sum(s.n_nan + s.n_unscorable + s.n_outside for s in self._stats),
            "n_objects": len({o for o, _ in self._objects}) if has_mapping else None,
        }

    def depth_files(self) -> dict[str, Any]:
        """Which depth file each image has, without reading one: ``n_tiff``, ``n_pcd`` (images
        with a ``d.tiff`` / a point cloud ``.txt``; an image may have both) and ``without_depth``,
        the ids whose depth this dataset's ``depth_source`` cannot read (reading them raises)."""
        n_tiff = n_pcd = 0
        without: list[str] = []
        for i, image_id in enumerate(self._ids):
            paths = self.paths(i)
            tiff, pcd = paths["tiff"].is_file(), paths["pcd"].is_file()
            n_tiff += tiff
            n_pcd += pcd
            read = self.depth_path(i)
            if read is None or not read.is_file():
                without.append(image_id)
        return {"depth_source": self.depth_source, "n_tiff": n_tiff, "n_pcd": n_pcd, "without_depth": without}

    def unreadable(self, progress=None) -> list[dict[str, str]]:
        """Read every image as ``self[i]`` does (RGB, depth, the checks of their sizes and depth
        values) and return one entry per image that fails: ``{"id", "path", "error"}``, the
        file and the reason as the :class:`~dlsr_torch.errors.DataFormatError` (or ``OSError``)
        that reading it raised; ``[]`` when every image reads. Where ``self[i]`` stops at the
        first bad file, this lists them all, for a check before a long run (``dlsr-grasp
        data-info --check``). About 20 ms per image with TIFF depth, 0.6 s with an ASCII point cloud.

        Args:
            progress: None, or a callable wrapping the range of indices (a progress bar).
        """
        indices = range(len(self._ids))
        bad: list[dict[str, str]] = []
        for i in (progress(indices) if progress is not None else indices):
            try:
                self[i]
            except DataFormatError as err:
                bad.append({"id": self._ids[i], "path": err.path or "", "error": str(err)})
            except OSError as err:  # a file that exists but cannot be opened (permissions, I/O)
                bad.append({"id": self._ids[i], "path": os.fspath(err.filename or ""), "error": f"{type(err).__name__}: {err}"})
        return bad

    def rectangle_stats(self) -> list[RectangleStats]:
        """What reading each rectangle file found (kept, NaN-dropped, not rectangular), in
        image order, positives before negatives."""
        return list(self._stats)

    def paths(self, i: int) -> dict[str, Path]:
        """The files of image ``i``: ``rgb``, ``tiff``, ``pcd``, ``positives``, ``negatives``
        (the depth files may not exist)."""
        i = self._check_index(i)
        folder, image_id = self._folders[i], self._ids[i]
        return {
            "rgb": folder / f"pcd{image_id}r.png",
            "tiff": folder / f"pcd{image_id}d.tiff",
            "pcd": folder / f"pcd{image_id}.txt",
            "positives": folder / f"pcd{image_id}cpos.txt",
            "negatives": folder / f"pcd{image_id}cneg.txt",
        }

    def depth_path(self, i: int) -> Path | None:
        """The depth file ``self[i]`` reads, by ``depth_source``: the ``d.tiff`` or the point
        cloud ``.txt`` (which may not exist; reading then raises), and with ``auto`` the tiff
        where it exists, else the cloud, else None (neither exists)."""
        paths = self.paths(i)
        if self.depth_source != "auto":
            return paths["tiff" if self.depth_source == "tiff" else "pcd"]
        return next((paths[k] for k in ("tiff", "pcd") if paths[k].is_file()), None)

    def _check_index(self, i: int) -> int:
        n = len(self._ids)
        if not -n <= i < n:
            raise IndexError(f"index {i} out of range for a dataset of {n} images")
        return i % n

    # ------------------------------------------------------------------ decoding
    def __getitem__(self, i: int) -> GraspSample:
        i = self._check_index(i)
        paths = self.paths(i)
        rgb = read_rgb(paths["rgb"])
        depth_path = self.depth_path(i)
        if depth_path is None:
            raise DataFormatError(
                f"no depth for image {self._ids[i]}: neither {paths['tiff']} nor {paths['pcd']} exists",
                paths["rgb"].parent,
            )
        height, width = rgb.shape[1:]
        if depth_path == paths["tiff"]:
            depth, mask = read_depth_tiff(depth_path)
        else:
            depth, mask = read_pcd(depth_path, height=height, width=width)
        if tuple(depth.shape) != (height, width):
            raise DataFormatError(
                f"depth is {depth.shape[0]}x{depth.shape[1]} but the RGB image {paths['rgb'].name} is "
                f"{height}x{width}; the two must be registered pixel to pixel",
                depth_path,
            )
        check_depth_values(depth, mask, depth_path)
        check_depth_normals(depth, mask, depth_path)  # the channels need a normal somewhere (data-info --check too)
        object_id, category = self._objects[i]
        return GraspSample(
            image_id=self._ids[i],
            rgb=rgb,
            depth=depth,
            depth_mask=mask,
            positives=self._positives[i].clone(),
            negatives=self._negatives[i].clone(),
            object_id=object_id,
            category=category,
            rgb_path=paths["rgb"],
            depth_path=depth_path,
            positives_path=paths["positives"],
            negatives_path=paths["negatives"],
        )

    def __repr__(self) -> str:
        return f"{type(self).__name__}(root={str(self.root)!r}, n_images={len(self)}, depth_source={self.depth_source!r})"
