r"""Synthetic RGB-D table-top grasp scenes in the Cornell layout: the project's embedded default.

Each scene imitates an image of the Cornell Grasping Dataset (Jiang, Moseson, Saxena, ICRA 2011),
640 × 480, one main object on a table, seen from above by a Kinect:

* **table**: a plane at 0.7–0.9 m, slightly tilted (rows nearer the bottom are nearer, a few
  centimetres across the image, plus a small sideways tilt), with Kinect-like depth noise
  (zero-mean uniform, standard deviation :math:`1.2\,\mathrm{mm} \cdot (d / 0.8\,\mathrm{m})^2`,
  the quadratic growth of structured-light noise with range);
* **objects**: 1–3 (the first is the image's *main* object, which the object id names), of shapes
  ``box``, ``disc`` (a cylinder seen from the top), ``ellipse`` (a gentle dome), ``bar`` (a long
  handle) and ``l_shape``; each is 2–12 cm tall (its depth is the table's minus its height) with a
  random colour and a plain, striped or mottled texture, and casts a soft shadow on the table;
* **missing depth** (the Kinect's "mask-out" noise the paper is about): a band on the left of
  every object, as wide as its parallax (the IR shadow of a projector offset to the side), plus
  random blobs. Missing pixels have depth 0 and ``depth_mask`` False.

Rectangles follow from the geometry (corners in the order of :mod:`dlsr_torch.geometry.formats`:
``p0 -> p1`` a gripper plate, ``p1 -> p2`` the opening), rounded to 3 decimals like the real files,
every corner inside the image:

* **positives**: centred on an object's body, plates parallel to its long axis (angle jitter
  within ±10°), opening across its narrow dimension 1.2–1.5 times that dimension plus 4 px (the
  gripper fits round it); 5–9 on the main object, 1–2 on each other object;
* **negatives** (3–6): on the bare table away from every object; across the long dimension with
  an opening too small for it; half off the object (the opening's centre moved out by about half
  the opening, so one plate lands on the object); turned 45–90° from a good grasp (for discs,
  where turning changes nothing, an opening too small for the diameter instead).

Object identities come from :func:`synthetic_object`, a deterministic function of an id and a
family seed, so that :func:`write_synthetic_dataset` can show the same object in several images
(in new poses and scenes) and object-wise splits are meaningful. Everything is seeded through
``numpy.random.default_rng``; nothing touches global random state.
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Sequence

import cv2
import numpy as np
import torch

from dlsr_torch.data.cornell import CORNELL_FILE_NAME
from dlsr_torch.data.images import write_depth_tiff, write_rgb
from dlsr_torch.data.mapping import write_object_mapping
from dlsr_torch.data.pcd import write_pcd
from dlsr_torch.data.rectangles_io import write_rectangles
from dlsr_torch.errors import ConfigError, check_seed
from dlsr_torch.geometry.formats import centre_to_corners

__all__ = [
    "SHAPES",
    "CATEGORIES",
    "ObjectSpec",
    "SyntheticScene",
    "synthetic_object",
    "generate_scene",
    "write_synthetic_dataset",
    "synthetic_image_ids",
]

SHAPES = ("box", "disc", "ellipse", "bar", "l_shape")
#: Category name written to ``cgd_objects.txt`` for each shape (Cornell style: capitalised words).
CATEGORIES = {"box": "Box", "disc": "Cylinder", "ellipse": "Ellipse", "bar": "Bar", "l_shape": "L_Shape"}

# Size ranges in pixels (length along the long axis, width across it). Chosen so that openings
# 1.2-1.5 x width + 4 px stay within about 8-100 px and plate lengths within 10-40 px, the ranges
# of the real Cornell rectangles (openings 8-70 px, plates 7-97 px in the shipped subset).
_SIZES = {
    "box": ((60.0, 130.0), (30.0, 60.0)),
    "disc": ((36.0, 66.0), None),  # diameter; width = length
    "ellipse": ((70.0, 150.0), (24.0, 50.0)),
    "bar": ((110.0, 210.0), (12.0, 26.0)),
    "l_shape": ((100.0, 170.0), (14.0, 28.0)),
}
_HEIGHT_RANGE = (0.02, 0.12)  # metres above the table: cups, boxes, tools
_PATTERNS = ("plain", "stripes", "mottled")


@dataclass(frozen=True)
class ObjectSpec:
    """The identity of a synthetic object (what stays the same across images of it).

    Attributes:
        shape: one of :data:`SHAPES`.
        length: extent along the long axis in pixels (the diameter for a disc).
        width: extent across the long axis in pixels (the arm width for an L-shape).
        height: height above the table in metres.
        colour: base RGB colour, 0-255.
        pattern: ``"plain"``, ``"stripes"`` or ``"mottled"``.
        arm: length of an L-shape's second arm in pixels (0 otherwise).
        stripe_period: stripe period in pixels (for ``"stripes"``).
    """

    shape: str
    length: float
    width: float
    height: float
    colour: tuple[int, int, int]
    pattern: str
    arm: float = 0.0
    stripe_period: float = 10.0

    @property
    def category(self) -> str:
        return CATEGORIES[self.shape]

    @property
    def radius(self) -> float:
        """Radius of a disc round the object's centre that contains it."""
        return 0.5 * math.hypot(self.length, self.width + 2 * self.arm)


def _random_spec(rng: np.random.Generator, shape: str | None = None) -> ObjectSpec:
    shape = shape or SHAPES[int(rng.integers(len(SHAPES)))]
    (lo, hi), wrange = _SIZES[shape]
    length = float(rng.uniform(lo, hi))
    width = length if wrange is None else float(rng.uniform(*wrange))
    arm = float(rng.uniform(0.3, 0.5) * length) if shape == "l_shape" else 0.0
    colour = tuple(int(c) for c in rng.integers(20, 236, size=3))
    return ObjectSpec(
        shape=shape,
        length=length,
        width=width,
        height=float(rng.uniform(*_HEIGHT_RANGE)),
        colour=colour,  # type: ignore[arg-type]
        pattern=_PATTERNS[int(rng.integers(len(_PATTERNS)))],
        arm=arm,
        stripe_period=float(rng.uniform(6.0, 16.0)),
    )


def synthetic_object(object_id: int, family_seed: int = 0) -> ObjectSpec:
    """The object with id ``object_id``: a deterministic function of ``(family_seed, object_id)``.

    Shapes cycle through :data:`SHAPES` with the id, so any 5 consecutive ids cover every shape.
    """
    if object_id < 0:
        raise ConfigError(f"object_id must be >= 0, got {object_id}")
    check_seed(family_seed, "family_seed")  # named, where numpy's own error would not say which argument
    rng = np.random.default_rng([int(family_seed), int(object_id), 0x0B])
    return _random_spec(rng, SHAPES[object_id % len(SHAPES)])


@dataclass
class SyntheticScene:
    """One synthetic RGB-D scene with its grasp rectangles.

    Attributes:
        rgb: ``(3, H, W)`` uint8.
        depth: ``(H, W)`` float32 metres, 0 where missing.
        depth_mask: ``(H, W)`` bool, True where ``depth`` is valid.
        positives: ``(Np, 4, 2)`` float64 corners.
        negatives: ``(Nn, 4, 2)`` float64 corners.
        object_id: the main object's id (:func:`synthetic_object`).
        category: the main object's category.
        labels: ``(H, W)`` int64, -1 on the table, ``k`` on object ``k`` (0 = main object).
        table_depth: ``(H, W)`` float32 noise-free depth of the table plane.
        objects: the :class:`ObjectSpec` of every object, main first.
    """

    rgb: torch.Tensor
    depth: torch.Tensor
    depth_mask: torch.Tensor
    positives: torch.Tensor
    negatives: torch.Tensor
    object_id: int
    category: str
    labels: torch.Tensor
    table_depth: torch.Tensor
    objects: list[ObjectSpec]


def _low_frequency(rng: np.random.Generator, height: int, width: int, cells: int) -> np.ndarray:
    """Smooth noise in [-1, 1]: a coarse random grid upsampled bilinearly."""
    grid = rng.uniform(-1.0, 1.0, size=(cells, max(2, cells * width // height))).astype(np.float32)
    return cv2.resize(grid, (width, height), interpolation=cv2.INTER_LINEAR)


@functools.lru_cache(maxsize=4)
def _grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column coordinates, float32, read-only (cached: the same for every scene)."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    yy.flags.writeable = False
    xx.flags.writeable = False
    return yy, xx


def _ray_norm(height: int, width: int) -> np.ndarray:
    """``(H, W)`` length of each pixel's ray ``((u - cx)/fx, (v - cy)/fy, 1)`` (default camera)."""
    from dlsr_torch.channels.camera import CameraIntrinsics

    cam = CameraIntrinsics().scaled(height, width)
    u = (np.arange(width, dtype=np.float32) - cam.cx) / cam.fx
    v = (np.arange(height, dtype=np.float32) - cam.cy) / cam.fy
    return np.sqrt(1.0 + u[None, :] ** 2 + v[:, None] ** 2).astype(np.float32)


def _noise(rng: np.random.Generator, shape) -> np.ndarray:
    """Zero-mean, unit-variance uniform noise, float32: at 0.1-1 mm on depth it looks like the
    Kinect's (quantised) noise and costs a fraction of ``standard_normal`` on 300k pixels."""
    u = rng.random(size=shape, dtype=np.float32)
    return (u - 0.5) * math.sqrt(12.0)


def _local(xx: np.ndarray, yy: np.ndarray, centre: tuple[float, float], phi: float) -> tuple[np.ndarray, np.ndarray]:
    """Coordinates along (``a``) and across (``b``) an object's long axis."""
    dx, dy = xx - centre[0], yy - centre[1]
    c, s = math.cos(phi), math.sin(phi)
    return dx * c + dy * s, -dx * s + dy * c


def _object_mask(spec: ObjectSpec, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mask of the object and its height profile (metres) in local coordinates."""
    half_l, half_w = spec.length / 2, spec.width / 2
    if spec.shape in ("box", "bar"):
        mask = (np.abs(a) <= half_l) & (np.abs(b) <= half_w)
        profile = np.full(a.shape, spec.height, dtype=np.float32)
    elif spec.shape == "disc":
        mask = a * a + b * b <= half_l * half_l
        profile = np.full(a.shape, spec.height, dtype=np.float32)
    elif spec.shape == "ellipse":
        r2 = (a / half_l) ** 2 + (b / half_w) ** 2
        mask = r2 <= 1.0
        # A dome: 70 % of the height at the rim, full height at the centre.
        profile = (spec.height * (0.7 + 0.3 * np.sqrt(np.clip(1.0 - r2, 0.0, 1.0)))).astype(np.float32)
    elif spec.shape == "l_shape":
        main = (np.abs(a) <= half_l) & (np.abs(b) <= half_w)
        second = (a >= half_l - spec.width) & (a <= half_l) & (b >= half_w) & (b <= half_w + spec.arm)
        mask = main | second
        profile = np.full(a.shape, spec.height, dtype=np.float32)
    else:  # pragma: no cover - specs come from _random_spec
        raise ConfigError(f"unknown shape {spec.shape!r}")
    return mask, profile


def _inside(corners: np.ndarray, height: int, width: int) -> np.ndarray:
    """(N, 4, 2) -> (N,) every corner within the image."""
    x, y = corners[..., 0], corners[..., 1]
    return ((x >= 0) & (x <= width - 1) & (y >= 0) & (y <= height - 1)).all(axis=1)


def _to_corners(rects: np.ndarray) -> np.ndarray:
    if rects.shape[0] == 0:
        return np.zeros((0, 4, 2))
    return centre_to_corners(torch.from_numpy(rects)).numpy()


def _pick(rects: np.ndarray, keep: np.ndarray, n: int) -> np.ndarray:
    return rects[keep][:n]


def _positive_candidates(rng: np.random.Generator, spec: ObjectSpec, centre, phi: float, m: int) -> np.ndarray:
    """(m, 5) centre-form candidates of good grasps on one object."""
    deg = math.pi / 180
    if spec.shape == "disc":
        d = spec.length
        t = rng.uniform(-0.08, 0.08, size=(m, 2)) * d
        theta = rng.uniform(-math.pi / 2, math.pi / 2, size=m)
        w = rng.uniform(0.3, 0.6, size=m) * d
        h = rng.uniform(1.2, 1.5, size=m) * d + 4
        return np.column_stack([centre[0] + t[:, 0], centre[1] + t[:, 1], theta, w, h])
    w = rng.uniform(10.0, min(40.0, 0.45 * spec.length), size=m)
    reach = spec.length / 2 - w / 2 - 2.0
    if spec.shape == "ellipse":
        reach = 0.3 * spec.length / 2 - w / 4  # keep near the middle, where the width is full
    along = rng.uniform(-1.0, 1.0, size=m) * np.maximum(reach, 0.0)
    if spec.shape == "l_shape":
        # Stay on the main arm, clear of the second arm at the +a end.
        hi = spec.length / 2 - spec.width - w / 2 - 3.0
        lo = -spec.length / 2 + w / 2 + 2.0
        along = rng.uniform(0.0, 1.0, size=m) * np.maximum(hi - lo, 0.0) + lo
    across = rng.uniform(-0.1, 0.1, size=m) * spec.width
    theta = phi + np.clip(rng.normal(0.0, 5.0, size=m), -10.0, 10.0) * deg
    h = rng.uniform(1.2, 1.5, size=m) * spec.width + 4
    c, s = math.cos(phi), math.sin(phi)
    x = centre[0] + along * c - across * s
    y = centre[1] + along * s + across * c
    return np.column_stack([x, y, theta, w, h])


def _negative_candidates(
    rng: np.random.Generator, spec: ObjectSpec, centre, phi: float, m: int
) -> dict[str, np.ndarray]:
    """(m, 5) candidates of each kind of bad grasp on one object."""
    deg = math.pi / 180
    good = _positive_candidates(rng, spec, centre, phi, m)
    out: dict[str, np.ndarray] = {}
    # Half off: the opening's centre moved across by about half the opening.
    half = good.copy()
    side = rng.choice([-1.0, 1.0], size=m)
    shift = side * rng.uniform(0.4, 0.6, size=m) * half[:, 4]
    half[:, 0] += -shift * np.sin(half[:, 2])
    half[:, 1] += shift * np.cos(half[:, 2])
    out["half_off"] = half
    if spec.shape == "disc":
        small = good.copy()
        small[:, 4] = rng.uniform(0.45, 0.75, size=m) * spec.length
        out["too_small"] = small
        return out
    turned = good.copy()
    turned[:, 2] += rng.choice([-1.0, 1.0], size=m) * rng.uniform(45.0, 90.0, size=m) * deg
    out["turned"] = turned
    if spec.length >= 1.5 * spec.width:
        across = good.copy()
        across[:, 0] = centre[0] + rng.uniform(-0.1, 0.1, size=m) * spec.width
        across[:, 1] = centre[1] + rng.uniform(-0.1, 0.1, size=m) * spec.width
        across[:, 2] = phi + math.pi / 2 + rng.uniform(-10.0, 10.0, size=m) * deg
        across[:, 4] = rng.uniform(0.4, 0.75, size=m) * spec.length
        across[:, 3] = rng.uniform(10.0, 25.0, size=m)
        out["across"] = across
    return out


def generate_scene(
    seed: int | Sequence[int],
    height: int = 480,
    width: int = 640,
    *,
    object_id: int | None = None,
    family_seed: int = 0,
    n_objects: int | None = None,
) -> SyntheticScene:
    """Generate one synthetic RGB-D grasp scene (see the module docstring for the model).

    Args:
        seed: seed of the scene (anything ``numpy.random.default_rng`` takes, e.g. ``[seed, i]``).
        height, width: image size (the object sizes are tuned for 480 × 640; at least 240 × 320).
        object_id: the main object (:func:`synthetic_object` of it and ``family_seed``); default:
            an id in 0-999 drawn from ``seed``.
        family_seed: seed of the object family (which id looks like what).
        n_objects: objects in the scene, 1-3; default drawn from ``seed``.

    Returns:
        A :class:`SyntheticScene`.
    """
    if height < 240 or width < 320:
        raise ConfigError(f"synthetic scenes need at least 240x320 pixels, got {height}x{width}")
    if n_objects is not None and not 1 <= n_objects <= 3:
        raise ConfigError(f"n_objects must be 1, 2 or 3, got {n_objects}")
    check_seed(seed, "seed", sequence=True)
    check_seed(family_seed, "family_seed")
    rng = np.random.default_rng(seed)
    if object_id is None:
        object_id = int(rng.integers(1000))
    n_objects = n_objects or int(rng.choice([1, 2, 3], p=[0.5, 0.3, 0.2]))
    specs = [synthetic_object(object_id, family_seed)] + [_random_spec(rng) for _ in range(n_objects - 1)]
    scale = min(height / 480, width / 640)
    if scale != 1.0:
        specs = [
            ObjectSpec(s.shape, s.length * scale, s.width * scale, s.height, s.colour, s.pattern, s.arm * scale, s.stripe_period)
            for s in specs
        ]

    # Poses: the main object near the centre, the others at free places (rejection sampling).
    centres: list[tuple[float, float]] = []
    phis: list[float] = []
    for k, spec in enumerate(specs):
        margin = spec.radius + 12.0 * scale
        for _ in range(50):
            if k == 0:
                c = (width / 2 + rng.uniform(-0.15, 0.15) * width, height / 2 + rng.uniform(-0.15, 0.15) * height)
            else:
                c = (rng.uniform(margin, width - margin), rng.uniform(margin, height - margin))
            clear = all(math.dist(c, c2) > spec.radius + specs[j].radius + 20 * scale for j, c2 in enumerate(centres))
            if clear:
                break
        else:
            specs = specs[:k]  # no room: fewer objects
            break
        centres.append(c)
        phis.append(float(rng.uniform(-math.pi / 2, math.pi / 2)))

    yy, xx = _grid(height, width)
    # Table plane: bottom rows nearer (a camera looking down and forward), small sideways tilt.
    d0 = rng.uniform(0.7, 0.9)
    gy = rng.uniform(0.04, 0.1) / height  # metres per row: 4-10 cm across the image
    gx = rng.uniform(-0.02, 0.02) / width
    # A true plane in 3-D has 1/z affine in the pixel coordinates (pinhole model); to first order
    # this is z = d0 - gy (y - H/2) + gx (x - W/2).
    table = (d0 / (1.0 + (gy * (yy - height / 2) - gx * (xx - width / 2)) / d0)).astype(np.float32)
    depth = table.copy()
    labels = np.full((height, width), -1, dtype=np.int64)

    # RGB: table colour with smooth and fine texture.
    table_colour = rng.uniform(90, 220, size=3).astype(np.float32)
    rgb = table_colour[:, None, None] + 14.0 * _low_frequency(rng, height, width, 6)[None]
    shade = np.ones((height, width), dtype=np.float32)
    shadow_offset = (int(rng.integers(3, 9)), int(rng.integers(3, 9)))

    objects_mask = np.zeros((height, width), dtype=bool)
    ir_shadow = np.zeros((height, width), dtype=bool)
    for k, (spec, c, phi) in enumerate(zip(specs, centres, phis)):
        r = int(math.ceil(spec.radius)) + 2
        x0, x1 = max(int(c[0]) - r, 0), min(int(c[0]) + r + 1, width)
        y0, y1 = max(int(c[1]) - r, 0), min(int(c[1]) + r + 1, height)
        a, b = _local(xx[y0:y1, x0:x1], yy[y0:y1, x0:x1], c, phi)
        mask, profile = _object_mask(spec, a, b)
        top = table[y0:y1, x0:x1] - profile
        win_depth = depth[y0:y1, x0:x1]
        visible = mask & (top < win_depth)
        win_depth[visible] = top[visible]
        labels[y0:y1, x0:x1][visible] = k
        objects_mask[y0:y1, x0:x1] |= mask
        colour = np.asarray(spec.colour, dtype=np.float32)
        if spec.pattern == "stripes":
            texture = 30.0 * np.sign(np.sin(2 * math.pi * a / spec.stripe_period))
        elif spec.pattern == "mottled":
            texture = 25.0 * _low_frequency(rng, y1 - y0, x1 - x0, 5)
        else:
            texture = np.zeros_like(a)
        # A little shading: darker towards the rim, like a matte top under ceiling light.
        rim = 1.0 - 0.15 * np.clip(np.hypot(a / (spec.length / 2 + 1), b / (spec.width / 2 + spec.arm + 1)), 0, 1)
        obj_rgb = (colour[:, None, None] + texture[None]) * rim[None]
        rgb[:, y0:y1, x0:x1] = np.where(visible[None], obj_rgb, rgb[:, y0:y1, x0:x1])
        # Soft shadow on the table, offset down-right.
        full = np.zeros((height, width), dtype=bool)
        full[y0:y1, x0:x1] = mask
        sy, sx = shadow_offset
        shadow = np.zeros_like(full)
        shadow[sy:, sx:] = full[:-sy, :-sx]
        shade[shadow] = 0.7
        # IR shadow: pixels left of the object within its parallax (grows with its height).
        band = max(2, int(round(spec.height * 100 * scale)))
        kernel = np.ones((1, band + 1), dtype=np.uint8)
        ir_shadow |= cv2.dilate(full.astype(np.uint8), kernel, anchor=(0, 0)).astype(bool)

    shade = cv2.GaussianBlur(shade, (0, 0), 2.0)
    rgb = np.where(labels[None] < 0, rgb * shade[None], rgb)
    # Sensor noise, uniform in [-4, 4]: one field, shifted differently for each channel (as good
    # as independent fields to the eye, a third of the cost of drawing 3 x H x W numbers).
    grain = 8.0 * (rng.random(size=(height, width), dtype=np.float32) - 0.5)
    rgb[0] += grain
    rgb[1] += np.roll(grain, (7, 131), axis=(0, 1))
    rgb[2] += np.roll(grain, (211, 17), axis=(0, 1))
    rgb = np.clip(rgb, 0, 255).astype(np.uint8)

    # The scene was built as z (distance along the optical axis); the Cornell depth images hold
    # the range along each pixel's ray (see dlsr_torch.data.pcd), so convert with the pinhole
    # model the channels and the PCD writer use.
    ray_norm = _ray_norm(height, width)
    depth = depth * ray_norm
    table = (table * ray_norm).astype(np.float32)

    # Depth noise growing with range (structured light), then missing depth.
    noise_sigma = 0.0012 * (depth / 0.8) ** 2
    depth = depth + noise_sigma * _noise(rng, depth.shape)
    missing = ir_shadow & ~objects_mask
    for _ in range(int(rng.integers(1, 6))):
        bx, by = int(rng.integers(width)), int(rng.integers(height))
        ra, rb = rng.uniform(3, 25, size=2) * scale
        ang = rng.uniform(0, math.pi)
        r = int(math.ceil(max(ra, rb)))
        x0, x1, y0, y1 = max(bx - r, 0), min(bx + r + 1, width), max(by - r, 0), min(by + r + 1, height)
        a, b = _local(xx[y0:y1, x0:x1], yy[y0:y1, x0:x1], (bx, by), ang)
        missing[y0:y1, x0:x1] |= (a / ra) ** 2 + (b / rb) ** 2 <= 1.0
    missing |= rng.random(size=depth.shape, dtype=np.float32) < 0.002  # isolated dropouts
    depth_mask = ~missing
    depth = np.where(depth_mask, depth, 0.0).astype(np.float32)

    positives, negatives = _rectangles(rng, specs, centres, phis, objects_mask, height, width)
    return SyntheticScene(
        rgb=torch.from_numpy(np.ascontiguousarray(rgb)),
        depth=torch.from_numpy(depth),
        depth_mask=torch.from_numpy(depth_mask),
        positives=torch.from_numpy(np.round(positives, 3)),
        negatives=torch.from_numpy(np.round(negatives, 3)),
        object_id=int(object_id),
        category=specs[0].category,
        labels=torch.from_numpy(labels),
        table_depth=torch.from_numpy(table),
        objects=specs,
    )


def _rectangles(rng, specs, centres, phis, objects_mask, height, width) -> tuple[np.ndarray, np.ndarray]:
    m = 64  # candidates per kind; the first valid ones are kept
    pos = []
    for k, (spec, c, phi) in enumerate(zip(specs, centres, phis)):
        n = int(rng.integers(5, 10)) if k == 0 else int(rng.integers(1, 3))
        corners = _to_corners(_positive_candidates(rng, spec, c, phi, m))
        pos.append(corners[_inside(corners, height, width)][:n])
    positives = np.concatenate(pos)

    n_neg = int(rng.integers(3, 7))
    kinds = _negative_candidates(rng, specs[0], centres[0], phis[0], m)
    # Table negatives: every sample point (corners, edge midpoints, centre) clear of a dilated
    # object mask, so the rectangle lies on the bare table.
    far = cv2.dilate(objects_mask.astype(np.uint8), np.ones((11, 11), np.uint8)).astype(bool)
    table_rects = np.column_stack(
        [
            rng.uniform(0, width, size=m),
            rng.uniform(0, height, size=m),
            rng.uniform(-math.pi / 2, math.pi / 2, size=m),
            rng.uniform(10.0, 35.0, size=m),
            rng.uniform(20.0, 60.0, size=m),
        ]
    )
    tc = _to_corners(table_rects)
    ok = _inside(tc, height, width)
    samples = np.concatenate([tc, (tc + np.roll(tc, -1, axis=1)) / 2, tc.mean(axis=1, keepdims=True)], axis=1)
    sx = np.clip(np.round(samples[..., 0]).astype(int), 0, width - 1)
    sy = np.clip(np.round(samples[..., 1]).astype(int), 0, height - 1)
    ok &= ~far[sy, sx].any(axis=1)
    n_table = max(1, n_neg // 3)
    chosen = [tc[ok][:n_table]]
    names = list(kinds)
    counts = np.bincount(rng.integers(len(names), size=n_neg - chosen[0].shape[0]), minlength=len(names))
    for name, count in zip(names, counts):
        corners = _to_corners(kinds[name])
        chosen.append(corners[_inside(corners, height, width)][:count])
    negatives = np.concatenate(chosen)
    return positives, negatives


def synthetic_image_ids(n_images: int) -> list[str]:
    """The ids of a synthetic dataset of ``n_images``: Cornell's own, 0100-0949 then 1000-1034
    (885 images), then 1035 onwards."""
    ids = [i for i in range(100, 950)] + [i for i in range(1000, 10000)]
    if not 1 <= n_images <= len(ids):
        raise ConfigError(f"n_images must be between 1 and {len(ids)} (4-digit ids), got {n_images}")
    return [f"{i:04d}" for i in ids[:n_images]]


#: the background every synthetic image has in ``cgd_objects.txt`` (a real mapping names a pcdb_XXXX)
_SYNTHETIC_BACKGROUND = "pcdb_synthetic"


def _written_paths(ids: list[str], depth_format: str) -> set[Path]:
    """The files :func:`write_synthetic_dataset` writes for ``ids``, relative to its root."""
    suffixes = ["r.png", "cpos.txt", "cneg.txt"]
    suffixes += ["d.tiff"] if depth_format in ("tiff", "both") else []
    suffixes += [".txt"] if depth_format in ("pcd", "both") else []
    return {Path(f"{int(i) // 100:02d}") / f"pcd{i}{suffix}" for i in ids for suffix in suffixes}


def _is_own_mapping(path: Path, ids: list[str]) -> bool:
    """Whether the mapping file ``path`` is one an earlier :func:`write_synthetic_dataset` of
    (some of) ``ids`` wrote: every entry names one of them and the synthetic background."""
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except (OSError, UnicodeDecodeError):
        return False
    wanted = set(ids)
    for line in lines:
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) != 4 or not tokens[0].isdigit() or tokens[3] != _SYNTHETIC_BACKGROUND:
            return False
        if f"{int(tokens[0]):04d}" not in wanted:
            return False
    return True


def _check_nothing_left_behind(root: Path, ids: list[str], depth_format: str) -> None:
    """Refuse, before anything is written, to write into a folder that holds files this write
    would not replace or could not write: the result would mix two datasets (images of another
    run beside a new object mapping, a depth file of another seed beside a new RGB, a flat
    folder of the same ids beside ``01/``) or lose a file the write did not make (a real
    ``cgd_objects.txt``). Writing the same ids and depth format again (a re-run) replaces every
    file and is allowed, and so is writing more ids over an earlier synthetic write.

    Files are compared by their path under ``root`` (``01/pcd0100r.png``), not their name: a
    flat ``pcd0100r.png`` beside the ``01/pcd0100r.png`` written would be the same image twice."""
    if not root.is_dir():
        return
    written = _written_paths(ids, depth_format)
    folders = sorted({p.parent for p in written})
    for folder in folders:  # a file named 01 where the folder 01/ goes
        if (root / folder).exists() and not (root / folder).is_dir():
            raise ConfigError(f"{root / folder} is a file, where this write puts the images {folder}/pcdXXXX*; "
                              "write into an empty folder, or remove that file first")
    stale = []
    for folder in [root, *sorted(p for p in root.iterdir() if p.is_dir())]:  # where CornellDataset looks
        for entry in sorted(folder.iterdir()):
            if not CORNELL_FILE_NAME.match(entry.name):
                continue
            if entry.relative_to(root) not in written or entry.is_dir():
                stale.append(entry)
    if stale:
        shown = ", ".join(str(p.relative_to(root)) for p in stale[:5]) + (" ..." if len(stale) > 5 else "")
        raise ConfigError(
            f"{root} already holds {len(stale)} Cornell file(s) this write of {len(ids)} image(s) "
            f"(depth {depth_format}, in {', '.join(f'{f}/' for f in folders)}) would not replace ({shown}); "
            "the folder would mix two datasets. Write into an empty folder, or remove the old one first"
        )
    mapping = root / "cgd_objects.txt"
    if mapping.is_dir() or (mapping.exists() and not _is_own_mapping(mapping, ids)):
        raise ConfigError(
            f"{mapping} is not the object mapping of an earlier synthetic write of these ids (its entries name other "
            f"images or a real background, not {_SYNTHETIC_BACKGROUND}); this write would replace it. Write into an "
            "empty folder, or move the file away first"
        )


def write_synthetic_dataset(
    out: str | os.PathLike,
    n_images: int,
    seed: int = 0,
    depth_format: Literal["tiff", "pcd", "both"] = "tiff",
    n_objects: int | None = None,
    height: int = 480,
    width: int = 640,
) -> Path:
    """Write a synthetic dataset in exactly the Cornell layout and return its root.

    Files: ``out/01/pcd0100r.png``, ``pcd0100cpos.txt``, ``pcd0100cneg.txt`` and
    ``pcd0100d.tiff`` (float32 metres, 0 where missing) and/or ``pcd0100.txt`` (ASCII PCD);
    folders of 100 ids (``01/`` for 0100-0199 ... ``10/`` for 1000-1099), ids as in
    :func:`synthetic_image_ids`; and ``out/cgd_objects.txt``.

    Objects: ``n_objects`` identities (default ``max(min(n_images, 5), n_images // 4)``, about
    Cornell's 3.6 images per object), object ``k`` being :func:`synthetic_object` ``(k, seed)``;
    consecutive images show the same object, as in Cornell. Image ``i`` is
    :func:`generate_scene` ``([seed, i], object_id=..., family_seed=seed)``.

    Writing a PCD costs about a second per image (ASCII text of ~250k points); tiff is fast.

    Writing again into the same folder with the same ids and depth format replaces every file
    (the demo and the notebooks do); a folder holding other Cornell files, or a
    ``cgd_objects.txt`` this function did not write, is refused before anything is written.

    Raises:
        ConfigError: unknown ``depth_format``, bad ``n_images``, ``n_objects`` or ``seed``, or ``out``
            holds Cornell files this write would not replace (other ids, the other depth format,
            the same ids outside their ``01/`` ... folders) or an object mapping it did not write.
    """
    if depth_format not in ("tiff", "pcd", "both"):
        raise ConfigError(f"depth_format must be 'tiff', 'pcd' or 'both', got {depth_format!r}")
    check_seed(seed)  # before the folder is made
    ids = synthetic_image_ids(n_images)
    if n_objects is None:
        n_objects = max(min(n_images, 5), n_images // 4)
    if not 1 <= n_objects <= n_images:
        raise ConfigError(f"n_objects must be between 1 and n_images={n_images}, got {n_objects}")
    root = Path(out)
    _check_nothing_left_behind(root, ids, depth_format)
    root.mkdir(parents=True, exist_ok=True)
    entries: dict[str, tuple[int, str, str]] = {}
    for i, image_id in enumerate(ids):
        object_id = i * n_objects // n_images
        scene = generate_scene([seed, i], height, width, object_id=object_id, family_seed=seed)
        folder = root / f"{int(image_id) // 100:02d}"
        folder.mkdir(exist_ok=True)
        stem = folder / f"pcd{image_id}"
        write_rgb(f"{stem}r.png", scene.rgb)
        write_rectangles(f"{stem}cpos.txt", scene.positives)
        write_rectangles(f"{stem}cneg.txt", scene.negatives)
        if depth_format in ("tiff", "both"):
            write_depth_tiff(f"{stem}d.tiff", scene.depth, scene.depth_mask)
        if depth_format in ("pcd", "both"):
            write_pcd(f"{stem}.txt", scene.depth, scene.depth_mask, rgb=scene.rgb)
        entries[image_id] = (object_id, scene.category, _SYNTHETIC_BACKGROUND)
    write_object_mapping(root / "cgd_objects.txt", entries)
    return root
