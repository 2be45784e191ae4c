"""The benchmark scripts' bookkeeping: a fold computed by another run is never reported as this
one's, and a section's kept rows are neither doubled nor dropped."""

from __future__ import annotations

import json

import pytest

from tests.benchmarks.bench_min_spacing import load_fold, variants


def test_min_spacing_fold_checkpoint_of_another_run_is_refused(tmp_path):
    key = {"config": {"n_components": 300}, "split": "image", "threads": 2, "cells": "lattice", "data": {"sha1": "ab"}}
    f = tmp_path / "fold0.json"
    runs = variants([0.0, 2.0], False)
    assert runs == [(0.0, False), (2.0, False)]
    assert load_fold(f, key, runs) is None  # nothing yet
    f.write_text(json.dumps({"key": key, "per_spacing": {"0.0": [], "2.0": []}}))
    assert load_fold(f, key, runs)["key"] == key
    assert load_fold(f, key, variants([0.0, 3.0], False)) is None  # a spacing it lacks: recomputed
    both = variants([0.0, 2.0], True)  # --learned-sizes: each spacing again with learned sizes
    assert both == [(0.0, False), (2.0, False), (0.0, True), (2.0, True)]
    assert load_fold(f, key, both) is None
    f.write_text(json.dumps({"key": key, "per_spacing": {"0.0": [], "2.0": [], "0.0+learned": [], "2.0+learned": []}}))
    assert load_fold(f, key, both)["key"] == key and load_fold(f, key, runs)["key"] == key
    f.write_text(json.dumps({"key": key, "per_spacing": {"0.0": [], "2.0": []}}))
    # checkpoints from before the lattice-anchored cells lack the field; other threads, other data
    for name, value in (("cells", None), ("threads", 1), ("data", {"sha1": "cd"})):
        old = {n: v for n, v in key.items() if n != name}
        if value is not None:
            old[name] = value
        f.write_text(json.dumps({"key": old, "per_spacing": {"0.0": [], "2.0": []}}))
        with pytest.raises(SystemExit, match=rf"another run \(its {name} differ"):
            load_fold(f, key, runs)
        assert json.loads(f.read_text())["key"] == old  # left as it was


_HEAD = "HEAD PARAGRAPH"
_SECTION = f"""
{_HEAD}

| combination | accuracy % | per fold | highest score % | s per image (fast) | wall s (train + mine + detect) |
|---|---|---|---|---|---|
| NKM-N | 87.50 ± 6.85 | 75.0 93.8 87.5 87.5 93.8 | 61.25 | 9.0 | 2146 |
| NKM-N, no size prior (3 of 5 folds) | 80.00 | 75.0 81.2 83.8 |  | 9.0 | 1200 |
| GSVQ-ST | 86.25 ± 4.68 | 81.2 87.5 87.5 81.2 93.8 | 61.25 | 4.5 | 1170 |
"""


def test_table2_keep_measured_replaces_a_run_that_went_further_and_keeps_the_others(monkeypatch):
    import tests.benchmarks.bench_table2 as b

    monkeypatch.setattr(b, "read_section", lambda title: _SECTION)
    rows = [["NKM-N", "88.00 ± 1.00", "x", "", "9.0", "2000"],
            ["NKM-N, no size prior (4 of 5 folds)", "79.00", "x", "", "9.0", "1600"],
            ["GSVQ-ST", "not run", "", "", "", ""]]
    merged, kept = b._keep_measured(rows, _HEAD, "t")
    # the 3-fold row of the ablation was kept beside its 4-fold row
    assert [r[:2] for r in merged] == [["NKM-N", "88.00 ± 1.00"], ["NKM-N, no size prior (4 of 5 folds)", "79.00"],
                                       ["GSVQ-ST", "86.25 ± 4.68"]]
    assert kept == ["GSVQ-ST"]
    # --only nkm_n: GSVQ-ST is not among this run's rows at all, and was dropped from the section
    merged, kept = b._keep_measured([["NKM-N", "not run", "", "", "", ""]], _HEAD, "t")
    assert [r[0] for r in merged] == ["NKM-N", "NKM-N, no size prior (3 of 5 folds)", "GSVQ-ST"]
    assert kept == [r[0] for r in merged]
    with pytest.raises(SystemExit, match="another main run"):
        b._keep_measured(rows, "OTHER HEAD", "t")


def test_table2_variant_note_says_when_the_models_differ():
    """With --detector-negatives the fold's fast detector mines negatives: a --min-spacing run
    mines with its own detector, so its models are not the default run's."""
    import argparse

    import tests.benchmarks.bench_table2 as b

    assert b._models_compared(argparse.Namespace(detector_negatives=0)).startswith("the same models")
    note = b._models_compared(argparse.Namespace(detector_negatives=20))
    assert note.startswith("not the same models") and "20 detector negatives" in note


def test_table2_learned_sizes_runs_are_a_variant_of_their_own():
    """--learned-sizes passes learned_sizes=True to the fast detector, under checkpoints of its own
    whose default-detector partner is the name without the suffix."""
    import argparse

    import tests.benchmarks.bench_table2 as b

    args = argparse.Namespace(exact_band=False, min_spacing=2.0, learned_sizes=True)
    assert b._detector_variant(args) == {"min_spacing": 2.0, "learned_sizes": True}
    assert b._variant_suffix(args) == "_ms2_learned" and b._variant_words(args) == "min_spacing 2 px and learned sizes"
    plain = argparse.Namespace(exact_band=False, min_spacing=0.0, learned_sizes=False)
    assert b._detector_variant(plain) == {} and b._variant_suffix(plain) == ""
    only = argparse.Namespace(exact_band=False, min_spacing=0.0, learned_sizes=True)
    name = "nkm_n_image_c300" + b._variant_suffix(only) + ".json"
    assert name.replace(f"{b._variant_suffix(only)}.json", ".json") == "nkm_n_image_c300.json"


def test_table2_precision_runs_are_a_variant_of_their_own():
    """--precision bf16 passes precision="bf16" to the fast detector, under checkpoints ending in
    _bf16, paired with the default detector's run of the same models."""
    import argparse

    import tests.benchmarks.bench_table2 as b

    args = argparse.Namespace(exact=False, exact_band=False, min_spacing=0.0, learned_sizes=False, precision="bf16")
    assert b._detector_variant(args) == {"precision": "bf16"}
    assert b._variant_suffix(args) == "_bf16" and b._variant_words(args) == "precision bf16"
    with_sizes = argparse.Namespace(exact=False, exact_band=False, min_spacing=0.0, learned_sizes=True, precision="bf16x3")
    assert b._variant_suffix(with_sizes) == "_learned_bf16x3"
    assert b._variant_words(with_sizes) == "learned sizes and precision bf16x3"


def test_table2_rescore_runs_are_a_variant_paired_with_the_exact_run():
    """--rescore N passes rescore_top=N to the fast detector, under checkpoints ending in _rs<N>;
    its exact twin is the exact detector's run with the same sizes and none of the fast options."""
    import argparse
    from pathlib import Path

    import tests.benchmarks.bench_table2 as b

    args = argparse.Namespace(exact=False, exact_band=False, min_spacing=0.0, learned_sizes=False, precision=None, rescore=300)
    assert b._detector_variant(args) == {"rescore_top": 300}
    assert b._variant_suffix(args) == "_rs300" and b._variant_words(args) == "its best 300 re-scored exactly"
    twin, path = b._exact_twin(args, Path("out/nkm_n_image_c300_rs300.json"))
    assert twin.exact and not twin.rescore and path == Path("out/nkm_n_image_c300_exact.json")
    assert b._detector_variant(twin) == {}
    sized = argparse.Namespace(exact=False, exact_band=False, min_spacing=0.0, learned_sizes=True, precision="bf16", rescore=50)
    assert b._variant_suffix(sized) == "_learned_bf16_rs50"
    twin, path = b._exact_twin(sized, Path(f"nkm_n_object_c300{b._variant_suffix(sized)}.json"))
    assert path == Path("nkm_n_object_c300_exact_learned.json") and b._detector_variant(twin) == {"learned_sizes": True}


def test_table2_exact_runs_pair_with_the_fast_run_and_count_agreement():
    """--exact runs the exact detector under checkpoints ending in _exact, paired with the fast run
    of the same name; the paired note counts the images each gets right and the top-1s that agree
    under the rectangle metric."""
    import argparse

    import tests.benchmarks.bench_table2 as b

    args = argparse.Namespace(exact=True, exact_band=False, min_spacing=0.0, learned_sizes=False)
    assert b._detector_variant(args) == {} and b._variant_suffix(args) == "_exact"
    assert b._variant_words(args) == "the exact detector"
    both = argparse.Namespace(exact=True, exact_band=False, min_spacing=0.0, learned_sizes=True)
    assert b._detector_variant(both) == {"learned_sizes": True} and b._variant_suffix(both) == "_exact_learned"
    square = [[0.0, 0.0], [20.0, 0.0], [20.0, 20.0], [0.0, 20.0]]
    moved = [[x + 15.0, y] for x, y in square]  # IoU 5/35 with the square: no agreement
    near = [[x + 2.0, y] for x, y in square]
    exact = [{"fold": 0, "per_image": [{"image_id": "a", "success": True, "top1": square},
                                       {"image_id": "b", "success": False, "top1": square},
                                       {"image_id": "c", "success": True, "top1": square}]}]
    fast = [{"fold": 0, "per_image": [{"image_id": "a", "success": True, "top1": near},
                                      {"image_id": "b", "success": True, "top1": moved}]}]
    note = b._paired(exact, fast, "the exact detector", "the fast detector")
    assert note.startswith("on the 2 test images both runs detected on, top-1 right 1 times with the exact detector and 2 with the fast")
    assert "only with the exact detector on 0, only with the fast detector on 1" in note
    assert note.endswith("agree (rectangle metric, one against the other) on 1 of 2")


def test_table2_test_images_subset_is_the_variant_only(monkeypatch):
    """--test-images N detects on the first N test images of each fold, under checkpoints ending
    in _first<N>; the default detector's run it is paired with is read whole (all its images)."""
    import argparse
    from pathlib import Path

    import tests.benchmarks.bench_table2 as b

    args = argparse.Namespace(exact=True, exact_band=False, min_spacing=0.0, learned_sizes=False, precision=None, rescore=0,
                              test_images=4, split="image", folds=5, proposals=0, mine_top=0, hard_negatives=20,
                              consensus_temperature=1.0)
    assert b._variant_suffix(args) == "_exact_first4" and b._detector_variant(args) == {}
    name = "rp_n_object_c300" + b._variant_suffix(args) + ".json"
    assert name.replace(f"{b._variant_suffix(args)}.json", ".json") == "rp_n_object_c300.json"
    seen = []
    monkeypatch.setattr(b, "detection_cross_validation", lambda ds, config, **kw: seen.append(kw) or {"folds": []})
    config = argparse.Namespace(coder="n")
    b._cv_folds(None, config, args, Path("x.json"), size_prior=1.0, detector_negatives=0, compute=False)
    b._cv_folds(None, config, args, Path("y.json"), size_prior=1.0, detector_negatives=0, compute=False, variant=False)
    assert [kw["max_test_images"] for kw in seen] == [4, None]
    assert [kw["detector"] for kw in seen] == ["exact", "fast"]
    whole = argparse.Namespace(**{**vars(args), "test_images": 0})
    assert b._variant_suffix(whole) == "_exact"
    seen.clear()
    b._cv_folds(None, config, whole, Path("x.json"), size_prior=1.0, detector_negatives=0, compute=False)
    assert seen[0]["max_test_images"] is None


def test_table2_default_run_is_restricted_to_the_subsets_images():
    """A --test-images run's paired default-detector row counts only the images that run detected
    on, fold by fold, with both accuracies recomputed there."""
    import tests.benchmarks.bench_table2 as b

    plain = [{"fold": 0, "accuracy": 0.5, "accuracy_score_top1": 0.25, "seconds": 9.0, "seconds_per_image": 1.0,
              "per_image": [{"image_id": "a", "success": True, "success_score_top1": True},
                            {"image_id": "b", "success": True, "success_score_top1": False},
                            {"image_id": "c", "success": False, "success_score_top1": False},
                            {"image_id": "d", "success": False, "success_score_top1": False}]},
             {"fold": 1, "accuracy": 1.0, "seconds": 1.0, "seconds_per_image": 1.0,
              "per_image": [{"image_id": "e", "success": True}]}]
    variant = [{"fold": 0, "per_image": [{"image_id": "a", "success": False}, {"image_id": "c", "success": True}]}]
    got = b._on_images(plain, variant)
    assert len(got) == 1 and [p["image_id"] for p in got[0]["per_image"]] == ["a", "c"]
    assert got[0]["accuracy"] == 0.5 and got[0]["accuracy_score_top1"] == 0.5 and got[0]["n_test_images"] == 2
    assert plain[0]["accuracy"] == 0.5 and len(plain[0]["per_image"]) == 4  # the run's own record is left alone
    # without each image's seconds (older checkpoints) the fold's mean stays; with them, the subset's
    assert got[0]["seconds_per_image"] == 1.0 and got[0]["seconds"] == 9.0
    for p, sec in zip(plain[0]["per_image"], (0.5, 3.0, 2.5, 3.0)):
        p["seconds"] = sec
    timed = b._on_images(plain, variant)
    assert timed[0]["seconds_per_image"] == 1.5 and timed[0]["seconds"] == 9.0  # (0.5 + 2.5) / 2, not the fold's 1.0


def test_write_section_reports_the_hand_notes_it_drops(monkeypatch, tmp_path, capsys):
    import tests.benchmarks._report as r

    bench = tmp_path / "BENCHMARKS.md"
    bench.write_text("# B\n\n<!-- begin s -->\n## s\n\n- date: x\n- note (added by hand): keep me\n\nold\n<!-- end s -->\n")
    monkeypatch.setattr(r, "BENCHMARKS", bench)
    r.write_section("s", "new body", cmd="c")
    text = bench.read_text()
    assert "new body" in text and "old" not in text and "keep me" not in text
    err = capsys.readouterr().err
    assert "1 hand-added note(s)" in err and "- note (added by hand): keep me" in err
    r.write_section("s", "newer body", cmd="c")  # nothing by hand left: nothing said
    assert "hand-added" not in capsys.readouterr().err


def test_detection_section_names_keep_each_kind_of_run_apart():
    import argparse

    from tests.benchmarks.bench_detection import section_name

    def args(**kw):
        base = dict(config="nkm_n", split="image", fold=0, patch_norm=None, learned_sizes=False, exact_reference=False)
        return argparse.Namespace(**{**base, **kw})

    assert section_name(args(), "NKM-N", 8, "bf16x3") == "detection: fast vs exact"
    assert section_name(args(), "NKM-N", 0, "bf16x3") == "detection: fast detector alone"
    full = section_name(args(config="gsvq_st", split="object", fold=2, learned_sizes=True, exact_reference=True),
                        "GSVQ-ST", 2, "float32", "bf16")
    assert full == ("detection: fast vs exact, GSVQ-ST, object-wise fold 2, float32 matmul, learned sizes, against bf16, "
                    "with the per-candidate exact detector")
    # oneDNN's float32 products change both detectors' speeds: a section of their own
    assert section_name(args(), "NKM-N", 2, "float32", None, "onednn") == "detection: fast vs exact, float32 matmul, oneDNN float32"
    # the per-candidate reference runs on the exact images only: a run without them names none
    assert section_name(args(exact_reference=True), "NKM-N", 0, "float32") == "detection: fast detector alone, float32 matmul"
    # the 16-image "against bf16" section is not the one a per-candidate run writes
    assert (section_name(args(exact_reference=True), "NKM-N", 2, "float32", "bf16")
            != section_name(args(), "NKM-N", 2, "float32", "bf16"))


def test_phase_timer_counts_nested_phases_once(monkeypatch):
    """bench_detection_phases' timer: a phase's time is its calls' time less that of the patched
    calls they make, so the phases add up to the whole; the patches come off again."""
    import types

    import tests.benchmarks.bench_detection_phases as b

    clock = {"t": 0.0}
    monkeypatch.setattr(b.time, "perf_counter", lambda: clock["t"])

    def tick(dt):
        clock["t"] += dt

    owner = types.SimpleNamespace()
    owner.inner = lambda: tick(2.0)

    def outer():
        tick(1.0)
        owner.inner()
        owner.inner()
        tick(0.5)

    owner.outer = outer
    inner = owner.inner
    timer = b.PhaseTimer()
    timer.patch(owner, "inner", "inner")
    timer.patch(owner, "outer", "outer")
    owner.outer()
    owner.inner()
    assert timer.take() == {"outer": 1.5, "inner": 6.0}
    assert timer.take() == {}
    timer.restore()
    assert owner.inner is inner and owner.outer is outer
