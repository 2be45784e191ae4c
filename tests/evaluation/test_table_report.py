"""Reading Table 1 back from markdown (BENCHMARKS.md sections) and setting it beside the paper."""

from __future__ import annotations

import pytest

from dlsr_torch.errors import ConfigError, DataFormatError
from dlsr_torch.evaluation.paper import PAPER_DETECTION, PAPER_TABLE1_BEST, paper_result
from dlsr_torch.evaluation.tables import (
    combination_label,
    comparison_markdown,
    parse_table_markdown,
    read_benchmark_tables,
    table1_comparison,
    table_markdown,
)
from tests.conftest import PROJECT_ROOT


def _table(split="image", results=None):
    results = results if results is not None else {
        "nkm_n": {"accuracy_mean": 0.926844, "accuracy_std": 0.016688, "seconds_combination": 297.02, "complete": True},
        "gsvq_st": {"accuracy_mean": 0.95243, "accuracy_std": 0.02105, "seconds_combination": 737.4, "complete": True},
        "odl1_mlars": {"accuracy_mean": 0.5, "accuracy_std": 0.0, "seconds_combination": 12.0, "complete": False},
    }
    return {"split": split, "n_folds": 5, "n_inner_folds": 3, "n_images": 80, "n_rectangles": 615, "results": results}


def test_parse_inverts_table_markdown():
    table = _table()
    parsed = parse_table_markdown(table_markdown(table))
    assert {k: parsed[k] for k in ("split", "n_folds", "n_inner_folds", "n_images", "n_rectangles")} == {
        "split": "image", "n_folds": 5, "n_inner_folds": 3, "n_images": 80, "n_rectangles": 615}
    assert set(parsed["results"]) == set(table["results"])
    for name, want in table["results"].items():
        got = parsed["results"][name]
        assert got["learner"] + "_" + got["coder"] == name
        # the markdown keeps 0.01 % and whole seconds
        assert got["accuracy_mean"] == pytest.approx(want["accuracy_mean"], abs=5e-5)
        assert got["accuracy_std"] == pytest.approx(want["accuracy_std"], abs=5e-5)
        assert got["seconds_combination"] == round(want["seconds_combination"])
        assert got["complete"] is want["complete"]


def test_parse_errors_name_the_problem():
    with pytest.raises(DataFormatError, match="headline"):
        parse_table_markdown("| learner | N |\n|---|---|\n| NKM | 90.00 ± 1.00 (3 s) |\n")
    good = table_markdown(_table())
    with pytest.raises(DataFormatError, match="unknown learner row 'KSVD'"):
        parse_table_markdown(good.replace("| NKM |", "| KSVD |"))
    with pytest.raises(DataFormatError, match="not 'mean ± std"):
        parse_table_markdown(good.replace("92.68 ± 1.67", "92.68 +- 1.67"))
    with pytest.raises(DataFormatError, match="unknown coder column 'SC'"):
        parse_table_markdown(good.replace("| ST |", "| SC |"))


def _benchmarks(tmp_path, sections, suffix=""):
    body = ["# Benchmarks", "", "<!-- begin core: other -->", "## core: other", "| a | b |", "<!-- end core: other -->", ""]
    for split, table in sections.items():
        title = f"recognition: Table 1, {split}-wise{suffix}"
        body += [f"<!-- begin {title} -->", f"## {title}", "", "- date: 2026-01-02 03:04",
                 f"- command: `python tests/benchmarks/bench_table1.py --split {split}`", "", table_markdown(table),
                 "Paper: 96.86 %.", f"<!-- end {title} -->", ""]
    path = tmp_path / "BENCHMARKS.md"
    path.write_text("\n".join(body))
    return path


def test_read_benchmark_tables_finds_both_splits(tmp_path):
    obj = _table("object", {"nkm_n": {"accuracy_mean": 0.952, "accuracy_std": 0.0274, "seconds_combination": 162, "complete": True}})
    tables = read_benchmark_tables(_benchmarks(tmp_path, {"image": _table(), "object": obj}))
    assert set(tables) == {"image", "object"}
    assert tables["object"]["results"]["nkm_n"]["accuracy_mean"] == pytest.approx(0.952)
    assert tables["image"]["date"] == "2026-01-02 03:04"
    assert tables["image"]["command"] == "python tests/benchmarks/bench_table1.py --split image"
    only_image = read_benchmark_tables(_benchmarks(tmp_path, {"image": _table()}))
    assert set(only_image) == {"image"}


def test_read_benchmark_tables_picks_the_patch_norm_sections(tmp_path):
    path = _benchmarks(tmp_path, {"image": _table()}, suffix=", patches standardized one by one")
    assert read_benchmark_tables(path) == {}  # the main sections are the paper's setting
    assert set(read_benchmark_tables(path, patch_norm="standardize")) == {"image"}
    with pytest.raises(ConfigError, match="patch_norm must be one of"):
        read_benchmark_tables(path, patch_norm="whiten")


def test_read_benchmark_tables_errors(tmp_path):
    with pytest.raises(DataFormatError, match="not found"):
        read_benchmark_tables(tmp_path / "missing.md")
    path = _benchmarks(tmp_path, {"image": _table()})
    path.write_text(path.read_text().replace("92.68 ± 1.67", "oops"))
    with pytest.raises(DataFormatError, match="section 'recognition: Table 1, image-wise'"):
        read_benchmark_tables(path)


def test_the_repository_benchmarks_parse():
    """The committed BENCHMARKS.md (what notebook 02 reads) parses, and every cell is a rate."""
    tables = read_benchmark_tables(PROJECT_ROOT / "BENCHMARKS.md")
    normed = read_benchmark_tables(PROJECT_ROOT / "BENCHMARKS.md", patch_norm="standardize")
    assert set(tables) == set(normed) == {"image", "object"}
    for table in [*tables.values(), *normed.values()]:
        assert table["results"], "a Table 1 section without any measured cell"
        for cell in table["results"].values():
            assert 0.0 <= cell["accuracy_mean"] <= 1.0


def test_comparison_sets_ours_beside_the_paper():
    measured = {"image": _table(), "object": _table("object", {"nkm_n": _table()["results"]["nkm_n"]})}
    rows = table1_comparison(measured)
    by_key = {(r["split"], r["combination"]): r for r in rows}
    # every measured cell, plus the paper's best cell (not measured here)
    assert set(by_key) == {("image", "nkm_n"), ("image", "gsvq_st"), ("image", "odl1_mlars"), ("object", "nkm_n"), ("image", "nkm_lars")}
    best = by_key[("image", "nkm_lars")]
    assert best["paper"] == PAPER_TABLE1_BEST.accuracy == 0.9686 and best["ours_mean"] is None
    assert by_key[("image", "nkm_n")]["paper"] is None  # not known, not invented
    # Table 1 order: image-wise first, learners then coders as in the paper
    assert [r["combination"] for r in rows] == ["odl1_mlars", "gsvq_st", "nkm_lars", "nkm_n", "nkm_n"]
    md = comparison_markdown(rows)
    assert "| image-wise | NKM-LARS | – | – | 96.86" in md
    assert "| image-wise | NKM-N | 92.68 ± 1.67 | 80 | – |" in md


def test_combination_label_is_table1s_name():
    assert [combination_label(*c) for c in [("nkm", "lars"), ("odl0", "n"), ("rp", "mlars"), ("gsvq", "st")]] == [
        "NKM-LARS", "ODL-0-N", "RP-mLARS", "GSVQ-ST"]
    assert combination_label("pca", "n") == "pca-N"  # an unknown learner keeps its own name


def test_paper_numbers():
    assert paper_result("detection", "image") is PAPER_DETECTION["image"]
    assert PAPER_DETECTION["image"].accuracy == 0.8940 and PAPER_DETECTION["object"].accuracy == 0.8879
    assert paper_result("recognition", "image", "nkm_lars") is PAPER_TABLE1_BEST
    assert paper_result("recognition", "image", "nkm_n") is None
