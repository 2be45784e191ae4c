"""The Cornell image -> object mapping (``cgd_objects.txt``, also known as ``processedData/z.txt``).

One entry per line, ``IMGID OBJID CATEGORY BACKGROUND``, e.g. ``0100 26 Remote_Controller
pcdb_0002``. Lines may repeat (the real file repeats each entry several times); an image id
that appears with two different objects or categories is an error, since object-wise splits
(Jiang, Moseson, Saxena, ICRA 2011) rely on each image showing exactly one object.
"""

from __future__ import annotations

import os
from pathlib import Path

from dlsr_torch.errors import DataFormatError

__all__ = ["MAPPING_NAMES", "read_object_mapping", "find_mapping_file", "write_object_mapping"]

#: Where a mapping file is looked for, relative to the dataset root and to its parent.
MAPPING_NAMES = ("cgd_objects.txt", "processedData/z.txt")


def read_object_mapping(path: str | os.PathLike) -> dict[str, tuple[int, str]]:
    """Read a mapping file.

    Args:
        path: the mapping file.

    Returns:
        ``{image_id: (object_id, category)}`` with 4-digit string image ids (``"0100"``).

    Raises:
        DataFormatError: missing file, a line that is not 4 fields with an integer image and
            object id, or an image id repeated with another object/category (names the line).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")  # a byte-order mark is not part of the first image id
    except (OSError, UnicodeDecodeError) as exc:
        raise DataFormatError(f"cannot read object mapping file ({exc.__class__.__name__}: {exc})", path) from exc
    mapping: dict[str, tuple[int, str]] = {}
    first_seen: dict[str, int] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) != 4 or not tokens[0].isdigit() or not tokens[1].lstrip("-").isdigit():
            raise DataFormatError(
                f"expected 'IMGID OBJID CATEGORY BACKGROUND' with integer ids, got {line.strip()!r}", path, number
            )
        image_id = f"{int(tokens[0]):04d}"
        entry = (int(tokens[1]), tokens[2])
        if image_id in mapping and mapping[image_id] != entry:
            old = mapping[image_id]
            raise DataFormatError(
                f"image {image_id} maps to object {entry[0]} ({entry[1]}) here but to object {old[0]} "
                f"({old[1]}) on line {first_seen[image_id]}; each image shows one object",
                path,
                number,
            )
        if image_id not in mapping:
            mapping[image_id] = entry
            first_seen[image_id] = number
    return mapping


def find_mapping_file(root: str | os.PathLike) -> Path | None:
    """The first of :data:`MAPPING_NAMES` found in ``root`` or its parent, else None."""
    root = Path(root)
    for base in (root, root.parent):
        for name in MAPPING_NAMES:
            candidate = base / name
            if candidate.is_file():
                return candidate
    return None


def write_object_mapping(path: str | os.PathLike, entries: dict[str, tuple[int, str, str]]) -> Path:
    """Write ``{image_id: (object_id, category, background)}`` as a mapping file, sorted by id."""
    path = Path(path)
    lines = [f"{image_id} {obj} {category} {background}\n" for image_id, (obj, category, background) in sorted(entries.items())]
    path.write_text("".join(lines))
    return path
