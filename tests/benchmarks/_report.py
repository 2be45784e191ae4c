"""Write a benchmark's results into BENCHMARKS.md, one section per benchmark script.

Each section is delimited by HTML comments so that re-running one benchmark replaces only its
own section. Every section records the date, the machine, the thread count and the exact
command that produced it, as the project's rules ask.
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
import re
import shlex
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]
BENCHMARKS = ROOT / "BENCHMARKS.md"
HEADER = (
    "# Benchmarks\n\n"
    "Every section below is written by the script it names, with the command that produced it.\n"
    "Absolute times on the shared 2-core development machine are noisy; the ratios against the\n"
    "reference measured in the same run are what count.\n"
)


def machine() -> str:
    """A one-line description of the machine and the thread settings."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return (
        f"{cpu}, {os.cpu_count()} cores visible, torch {torch.__version__} with "
        f"{torch.get_num_threads()} threads, {gpu}, Python {platform.python_version()}"
    )


def command() -> str:
    """The command line that is running, as a user would type it from the project root."""
    argv = [a for a in sys.argv]
    if argv and argv[0].endswith(".py"):
        try:
            argv[0] = str(Path(argv[0]).resolve().relative_to(ROOT))
        except ValueError:
            pass
        return "python " + " ".join(shlex.quote(a) for a in argv)
    return " ".join(shlex.quote(a) for a in argv)


def _section_pattern(name: str) -> re.Pattern:
    return re.compile(re.escape(f"<!-- begin {name} -->") + r"(.*?)" + re.escape(f"<!-- end {name} -->"), re.S)


def read_section(name: str) -> str | None:
    """The current text of the section ``name`` of BENCHMARKS.md (between its markers), or None."""
    m = _section_pattern(name).search(BENCHMARKS.read_text(encoding="utf-8")) if BENCHMARKS.exists() else None
    return m.group(1) if m else None


def write_section(name: str, body: str, cmd: str | None = None, *, dry_run: bool = False) -> None:
    """Replace (or append) the section ``name`` of BENCHMARKS.md with ``body`` (markdown);
    with ``dry_run`` (a script's ``--quick`` smoke run) only print the heading and ``body``."""
    if dry_run:
        print(f"## {name}\n\n{body}")
        return
    start, end = f"<!-- begin {name} -->", f"<!-- end {name} -->"
    stamp = _dt.datetime.now().strftime("%Y-%m-%d %H:%M")
    section = (
        f"{start}\n## {name}\n\n"
        f"- date: {stamp}\n- machine: {machine()}\n- command: `{cmd or command()}`\n\n"
        f"{body.strip()}\n{end}"
    )
    text = BENCHMARKS.read_text() if BENCHMARKS.exists() else HEADER
    pattern = _section_pattern(name)
    found = pattern.search(text)
    if found:
        # a rewritten section loses the notes added to it by hand: say so, and print them, so
        # that whoever re-ran it can keep what still holds (in --note, or by hand again)
        dropped = [ln for ln in found.group(0).splitlines() if ln.startswith("- note (added by hand")]
        if dropped:
            print(f"write_section: section {name!r} had {len(dropped)} hand-added note(s), not kept:\n" + "\n".join(dropped),
                  file=sys.stderr)
        text = pattern.sub(lambda _m: section, text)
    else:
        text = text.rstrip() + "\n\n" + section + "\n"
    BENCHMARKS.write_text(text)
    print(section)


def markdown_table(header: list[str], rows: list[list[object]]) -> str:
    """A GitHub markdown table."""
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        out.append("| " + " | ".join(str(c) for c in r) + " |")
    return "\n".join(out)


def section_patch_norm(configs, override: str | None = None) -> str | None:
    """The per-patch normalization a run uses: ``override``, else the configs' own ``patch_norm``.

    Sections and checkpoint folders are named after it (None for ``"none"``, the paper's setting:
    the main sections), so a section says what ran whatever the configs' defaults are.

    Raises:
        SystemExit: the configs disagree and no ``override`` is given.
    """
    modes = {override} if override else {c.patch_norm for c in configs}
    if len(modes) != 1:
        raise SystemExit(f"the configs mix patch_norm settings {sorted(modes)}; pass --patch-norm to run them with one")
    mode = modes.pop()
    return None if mode == "none" else mode


#: the coarse candidate grid of the detection cross-validation benchmarks' ``--quick`` smoke runs
QUICK_GRID = {"stride": 20, "sizes": (10, 20, 40), "angles_deg": (0, 90)}


def quick_detection_data(prefix: str, cfg):
    """A detection CV benchmark's ``--quick`` smoke run: 10 synthetic 240 x 320 scenes written to
    a new temporary folder (its name starting with ``prefix``), ``cfg`` at K = 32 with at most
    20,000 training patches, and :data:`QUICK_GRID`. Returns ``(root, cfg, grid)``."""
    import tempfile

    from dlsr_torch.data import write_synthetic_dataset

    root = Path(tempfile.mkdtemp(prefix=prefix))
    write_synthetic_dataset(root, n_images=10, height=240, width=320)
    return root, cfg.replace(n_components=32, max_train_patches=20000), dict(QUICK_GRID)
