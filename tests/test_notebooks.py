"""The research notebooks (notebooks/*.ipynb) execute top to bottom on their small setting.

Each runs in a fresh kernel with ``DLSR_NOTEBOOK_SMALL=1`` (see :mod:`dlsr_torch.viz.notebook`),
its working directory ``notebooks/`` as in Jupyter; a cell that raises fails the test with the
cell's traceback. The Cornell cells run when ``../shared/cornell`` (or ``$DLSR_CORNELL``) is
there and print a note and skip when it is not (or fall back to synthetic scenes); the runs
without it are exercised for every notebook with a Cornell branch, whether or not the data is
here. Besides running, the outputs must hold the measured numbers they print (no NaN, each
accuracy a percentage), not only the paper's constants.

The runs execute in the background from the end of collection on, one at a time, on the core
the rest of the suite leaves idle (:mod:`tests._notebook_runs`); :func:`notebook_runs_of` tells
``tests/conftest.py`` which run each selected test needs.
"""

from __future__ import annotations

import re

import pytest

from tests import _notebook_runs as runs
from tests._notebook_runs import NO_CORNELL, NOTEBOOK_DIR

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")
pytest.importorskip("matplotlib")

NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("[0-9][0-9]_*.ipynb"))
#: pictures each notebook shows at least (02 shows tables only)
MIN_PICTURES = {"01_quickstart": 4, "03_detections": 1, "04_fig5": 1, "05_fig6_atoms": 2}
#: accuracies each notebook prints, as regular expressions with one number (a percentage)
MEASURED = {
    "01_quickstart": [r"([\d.]+) % right on the labelled rectangles"],
    "03_detections": [r"\| exact \(ours\) \| ([\d.]+)", r"\| fast \(ours\) \| ([\d.]+)"],
}
#: the notebooks that use Cornell when it is there, and what they print without it
FALLBACK = {"03_detections": "detecting on synthetic scenes instead", "05_fig6_atoms": "learning on synthetic scenes instead",
            "06_stacking_export": "using synthetic scenes instead"}
#: what each notebook's outputs must show besides running (the paper's numbers beside ours)
EXPECTED = {
    "02_table1": ["| learner | LARS |", "NKM-LARS |", "96.86"],
    "03_detections": ["| exact (ours) |", "| fast (ours) |", "89.40 %"],
    "04_fig5": ["| d | accuracy % |"],
}


def notebook_runs_of(item) -> list[tuple[str, str]]:
    """The notebook runs ``(kind, stem)`` (:mod:`tests._notebook_runs`) that test ``item`` of
    this module reads: queued by ``tests/conftest.py`` when collection ends."""
    name = item.originalname if hasattr(item, "originalname") else item.name
    params = getattr(getattr(item, "callspec", None), "params", {})
    if name == "test_notebook_runs_on_the_small_setting":
        return [("small", params["path"].stem)]
    if name == "test_notebook_falls_back_to_synthetic_scenes_without_cornell":
        return [("no_cornell", params["stem"])]
    if name == "test_quickstart_skips_cornell_cleanly_without_it":
        return [("no_cornell", "01_quickstart")]
    return []


def _text(nb) -> str:
    out = []
    for cell in nb.cells:
        for o in cell.get("outputs", []):
            data = o.get("data", {})
            out.append(o.get("text", "") if o.get("output_type") == "stream" else data.get("text/markdown", "") + data.get("text/plain", ""))
    return "\n".join(out)


def _n_images(nb) -> int:
    return sum("image/png" in o.get("data", {}) for c in nb.cells for o in c.get("outputs", []))


def test_the_notebooks_are_there():
    names = [p.name for p in NOTEBOOKS]
    assert names[:6] == ["01_quickstart.ipynb", "02_table1.ipynb", "03_detections.ipynb", "04_fig5.ipynb", "05_fig6_atoms.ipynb",
                         "06_stacking_export.ipynb"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_is_committed_without_outputs_and_explains_itself(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    assert nb.cells[0].cell_type == "markdown" and nb.cells[0].source.startswith("# "), "the first cell says what the notebook shows"
    for i, cell in enumerate(nb.cells):
        if cell.cell_type == "code":
            assert not cell.outputs and cell.execution_count is None, f"cell {i} has outputs; clear them before committing"
            assert "import train" not in cell.source and "from tests" not in cell.source, f"cell {i}: notebooks import dlsr_torch only"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs_on_the_small_setting(path):
    nb = runs.result("small", path.stem)
    text = _text(nb)
    assert "setting: small (CI)" in text
    assert _n_images(nb) >= MIN_PICTURES.get(path.stem, 0), f"{path.name} shows fewer pictures than it should"
    if "Cornell absent" in text:
        assert "note:" in text and "skipped" in text
    for expected in EXPECTED.get(path.stem, []):
        assert expected in text, f"{path.name}: {expected!r} not in its outputs"
    _check_measured(path.stem, text)


def _check_measured(stem: str, text: str) -> None:
    # Python prints a NaN number as "nan" (the data summaries' "NaN rectangles" are words)
    assert not re.search(r"(?<![A-Za-z])nan(?![A-Za-z])", text), f"{stem}: a NaN in its outputs"
    if stem == "06_stacking_export":  # the folded conv is the layer's coding, to float32 roundoff
        gaps = re.findall(r"layer codes\| = ([0-9.e+-]+) over", text)
        assert gaps and all(float(g) < 1e-4 for g in gaps), f"{stem}: conv vs layer codes {gaps}"
    for pattern in MEASURED.get(stem, []):
        found = re.findall(pattern, text)
        assert found, f"{stem}: no {pattern!r} in its outputs"
        assert all(0.0 <= float(v) <= 100.0 for v in found), f"{stem}: {pattern!r} gave {found}, not percentages"


@pytest.mark.parametrize("stem", sorted(FALLBACK))
def test_notebook_falls_back_to_synthetic_scenes_without_cornell(stem):
    nb = runs.result("no_cornell", stem)
    text = _text(nb)
    assert FALLBACK[stem] in text and NO_CORNELL in text, text[:2000]
    if stem == "06_stacking_export":
        assert re.search(r"over the [1-9]\d* fully valid patch positions", text)
    assert _n_images(nb) >= MIN_PICTURES.get(stem, 0)
    _check_measured(stem, text)


def test_quickstart_skips_cornell_cleanly_without_it():
    nb = runs.result("no_cornell", "01_quickstart")
    text = _text(nb)
    assert "Cornell absent" in text and "note: the Cornell part needs the real Cornell data" in text and NO_CORNELL in text
    assert "Cornell: trained on" not in text
