"""The study notebooks: each runs headless, top to bottom, on bumpy at a small resolution, and is shipped with
its outputs (executed by ``notebooks/run_all.py``)."""

from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

HERE = Path(__file__).parent.parent / "notebooks"
NOTEBOOKS = sorted(HERE.glob("*.ipynb"))

#: What each notebook must print: the words of its answer.
EXPECT = {
    "variants": ("Mrays/s", "stack-lds", "singular_localStack", "bounding term", "fastest on total",
                 "agrees with Embree", "partition-copy", "bvh2_static_threadPerRay_inplace", "variants on bounce1",
                 "sensitivity (Mrays/s)", "under the calibration's other hypothesis"),
    "stack_placement": ("waves/CU", "deepest stack", "16-bit", "bank-conflict", "fastest placement",
                        "traced on bumpy, 64 x 16-bit entries", "against 32-bit"),
    "coherence": ("SIMD eff", "depth", "pixel mean", "bounce1 against primary"),
    "treelets": ("BVH nodes", "treelet", "stack-lds", "implicit-stack-lds bounce1: L1 hit", "fastest at"),
    "hardware": ("wave32", "128 CUs", "bounce1 ranking", "rerun: 8 cells reused, 0 computed"),
}


#: Notebooks whose shipped outputs must include figures (read on a repository page without running them).
PLOTS = ("variants", "stack_placement", "coherence")


def _text(nb) -> str:
    return "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
                   if o.get("output_type") == "stream")


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path, monkeypatch):
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setenv("SIMT_RAYCAST_NOTEBOOK_SCENE", "bumpy")
    monkeypatch.setenv("SIMT_RAYCAST_NOTEBOOK_RES", "32x24")
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(path.parent)}})
    client.execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not any(o.get("output_type") == "error" for o in outputs)
    text = _text(nb)
    assert "scene bumpy" in text
    for word in EXPECT[path.stem]:
        assert word in text, f"{path.name} printed no {word!r}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_is_a_study_shipped_with_outputs(path):
    nb = nbformat.read(path, as_version=4)
    first = nb.cells[0]
    assert first.cell_type == "markdown" and first.source.startswith("# ") and "?" in first.source.splitlines()[0]
    assert nb.cells[-1].cell_type == "markdown" and nb.cells[-1].source.startswith("## Conclusion")
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(c.get("outputs") for c in code), f"{path.name} is not shipped with its outputs"
    assert not any(o.get("output_type") == "error" for c in code for o in c.outputs)
    if path.stem in PLOTS:
        assert any("image/png" in o.get("data", {}) for c in code for o in c.outputs), f"{path.name} has no figure"


def test_the_five_studies_are_there():
    assert {p.stem for p in NOTEBOOKS} == set(EXPECT)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_shipped_outputs_are_those_of_the_code_beside_them(path):
    """Each notebook prints the code version of the modules it ran; it must be today's for those modules.

    A change of code (not of comments or docstrings) in any module a notebook
    used, or of the data the code reads, makes its shipped outputs stale: rerun
    ``python notebooks/run_all.py``.
    """
    from simt_raycast import codeversion

    nb = nbformat.read(path, as_version=4)
    version, files = codeversion.parse_stamp(_text(nb))
    missing = [f for f in files if not (codeversion.ROOT / f).is_file()]
    assert not missing, f"{path.name} ran modules that no longer exist: {missing}; rerun notebooks/run_all.py"
    assert version == codeversion.code_version(files), (
        f"{path.name} was executed with code {version}, but its modules are now {codeversion.code_version(files)}: "
        "rerun python notebooks/run_all.py")
    assert "simt_raycast/experiment.py" in files  # the stamp saw the notebook's own work
