"""Table 1 (recognition accuracy of every learner x coder) and Fig. 5 (accuracy against the
dictionary size) of Trottier, Giguère, Chaib-draa (WACV 2017), as resumable runs that write a
JSON and a markdown table.

Every combination is scored by :func:`~dlsr_torch.evaluation.recognition.nested_cross_validation`
with the same folds. Crops are computed once for the whole table, and each learner's
dictionaries (one per outer fold) are learned once and shared by its six coders; the wall time
reported for a combination is its own coding + SVM time plus its learner's dictionary time.
"""

from __future__ import annotations

import json
import os
import re
import time
from pathlib import Path
from typing import Any, Sequence

from dlsr_torch.coding.natural import LEARNER_NAMES
from dlsr_torch.errors import ConfigError, DataFormatError
from dlsr_torch.io import strict_json
from dlsr_torch.evaluation.recognition import CVGrid, crops_of_dataset, nested_cross_validation
from dlsr_torch.pipeline import PipelineConfig

__all__ = [
    "TABLE1_CODERS",
    "PAPER_SELECTED",
    "load_table_configs",
    "run_recognition_table",
    "table_markdown",
    "parse_table_markdown",
    "read_benchmark_tables",
    "PATCH_NORM_SUFFIXES",
    "patch_norm_suffix",
    "table1_comparison",
    "comparison_markdown",
    "combination_label",
    "run_dictionary_size_sweep",
]

TABLE1_CODERS = ("lars", "mlars", "omp", "momp", "st", "n")
LEARNER_LABELS = {"odl0": "ODL-0", "odl1": "ODL-1", "gsvq": "GSVQ", "nkm": "NKM", "rp": "RP", "r": "R"}
CODER_LABELS = {"lars": "LARS", "mlars": "mLARS", "omp": "OMP", "momp": "mOMP", "st": "ST", "n": "N"}

# The five combinations the paper carries into detection (Table 2).
PAPER_SELECTED = ("nkm_n", "rp_n", "gsvq_st", "nkm_lars", "odl0_n")


def combination_label(learner: str, coder: str) -> str:
    """Table 1's name of a learner and coder: ``("nkm", "lars") -> "NKM-LARS"`` (a name not in
    :data:`LEARNER_LABELS` / :data:`CODER_LABELS` is kept as it is)."""
    return f"{LEARNER_LABELS.get(learner, learner)}-{CODER_LABELS.get(coder, coder)}"


def load_table_configs(folder: str | os.PathLike, only: Sequence[str] | None = None) -> dict[str, PipelineConfig]:
    """``{name: config}`` for ``<folder>/<learner>_<coder>.yaml`` (all 36, or the names in ``only``)."""
    folder = Path(folder)
    names = [f"{l}_{c}" for l in LEARNER_NAMES for c in TABLE1_CODERS]
    if only:
        unknown = sorted(set(only) - set(names))
        if unknown:
            raise ConfigError(f"unknown combination(s) {unknown}; names are <learner>_<coder>, e.g. nkm_n, gsvq_st")
        names = [n for n in names if n in only]
    out = {}
    for n in names:
        path = folder / f"{n}.yaml"
        if not path.is_file():
            raise ConfigError(f"missing config {path} (expected one YAML per Table 1 combination)")
        out[n] = PipelineConfig.from_yaml(path)
    return out


def run_recognition_table(
    dataset,
    configs: dict[str, PipelineConfig],
    out_dir: str | os.PathLike,
    *,
    split: str = "image",
    n_folds: int = 5,
    n_inner_folds: int = 5,
    grid: CVGrid | None = None,
    seed: int = 0,
    progress: bool = True,
    stop_after: int | None = None,
) -> dict[str, Any]:
    """Nested CV of every config; writes ``table_<split>.json`` and ``table_<split>.md`` in
    ``out_dir`` (and per-combination checkpoints under ``out_dir/checkpoints``, so an
    interrupted run resumes). ``stop_after``: compute at most this many new outer folds per
    combination (0: only report what the checkpoints hold; unfinished cells are marked partial)."""
    out_dir = Path(out_dir)
    (out_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if not configs:
        raise ConfigError("configs is empty: give at least one combination")
    crops_by_size: dict[int, Any] = {}  # the crops are cut once per crop size the configs use
    cache: dict = {}
    rows: dict[str, Any] = {}
    # Learners in order, so each learner's dictionaries are reused while still in the cache.
    for name, cfg in sorted(configs.items(), key=lambda kv: (LEARNER_NAMES.index(kv[1].learner), kv[0])):
        if cfg.crop_size not in crops_by_size:
            crops_by_size[cfg.crop_size] = crops_of_dataset(dataset, size=cfg.crop_size, progress=progress)
        res = nested_cross_validation(
            dataset, cfg, split=split, n_folds=n_folds, n_inner_folds=n_inner_folds, grid=grid, seed=seed,
            checkpoint=out_dir / "checkpoints" / f"{name}_{split}.json", progress=progress, crops=crops_by_size[cfg.crop_size],
            dictionary_cache=cache,
            stop_after=stop_after,
        )
        for f in res["folds"]:
            f.pop("trials", None)
        # A combination's time: its own folds plus its learner's dictionary learning.
        res["seconds_combination"] = sum(f["seconds"] for f in res["folds"]) + sum(
            f.get("dictionary_seconds", 0.0) for f in res["folds"] if f.get("dictionary_reused")
        )
        rows[name] = res
        # drop other learners' dictionaries once a learner is done
        for key in [k for k in cache if json.loads(k[0])["learner"] != cfg.learner]:
            del cache[key]
    table = {
        "split": split, "n_folds": n_folds, "n_inner_folds": n_inner_folds, "seed": seed, "n_images": len(dataset),
        "n_rectangles": int(next(iter(crops_by_size.values())).labels.numel()), "grid": (grid or CVGrid()).to_dict(), "seconds": time.perf_counter() - t0,
        "results": {n: {k: v for k, v in r.items() if k != "folds"} | {"folds": r["folds"]} for n, r in rows.items()},
    }
    (out_dir / f"table_{split}.json").write_text(strict_json(table, indent=1))
    (out_dir / f"table_{split}.md").write_text(table_markdown(table))
    return table


def table_markdown(table: dict[str, Any]) -> str:
    """Learners as rows, coders as columns; each cell ``mean ± std`` (in %) and wall time."""
    res = table["results"]
    head = "| learner | " + " | ".join(CODER_LABELS[c] for c in TABLE1_CODERS) + " |"
    lines = [
        f"Recognition accuracy, {table['split']}-wise nested {table['n_folds']}x{table['n_inner_folds']} CV on "
        f"{table['n_images']} images ({table['n_rectangles']} rectangles); mean ± std over folds in %, (wall time s).",
        "",
        head,
        "|---|" + "---|" * len(TABLE1_CODERS),
    ]
    for l in LEARNER_NAMES:
        cells = []
        for c in TABLE1_CODERS:
            r = res.get(f"{l}_{c}")
            if r is None or not r.get("folds", [None]):  # not run, or no fold finished yet
                cells.append("–")
            else:
                flag = "" if r["complete"] else " (partial)"
                cells.append(f"{100 * r['accuracy_mean']:.2f} ± {100 * r['accuracy_std']:.2f} ({r['seconds_combination']:.0f} s){flag}")
        if any(cell != "–" for cell in cells):
            lines.append(f"| {LEARNER_LABELS[l]} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"



_HEADLINE = re.compile(
    r"Recognition accuracy, (?P<split>\w+)-wise nested (?P<n_folds>\d+)x(?P<n_inner_folds>\d+) CV on "
    r"(?P<n_images>\d+) images \((?P<n_rectangles>\d+) rectangles\)"
)
_CELL = re.compile(r"^(?P<mean>\d+(?:\.\d+)?) ± (?P<std>\d+(?:\.\d+)?) \((?P<seconds>\d+) s\)(?P<partial> \(partial\))?$")


def parse_table_markdown(text: str) -> dict[str, Any]:
    """Read back a table written by :func:`table_markdown` (also inside a BENCHMARKS.md section).

    Returns:
        ``{"split", "n_folds", "n_inner_folds", "n_images", "n_rectangles", "results": {name:
        {"learner", "coder", "accuracy_mean", "accuracy_std", "seconds_combination",
        "complete"}}}``, accuracies as fractions (rounded to the table's 0.01 %), only the
        measured cells (a "–" cell is left out).

    Raises:
        DataFormatError: no headline or no table, an unknown learner or coder label, a cell that
            is neither "–" nor ``mean ± std (t s)``.
    """
    head = _HEADLINE.search(text)
    if head is None:
        raise DataFormatError("no 'Recognition accuracy, <split>-wise nested KxK CV on N images (M rectangles)' headline")
    learner_of = {v: k for k, v in LEARNER_LABELS.items()}
    coder_of = {v: k for k, v in CODER_LABELS.items()}
    rows = [line.strip() for line in text.splitlines() if line.strip().startswith("|")]
    if len(rows) < 2 or not rows[0].startswith("| learner |"):
        raise DataFormatError("no '| learner | ... |' table after the headline")
    coders = []
    for label in (c.strip() for c in rows[0].strip("|").split("|")[1:]):
        if label not in coder_of:
            raise DataFormatError(f"unknown coder column {label!r}; expected one of {', '.join(coder_of)}")
        coders.append(coder_of[label])
    results: dict[str, Any] = {}
    for line in rows[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        if cells[0] not in learner_of:
            raise DataFormatError(f"unknown learner row {cells[0]!r}; expected one of {', '.join(learner_of)}")
        if len(cells) != len(coders) + 1:
            raise DataFormatError(f"row {cells[0]!r} has {len(cells) - 1} cells for {len(coders)} coder columns")
        for coder, cell in zip(coders, cells[1:]):
            if cell in ("–", "-", ""):
                continue
            m = _CELL.match(cell)
            if m is None:
                raise DataFormatError(f"cell {cell!r} of row {cells[0]!r}, column {CODER_LABELS[coder]!r} is not 'mean ± std (t s)'")
            learner = learner_of[cells[0]]
            results[f"{learner}_{coder}"] = {
                "learner": learner, "coder": coder, "accuracy_mean": round(float(m["mean"]) / 100, 6), "accuracy_std": round(float(m["std"]) / 100, 6),
                "seconds_combination": float(m["seconds"]), "complete": m["partial"] is None,
            }
    return {"split": head["split"], **{k: int(head[k]) for k in ("n_folds", "n_inner_folds", "n_images", "n_rectangles")}, "results": results}


#: what BENCHMARKS.md section titles add for runs with a per-patch normalization (the main
#: sections are the paper's setting, ``"none"``)
PATCH_NORM_SUFFIXES = {"none": "", "center": ", patches centred one by one", "standardize": ", patches standardized one by one"}


def patch_norm_suffix(patch_norm: str | None) -> str:
    """The section-title suffix of :data:`PATCH_NORM_SUFFIXES` for ``patch_norm`` (None: ``"none"``).

    Raises:
        ConfigError: an unknown ``patch_norm``.
    """
    mode = patch_norm or "none"
    if mode not in PATCH_NORM_SUFFIXES:
        raise ConfigError(f"patch_norm must be one of {', '.join(PATCH_NORM_SUFFIXES)}, got {patch_norm!r}")
    return PATCH_NORM_SUFFIXES[mode]


def read_benchmark_tables(path: str | os.PathLike, patch_norm: str = "none") -> dict[str, dict[str, Any]]:
    """The measured Table 1 sections of a BENCHMARKS.md (``recognition: Table 1, image-wise`` and
    ``object-wise``), each parsed by :func:`parse_table_markdown`, with its ``date`` and
    ``command`` lines added.

    Args:
        path: the BENCHMARKS.md.
        patch_norm: the sections of runs with this per-patch normalization: ``"none"`` (the
            paper's setting, the main sections), ``"center"`` or ``"standardize"`` (the
            sections ending ", patches centred / standardized one by one"; the
            ``configs/recognition`` files set ``standardize``).

    Returns:
        ``{"image": table, "object": table}``; a split without a section is absent.

    Raises:
        DataFormatError: the file is missing, or a section is malformed (the section named).
        ConfigError: an unknown ``patch_norm``.
    """
    suffix = patch_norm_suffix(patch_norm)
    path = Path(path)
    if not path.is_file():
        raise DataFormatError("benchmarks file not found", path)
    text = path.read_text(encoding="utf-8")
    out = {}
    for split in ("image", "object"):
        title = f"recognition: Table 1, {split}-wise{suffix}"
        m = re.search(rf"<!-- begin {re.escape(title)} -->(.*?)<!-- end {re.escape(title)} -->", text, flags=re.S)
        if m is None:
            continue
        body = m.group(1)
        try:
            table = parse_table_markdown(body)
        except DataFormatError as exc:
            raise DataFormatError(f"section {title!r}: {exc}", path) from None
        for key in ("date", "command"):
            meta = re.search(rf"^- {key}: (.+)$", body, flags=re.M)
            table[key] = meta.group(1).strip().strip("`") if meta else None
        out[split] = table
    return out


def table1_comparison(measured: dict[str, dict[str, Any]], paper=None) -> list[dict[str, Any]]:
    """Our measured Table 1 cells beside the paper's published ones.

    Args:
        measured: ``{split: table}`` as :func:`read_benchmark_tables` (or
            :func:`run_recognition_table`) gives.
        paper: published results (default :data:`dlsr_torch.evaluation.paper.PAPER_RESULTS`);
            only recognition ones are used.

    Returns:
        One row per measured cell and per published cell, ordered by split, then learner and
        coder as in Table 1: ``{"split", "combination", "label", "ours_mean", "ours_std",
        "n_images", "paper", "paper_note"}`` (None where a side has no number).
    """
    from dlsr_torch.evaluation.paper import PAPER_RESULTS

    paper = PAPER_RESULTS if paper is None else paper
    published = {(r.split, r.combination): r for r in paper if r.task == "recognition" and r.combination}
    keys = {(split, name) for split, t in measured.items() for name in t["results"]} | set(published)
    order = {f"{l}_{c}": i * len(TABLE1_CODERS) + j for i, l in enumerate(LEARNER_NAMES) for j, c in enumerate(TABLE1_CODERS)}
    rows = []
    for split, name in sorted(keys, key=lambda k: (k[0] != "image", k[0], order.get(k[1], len(order)), k[1])):
        cell = measured.get(split, {}).get("results", {}).get(name)
        pub = published.get((split, name))
        learner, coder = name.split("_", 1)
        rows.append({
            "split": split, "combination": name, "label": combination_label(learner, coder),
            "ours_mean": None if cell is None else cell["accuracy_mean"], "ours_std": None if cell is None else cell["accuracy_std"],
            "n_images": measured[split]["n_images"] if cell is not None else None,
            "paper": None if pub is None else pub.accuracy, "paper_note": "" if pub is None else pub.note,
        })
    return rows


def comparison_markdown(rows: list[dict[str, Any]]) -> str:
    """A markdown table of :func:`table1_comparison` rows (accuracies in %, "–" where unknown)."""
    lines = ["| split | combination | ours (nested CV) | images | paper |", "|---|---|---|---|---|"]
    for r in rows:
        ours = "–" if r["ours_mean"] is None else f"{100 * r['ours_mean']:.2f} ± {100 * r['ours_std']:.2f}"
        images = "–" if r["n_images"] is None else str(r["n_images"])
        pub = "–" if r["paper"] is None else f"{100 * r['paper']:.2f} ({r['paper_note']})"
        lines.append(f"| {r['split']}-wise | {r['label']} | {ours} | {images} | {pub} |")
    return "\n".join(lines) + "\n"

def run_dictionary_size_sweep(
    dataset,
    config: PipelineConfig,
    sizes: Sequence[int],
    out_dir: str | os.PathLike,
    *,
    split: str = "image",
    n_folds: int = 5,
    n_inner_folds: int = 5,
    grid: CVGrid | None = None,
    seed: int = 0,
    progress: bool = True,
) -> dict[str, Any]:
    """Fig. 5: nested-CV accuracy of ``config`` for each dictionary size d in ``sizes``;
    writes ``fig5_<split>.json`` and ``fig5_<split>.md``."""
    out_dir = Path(out_dir)
    (out_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    crops = crops_of_dataset(dataset, size=config.crop_size, progress=progress)
    points = []
    for d in sizes:
        cfg = config.replace(n_components=int(d))
        r = nested_cross_validation(
            dataset, cfg, split=split, n_folds=n_folds, n_inner_folds=n_inner_folds, grid=grid, seed=seed,
            checkpoint=out_dir / "checkpoints" / f"{cfg.learner}_{cfg.coder}_d{d}_{split}.json", progress=progress, crops=crops,
        )
        points.append({"n_components": int(d), "accuracy_mean": r["accuracy_mean"], "accuracy_std": r["accuracy_std"],
                       "complete": r["complete"], "seconds": r["seconds_folds"]})
    result = {"learner": config.learner, "coder": config.coder, "split": split, "n_folds": n_folds, "n_inner_folds": n_inner_folds,
              "n_images": len(dataset), "points": points}
    md = [f"Accuracy against dictionary size d, {config.learner.upper()}-{config.coder.upper()}, {split}-wise nested "
          f"{n_folds}x{n_inner_folds} CV on {len(dataset)} images.", "", "| d | accuracy % | std % | wall time s |", "|---|---|---|---|"]
    md += [f"| {p['n_components']} | {100 * p['accuracy_mean']:.2f} | {100 * p['accuracy_std']:.2f} | {p['seconds']:.0f} |" for p in points]
    (out_dir / f"fig5_{split}.json").write_text(strict_json(result, indent=1))
    (out_dir / f"fig5_{split}.md").write_text("\n".join(md) + "\n")
    return result
