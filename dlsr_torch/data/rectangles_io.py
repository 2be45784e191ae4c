"""Read and write Cornell grasp-rectangle files (``pcdXXXXcpos.txt``, ``pcdXXXXcneg.txt``).

Format (Jiang, Moseson, Saxena, ICRA 2011; the dataset's own readme): four lines per rectangle,
one corner ``x y`` per line in pixels, the corners in the order of
:mod:`dlsr_torch.geometry.formats` (``p0 -> p1`` is a gripper plate, ``p1 -> p2`` the opening).

Policy for imperfect rows, chosen so that nothing is read as a number it is not:

* a rectangle with any ``NaN`` coordinate is **dropped** as a whole and counted
  (the real subset has 3 such rectangles, e.g. rows ``NaN NaN`` / ``300 305`` / ``321 305`` /
  ``NaN NaN``: two corners known, the rectangle is not);
* a rectangle that is no convex quadrilateral (zero area, as four equal corners or corners on
  a line; corners so large that its area overflows; corners out of order, as a bow-tie) is
  **dropped** and counted: nothing can crop or score it
  (:func:`dlsr_torch.geometry.iou.unscorable_quadrilaterals`, the rule of the rectangle metric);
* a convex rectangle whose corners are far from a rectangle (:func:`rectangularity_error` above
  :data:`RECTANGULARITY_TOLERANCE`) is **kept** (it is still a labelled grasp polygon, and the
  rectangle metric works on convex polygons) but counted as "not rectangular" in the warning, so
  a user sees a labelling problem rather than silently losing labels;
* anything else that is not two floats per line, or a line count that is not a multiple of 4,
  is a :class:`~dlsr_torch.errors.DataFormatError` naming the file and line.
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dlsr_torch.errors import DataFormatError, DroppedRectangleWarning, ShapeError
from dlsr_torch.geometry.formats import rectangularity_error
from dlsr_torch.geometry.iou import unscorable_quadrilaterals

__all__ = [
    "RECTANGULARITY_TOLERANCE",
    "RectangleStats",
    "read_rectangles",
    "write_rectangles",
    "dropped_rectangles_message",
]

#: Relative rectangularity error above which corners count as "not rectangular". The 615 valid
#: rectangles of the real Cornell subset have errors up to 0.033 (median 0.005, 99th percentile
#: 0.029), so 0.2 leaves a wide margin for hand labelling while catching swapped corners
#: (a bow-tie order scores about 1).
RECTANGULARITY_TOLERANCE = 0.2


@dataclass
class RectangleStats:
    """What :func:`read_rectangles` found in one file.

    Attributes:
        path: the file.
        n_kept: rectangles returned.
        n_nan: rectangles dropped because a coordinate is NaN.
        n_not_rectangular: kept rectangles whose rectangularity error exceeds the tolerance.
        n_unscorable: rectangles dropped because they are no convex quadrilateral (zero or
            overflowing area, corners out of order).
        unscorable_lines: the first line of each of those rectangles in the file.
        missing: the file does not exist (:class:`~dlsr_torch.data.CornellDataset` reads it as
            no rectangles).
        n_outside: rectangles :class:`~dlsr_torch.data.CornellDataset` dropped because their
            centre lies off the image (they would crop padding alone).
        n_off_image: rectangles (not dropped for NaN or as unscorable) with a corner off the
            image, ``[0, W) x [0, H)`` as for the centre: partly off (kept, their crops padded) or
            with the centre off too (also counted in ``n_outside``); set by
            :class:`~dlsr_torch.data.CornellDataset`, which knows the image size.
    """

    path: str
    n_kept: int = 0
    n_nan: int = 0
    n_not_rectangular: int = 0
    n_unscorable: int = 0
    unscorable_lines: tuple[int, ...] = ()
    missing: bool = False
    n_outside: int = 0
    n_off_image: int = 0


def _parse_float(token: str) -> float | None:
    try:
        return float(token)
    except ValueError:
        return None


def read_rectangles(
    path: str | os.PathLike,
    *,
    tolerance: float = RECTANGULARITY_TOLERANCE,
    warn: bool = True,
) -> tuple[torch.Tensor, RectangleStats]:
    """Read one Cornell rectangle file.

    Blank lines are ignored (the real files have none inside, but editors add a final one);
    line numbers in errors count every line of the file from 1.

    Args:
        path: a ``cpos``/``cneg`` text file.
        tolerance: rectangularity error above which a kept rectangle counts as not rectangular.
        warn: emit a :class:`DroppedRectangleWarning` when something was dropped or is not
            rectangular. :class:`~dlsr_torch.data.CornellDataset` passes ``False`` and emits
            one summary warning per dataset scan instead.

    Returns:
        ``corners`` ``(N, 4, 2)`` float64 (``x``, ``y`` in pixels) and the file's
        :class:`RectangleStats`.

    Raises:
        DataFormatError: the file is missing or unreadable, a line is not two floats, or the
            number of corner lines is not a multiple of 4 (names the file and line).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")  # utf-8-sig: a byte-order mark (Windows editors) is not a number
    except (OSError, UnicodeDecodeError) as exc:
        raise DataFormatError(f"cannot read rectangle file ({exc.__class__.__name__}: {exc})", path) from exc
    values: list[tuple[float, float]] = []
    line_numbers: list[int] = []
    for number, line in enumerate(text.splitlines(), start=1):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) != 2:
            raise DataFormatError(
                f"expected one corner 'x y' (two numbers), got {len(tokens)} fields: {line.strip()!r}", path, number
            )
        x, y = _parse_float(tokens[0]), _parse_float(tokens[1])
        if x is None or y is None or math.isinf(x) or math.isinf(y):
            raise DataFormatError(f"expected two floats 'x y' (or NaN), got {line.strip()!r}", path, number)
        values.append((x, y))
        line_numbers.append(number)
    if len(values) % 4:
        last = line_numbers[-1] if line_numbers else 0
        raise DataFormatError(
            f"{len(values)} corner lines is not a multiple of 4 (four corners per rectangle); "
            f"the last rectangle, ending here, is incomplete",
            path,
            last,
        )
    corners = torch.tensor(values, dtype=torch.float64).reshape(-1, 4, 2)
    finite = ~torch.isnan(corners).flatten(1).any(dim=1)
    degenerate, concave = unscorable_quadrilaterals(corners)
    unscorable = degenerate | concave
    kept = corners[finite & ~unscorable]
    first_lines = line_numbers[::4]
    stats = RectangleStats(path=str(path), n_kept=int(kept.shape[0]), n_nan=int((~finite).sum()),
                           n_unscorable=int(unscorable.sum()),
                           unscorable_lines=tuple(first_lines[i] for i in unscorable.nonzero().flatten().tolist()))
    if kept.shape[0]:
        stats.n_not_rectangular = int((rectangularity_error(kept) > tolerance).sum())
    if warn and (stats.n_nan or stats.n_not_rectangular or stats.n_unscorable):
        warnings.warn(dropped_rectangles_message([stats], tolerance), DroppedRectangleWarning, stacklevel=2)
    return kept, stats


def dropped_rectangles_message(stats: list[RectangleStats], tolerance: float = RECTANGULARITY_TOLERANCE) -> str:
    """One line summarising NaN drops, unscorable drops and non-rectangular rectangles over many files.

    Example: ``"3 rectangles with NaN corners dropped (pcd0132cpos.txt: 2, pcd0165cpos.txt: 1)"``.
    Returns ``""`` when there is nothing to report.
    """
    parts = []
    nan = [(Path(s.path).name, s.n_nan) for s in stats if s.n_nan]
    if nan:
        total = sum(n for _, n in nan)
        listing = ", ".join(f"{name}: {n}" for name, n in nan)
        parts.append(f"{total} rectangle{'s' if total != 1 else ''} with NaN corners dropped ({listing})")
    gone = [(Path(s.path).name, s.unscorable_lines) for s in stats if s.n_unscorable]
    if gone:
        total = sum(len(lines) for _, lines in gone)
        listing = ", ".join(f"{name} line{'s' if len(lines) > 1 else ''} {', '.join(map(str, lines))}" for name, lines in gone)
        parts.append(
            f"{total} rectangle{'s' if total != 1 else ''} dropped: no convex quadrilateral (zero or "
            f"overflowing area, or corners out of order; {listing})"
        )
    off = [(Path(s.path).name, s.n_outside) for s in stats if s.n_outside]
    if off:
        total = sum(n for _, n in off)
        listing = ", ".join(f"{name}: {n}" for name, n in off)
        parts.append(f"{total} rectangle{'s' if total != 1 else ''} with the centre off the image dropped ({listing})")
    bad = [(Path(s.path).name, s.n_not_rectangular) for s in stats if s.n_not_rectangular]
    if bad:
        total = sum(n for _, n in bad)
        listing = ", ".join(f"{name}: {n}" for name, n in bad)
        parts.append(
            f"{total} rectangle{'s' if total != 1 else ''} kept although not rectangular "
            f"(rectangularity error > {tolerance:g}; {listing})"
        )
    return "; ".join(parts)


def _format_number(v: float) -> str:
    # The real files print up to 3 decimals with trailing zeros stripped ("253", "319.7").
    s = f"{v:.3f}".rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def write_rectangles(path: str | os.PathLike, corners: torch.Tensor) -> Path:
    """Write rectangles in the Cornell text format (4 lines ``x y`` per rectangle, 3 decimals).

    Args:
        path: output file.
        corners: ``(N, 4, 2)`` float tensor of finite corners.

    Returns:
        The path written.
    """
    if not isinstance(corners, torch.Tensor) or corners.dim() != 3 or tuple(corners.shape[1:]) != (4, 2):
        got = tuple(corners.shape) if isinstance(corners, torch.Tensor) else type(corners).__name__
        raise ShapeError(f"corners must have shape (N, 4, 2), got {got}")
    flat = corners.detach().to("cpu", torch.float64).reshape(-1, 2).numpy()
    if not np.isfinite(flat).all():
        raise ValueError("corners must be finite to be written; drop NaN rectangles first")
    path = Path(path)
    path.write_text("".join(f"{_format_number(x)} {_format_number(y)}\n" for x, y in flat))
    return path
