r"""Read and write the Cornell point clouds (``pcdXXXX.txt``, ASCII PCD v0.7).

The files look like::

    # .PCD v.7 - Point Cloud Data file format
    FIELDS x y z rgb index
    SIZE 4 4 4 4 4
    TYPE F F F F U
    COUNT 1 1 1 1 1
    WIDTH 253674
    HEIGHT 1
    POINTS 253674
    DATA ascii
    1924.064 -647.111 -119.4176 0 25547

``x, y, z`` are millimetres and ``index`` is the pixel the point came from
(``row = index // W``, ``col = index % W``). The depth image of a cloud is the **range**
:math:`\sqrt{x^2 + y^2 + z^2} / 1000` in metres placed at each point's pixel: this is how the
``d.tiff`` files that popular open-source grasp code ships were derived (before their holes were
inpainted; the shipped subset's tiffs lie between about 0.75 m and 2.04 m, the Kinect's working
range, apart from 1-38 bogus pixels per image down to 0.03 m, which the search region ignores,
:data:`dlsr_torch.detection.region.MIN_VALID_DEPTH`). Pixels that no point covers are missing:
the mask says False there, the depth is 0.

:func:`write_pcd` back-projects a depth image with a pinhole camera (``X`` right, ``Y`` down,
``Z`` forward; :class:`~dlsr_torch.channels.camera.CameraIntrinsics`, Kinect v1 defaults
``fx = fy = 585``, ``cx = 320``, ``cy = 240``) so that each point's range equals the depth:
:func:`read_pcd` of what it writes gives the depth back (to the 4 decimals of millimetres written).
The real files use another frame (``x`` forward); only range and index matter to the reader.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import torch

from dlsr_torch.channels.camera import CameraIntrinsics
from dlsr_torch.errors import DataFormatError, DTypeError, ShapeError

__all__ = ["read_pcd", "write_pcd", "CameraIntrinsics"]

_HEADER_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
_MAX_HEADER_LINES = 64


def _parse_header(lines: list[bytes], path: Path) -> tuple[dict[str, list[str]], int, int]:
    """Header entries, the header's line count and its byte length."""
    header: dict[str, list[str]] = {}
    offset = 0
    for number, raw in enumerate(lines, start=1):
        offset += len(raw)
        if number == 1 and raw.startswith(b"\xef\xbb\xbf"):  # a UTF-8 byte-order mark (some editors write one)
            raw = raw[3:]
        line = raw.decode("ascii", errors="replace").strip()
        if not line or line.startswith("#"):
            continue
        key, *rest = line.split()
        if key not in _HEADER_KEYS:
            raise DataFormatError(
                f"unexpected PCD header entry {key!r} (expected one of {', '.join(_HEADER_KEYS)})", path, number
            )
        header[key] = rest
        if key == "DATA":
            if rest != ["ascii"]:
                raise DataFormatError(f"only 'DATA ascii' PCD files are supported, got 'DATA {' '.join(rest)}'", path, number)
            return header, number, offset
    raise DataFormatError(f"PCD header has no 'DATA ascii' line in its first {_MAX_HEADER_LINES} lines", path)


def _header_line(lines: list[bytes], key: str) -> int | None:
    for number, raw in enumerate(lines, start=1):
        if raw.split()[:1] == [key.encode()]:
            return number
    return None


def _locate_bad_line(data: bytes, n_fields: int, first_line: int) -> tuple[int, str]:
    """The first data line that is not ``n_fields`` numbers (slow path, errors only)."""
    for number, raw in enumerate(data.splitlines(), start=first_line):
        tokens = raw.split()
        if not tokens:
            continue
        ok = len(tokens) == n_fields
        if ok:
            try:
                [float(t) for t in tokens]
            except ValueError:
                ok = False
        if not ok:
            return number, raw.decode("ascii", errors="replace").strip()
    return first_line + max(len(data.splitlines()) - 1, 0), ""


def _tokens_per_line(data: bytes) -> np.ndarray:
    """Whitespace-separated tokens on each line of the data block ``(lines,)`` int64, blank
    lines 0 (vectorized: about a tenth of the parse on a 640x480 cloud)."""
    b = np.frombuffer(data, dtype=np.uint8)
    newlines = np.flatnonzero(b == 10)
    if b.size == 0:
        return np.zeros(1, dtype=np.int64)
    space = b <= 32  # ASCII whitespace and control bytes
    starts = np.flatnonzero(~space[1:] & space[:-1]) + 1
    if not space[0]:
        starts = np.concatenate(([0], starts))
    return np.bincount(np.searchsorted(newlines, starts), minlength=newlines.size + 1)


def read_pcd(path: str | os.PathLike, height: int = 480, width: int = 640) -> tuple[torch.Tensor, torch.Tensor]:
    """Read an ASCII PCD point cloud as a range image.

    The header must list fields ``x``, ``y``, ``z`` and ``index`` (others, such as ``rgb``, are
    ignored) with ``COUNT`` 1 each and ``DATA ascii``. Points with a non-finite coordinate are
    skipped. Where several points share a pixel, the nearest wins.

    Args:
        path: the ``pcdXXXX.txt`` file.
        height, width: the image the indices refer to (Cornell: 480 × 640).

    Returns:
        ``depth`` ``(H, W)`` float32 range in metres (0 where missing) and ``mask`` ``(H, W)``
        bool, True where a point gave the pixel a depth.

    Raises:
        DataFormatError: missing file, malformed header (wrong or missing fields, non-ascii
            data), a data line that is not one number per field, a point count that disagrees
            with ``POINTS``, or an index outside the image (names the file and line).
    """
    path = Path(path)
    if not path.is_file():
        raise DataFormatError("point-cloud file not found", path)
    try:
        with open(path, "rb") as fh:
            head = [fh.readline() for _ in range(_MAX_HEADER_LINES)]
            header, n_header, offset = _parse_header([h for h in head if h], path)
            fh.seek(offset)
            data = fh.read()
    except OSError as exc:
        raise DataFormatError(f"cannot read point-cloud file ({exc})", path) from exc

    fields = header.get("FIELDS")
    if not fields:
        raise DataFormatError("PCD header has no FIELDS line", path)
    missing = [f for f in ("x", "y", "z", "index") if f not in fields]
    if missing:
        raise DataFormatError(
            f"PCD FIELDS must include x y z index, missing {' '.join(missing)} (got FIELDS {' '.join(fields)})",
            path,
            _header_line(head, "FIELDS"),
        )
    counts = header.get("COUNT", ["1"] * len(fields))
    if len(counts) != len(fields) or any(c != "1" for c in counts):
        raise DataFormatError(
            f"PCD COUNT must be 1 for each of the {len(fields)} fields, got COUNT {' '.join(counts)}",
            path,
            _header_line(head, "COUNT"),
        )
    try:
        n_points = int(header["POINTS"][0]) if "POINTS" in header else None
    except (ValueError, IndexError):
        raise DataFormatError(f"PCD POINTS must be an integer, got {header['POINTS']}", path, _header_line(head, "POINTS"))

    n_fields = len(fields)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # NumPy signals unparsable text with a warning/ValueError
        try:
            values = np.fromstring(data, dtype=np.float64, sep=" ")  # noqa: NPY201 (text mode is supported)
            bad = values.size % n_fields != 0
        except (ValueError, DeprecationWarning):
            bad = True
    per_line = None
    if not bad:
        # one point per line: a line with too many numbers and one with too few add up to whole
        # points, which the total alone would regroup across lines
        per_line = _tokens_per_line(data)
        bad = bool(((per_line != 0) & (per_line != n_fields)).any())
    if bad:
        number, text = _locate_bad_line(data, n_fields, n_header + 1)
        raise DataFormatError(f"expected {n_fields} numbers ({' '.join(fields)}), got {text!r}", path, number)
    points = values.reshape(-1, n_fields)
    if n_points is not None and points.shape[0] != n_points:
        raise DataFormatError(
            f"header says POINTS {n_points} but the data block has {points.shape[0]} points",
            path,
            _header_line(head, "POINTS"),
        )
    xyz = points[:, [fields.index("x"), fields.index("y"), fields.index("z")]]
    index = points[:, fields.index("index")]
    in_image = (index >= 0) & (index < height * width) & (index == np.floor(index))
    if not in_image.all():
        first = int(np.flatnonzero(~in_image)[0])
        raise DataFormatError(
            f"point index {index[first]:g} is not a pixel of a {height}x{width} image "
            f"(0 <= index < {height * width}); pass the cloud's height and width",
            path,
            n_header + 1 + int(np.flatnonzero(per_line)[first]),  # that point's line, blank lines counted
        )
    rng = np.sqrt((xyz * xyz).sum(axis=1)) / 1000.0  # millimetres -> metres
    good = np.isfinite(rng) & (rng > 0)
    rng, pixel = rng[good], index[good].astype(np.int64)
    # Nearest point wins: write far-to-near so the last write at a pixel is the nearest.
    order = np.argsort(-rng, kind="stable")
    depth = np.zeros(height * width, dtype=np.float32)
    mask = np.zeros(height * width, dtype=bool)
    depth[pixel[order]] = rng[order]
    mask[pixel] = True
    return torch.from_numpy(depth.reshape(height, width)), torch.from_numpy(mask.reshape(height, width))


def write_pcd(
    path: str | os.PathLike,
    depth: torch.Tensor,
    mask: torch.Tensor | None = None,
    intrinsics: CameraIntrinsics | None = None,
    rgb: torch.Tensor | None = None,
) -> Path:
    """Write a depth image as an ASCII PCD v0.7 cloud in the Cornell layout.

    Every valid pixel ``(v, u)`` becomes the point ``1000 * depth * r / |r|`` (millimetres) with
    ``r = ((u - cx)/fx, (v - cy)/fy, 1)``, so its range is the depth, and ``index = v * W + u``.

    Args:
        path: output file.
        depth: ``(H, W)`` float depth (range) in metres.
        mask: ``(H, W)`` bool, True where ``depth`` is valid; default: ``depth > 0`` and finite.
        intrinsics: pinhole camera; default Kinect v1 (``fx = fy = 585``, centre principal
            point), scaled to ``H × W``.
        rgb: optional ``(3, H, W)`` uint8 colour, stored in the ``rgb`` field packed as PCL
            does (``r << 16 | g << 8 | b`` reinterpreted as float32); 0 when omitted, like the
            real files.

    Returns:
        The path written.
    """
    if not isinstance(depth, torch.Tensor) or depth.dim() != 2:
        got = tuple(depth.shape) if isinstance(depth, torch.Tensor) else type(depth).__name__
        raise ShapeError(f"depth must have shape (H, W), got {got}")
    if not depth.is_floating_point():
        raise DTypeError(f"depth must be a float tensor in metres, got {depth.dtype}")
    height, width = depth.shape
    d = depth.detach().to("cpu", torch.float64)
    valid = torch.isfinite(d) & (d > 0)
    if mask is not None:
        if tuple(mask.shape) != (height, width):
            raise ShapeError(f"mask must have the shape of depth {(height, width)}, got {tuple(mask.shape)}")
        valid &= mask.to("cpu").bool()
    camera = (intrinsics or CameraIntrinsics()).for_image(height, width)
    rays = camera.rays(height, width, dtype=torch.float64).permute(1, 2, 0)  # (H, W, 3) unit rays
    index = torch.nonzero(valid.flatten()).squeeze(1)
    xyz = (rays.reshape(-1, 3)[index] * (1000.0 * d.flatten()[index])[:, None]).numpy()
    if rgb is not None:
        if not isinstance(rgb, torch.Tensor) or tuple(rgb.shape) != (3, height, width) or rgb.dtype != torch.uint8:
            got = (tuple(rgb.shape), rgb.dtype) if isinstance(rgb, torch.Tensor) else type(rgb).__name__
            raise ShapeError(f"rgb must be a (3, {height}, {width}) uint8 tensor, got {got}")
        c = rgb.to("cpu").reshape(3, -1)[:, index].numpy().astype(np.uint32)
        packed = ((c[0] << 16) | (c[1] << 8) | c[2]).view(np.float32).astype(np.float64)
    else:
        packed = np.zeros(index.numel())
    n = index.numel()
    header = (
        "# .PCD v.7 - Point Cloud Data file format\n"
        "FIELDS x y z rgb index\nSIZE 4 4 4 4 4\nTYPE F F F F U\nCOUNT 1 1 1 1 1\n"
        f"WIDTH {n}\nHEIGHT 1\nPOINTS {n}\nDATA ascii\n"
    )
    table = np.column_stack([xyz, packed, index.numpy().astype(np.float64)])
    # One printf over the whole table: about twice as fast as np.savetxt's per-row formatting.
    # 4 decimals of a millimetre: the range comes back within 1e-7 m.
    body = ("%.4f %.4f %.4f %.9g %d\n" * n) % tuple(table.ravel().tolist())
    path = Path(path)
    with open(path, "w") as fh:
        fh.write(header)
        fh.write(body)
    return path
