"""The variant table: layout, pooled totals, formats, Embree marks, growth with the registry, the command."""

import csv
import dataclasses
import io
import json
import math

import pytest

from simt_raycast.cli import main
from simt_raycast.experiment import compare
from simt_raycast.table import MARK, VariantTable, measure
from simt_raycast.tablecell import METRICS, Cell
from simt_raycast.variants import VARIANTS, register_variant, unregister_variant

RES = (32, 24)
KINDS = ("primary", "ao")


@pytest.fixture(scope="module")
def extra_variant():
    """A fourth registered variant (the LDS stack again, under a new name), removed afterwards."""
    v = register_variant(dataclasses.replace(VARIANTS["stack-lds"], name="test-extra-lds",
                                             description="a registered copy of stack-lds", aliases=("test_extraStack",)))
    yield v
    unregister_variant(v.name)


@pytest.fixture(scope="module")
def cmp(extra_variant):
    return compare("bumpy", kinds=KINDS, resolution=RES)


@pytest.fixture(scope="module")
def table(cmp):
    return VariantTable.from_comparison(cmp, resolution=RES)


def test_rows_are_every_registered_variant_in_registry_order(table, extra_variant):
    block = table.blocks[0]
    assert block.variants == list(VARIANTS)
    assert block.variants[-1] == extra_variant.name and block.kinds == list(KINDS)
    text = table.text()
    lines = text.splitlines()
    assert lines[0].startswith("bumpy (4,604 triangles), fury-x model, 32x24: Mrays/s")
    assert lines[1].split()[:5] == ["variant", "measurement", "name", "total", "primary"]
    body = [ln.split()[0] for ln in lines[3:3 + len(VARIANTS)]]
    assert body == list(VARIANTS)
    assert "singular_localStack" in text and "test_extraStack" in text


def test_total_is_all_rays_over_the_sum_of_their_times(cmp, table):
    for v in VARIANTS:
        rows = [r.row() for r in cmp.runs if r.variant == v]
        rays = sum(r["count"] for r in rows)
        seconds = sum(r["count"] / (r["mrays_per_s"] * 1e6) for r in rows)
        assert table.value("bumpy", v, "total", "mrays_per_s") == pytest.approx(rays / seconds / 1e6, rel=1e-9)
        for r in rows:
            assert table.value("bumpy", v, r["rays"], "mrays_per_s") == pytest.approx(r["mrays_per_s"], rel=1e-9)
            assert table.value("bumpy", v, r["rays"], "simd_efficiency") == pytest.approx(r["simd_efficiency"])
            assert table.value("bumpy", v, r["rays"], "l1_hit_rate") == pytest.approx(r["l1_hit_rate"])
            assert table.value("bumpy", v, r["rays"], "bound") == r["bound"]
        # pooled, not averaged: the total lies between the ray types' values
        effs = [r["simd_efficiency"] for r in rows]
        assert min(effs) <= table.value("bumpy", v, "total", "simd_efficiency") <= max(effs)


def test_pooled_bound_is_the_term_of_most_time():
    a = Cell(rays=10, seconds=1.0, bound_seconds={"latency": 1.0})
    b = Cell(rays=10, seconds=3.0, bound_seconds={"l2_bandwidth": 3.0})
    assert (a + b).value("bound") == "l2_bandwidth"
    assert (a + b).value("mrays_per_s") == pytest.approx(20 / 4.0 / 1e6)
    assert math.isnan(Cell().value("l1_hit_rate"))


def test_tidy_csv_has_one_row_per_scene_variant_ray_type_metric(table):
    rows = list(csv.DictReader(io.StringIO(table.csv())))
    assert len(rows) == len(VARIANTS) * (len(KINDS) + 1) * len(METRICS)
    keys = {(r["scene"], r["variant"], r["rays"], r["metric"]) for r in rows}
    assert len(keys) == len(rows)
    bound = [r for r in rows if r["metric"] == "bound"]
    assert all(r["value"] == "" and r["label"] for r in bound)
    assert all(float(r["value"]) > 0 for r in rows if r["metric"] == "mrays_per_s")
    pd = pytest.importorskip("pandas")
    df = pd.read_csv(io.StringIO(table.csv()))
    assert df["value"].dtype.kind == "f"
    assert set(df["rays"]) == {"total", *KINDS}


def test_json_and_markdown(table):
    d = json.loads(table.format("json"))
    assert d["metrics"] == list(METRICS)
    var = d["scenes"][0]["variants"]
    assert [v["name"] for v in var] == list(VARIANTS)
    assert list(var[0]["columns"]) == ["total", *KINDS]
    assert var[0]["aliases"] == ["singular_localStack"]
    md = table.format("md", ["simd_efficiency", "bound"])
    assert md.count("| variant | measurement name | total | primary | ao |") == 2
    assert "SIMD efficiency" in md and "bounding term" in md


def test_a_cell_that_disagrees_with_embree_is_marked(cmp):
    runs = list(cmp.runs)
    bad = runs[1]
    check = dataclasses.replace(bad.check, tri_mismatch=bad.check.tri_mismatch + 3)
    runs[1] = dataclasses.replace(bad, check=check)
    t = VariantTable(hardware="fury-x", resolution=RES)
    t.add_runs(cmp.accel.scene, runs)
    text = t.text()
    line = next(ln for ln in text.splitlines() if ln.startswith(bad.variant + " "))
    cells = line.split()
    col = ["total", *KINDS].index(bad.kind)
    assert cells[-3 + col].endswith(MARK) and cells[-3].endswith(MARK)  # its cell and its row's total
    assert "hits differ from Embree (3 rays" in text
    assert sum(ln.count(MARK) for ln in text.splitlines()[3:3 + len(VARIANTS)]) == 2
    rec = [r for r in t.records(["mrays_per_s"]) if r["variant"] == bad.variant and r["rays"] == bad.kind]
    assert rec[0]["embree_unexplained"] == 3


def test_bad_metric_and_format(table):
    with pytest.raises(ValueError, match="unknown metric 'speed'"):
        table.text("speed")
    with pytest.raises(ValueError, match="unknown table format"):
        table.format("xml")


def test_measure_and_the_command(tmp_path, capsys):
    t = measure(["bumpy"], variants=["stack-global", "singular_localStack"], kinds=("primary",), resolution=(16, 16))
    # registry order, whatever order they were asked in
    assert t.blocks[0].variants == ["stack-lds", "stack-global"]
    out = tmp_path / "t.csv"
    assert main(["table", "--scenes", "bumpy", "--variants", "stack-lds", "--rays", "primary,bounce1",
                 "--resolution", "16x16", "--format", "csv", "--metric", "mrays_per_s,bound", "--out", str(out),
                 "--no-progress"]) == 0
    rows = list(csv.DictReader(out.open()))
    assert {r["rays"] for r in rows} == {"total", "primary", "bounce1"} and len(rows) == 6
    assert main(["table", "--scenes", "bumpy", "--rays", "primary,bounce7", "--no-progress"]) == 2
    assert "unknown ray type 'bounce7'" in capsys.readouterr().err
    assert main(["table", "--scenes", "bumpy", "--rays", "primary", "--metric", "speed", "--resolution", "8x8",
                 "--variants", "stack-lds", "--no-progress"]) == 2
    assert "unknown metric" in capsys.readouterr().err


def test_a_table_of_a_comparison_names_its_resolution_without_being_told(cmp):
    assert cmp.resolution == RES
    title = VariantTable.from_comparison(cmp).text().splitlines()[0]
    assert title == "bumpy (4,604 triangles), fury-x model, 32x24: Mrays/s"


def test_a_mark_keeps_the_digits_of_its_column_aligned(cmp):
    runs = list(cmp.runs)
    runs[1] = dataclasses.replace(runs[1], check=dataclasses.replace(runs[1].check, t_mismatch=1))
    t = VariantTable(hardware="fury-x", resolution=RES)
    t.add_runs(cmp.accel.scene, runs)
    lines = t.text().splitlines()
    body = lines[3:3 + len(VARIANTS)]
    # every value's decimal point in the same place on every row, marked or not
    points = {tuple(i for i, ch in enumerate(ln) if ch == ".") for ln in body}
    assert len(points) == 1 and len(next(iter(points))) == 1 + len(KINDS), "\n".join(body)
    assert "grazes" in lines[3 + len(VARIANTS)]
    md = t.markdown()
    assert "\\* |" in md and " |" in md and "  |" not in md  # no padding blanks in Markdown cells


def test_asking_for_a_cell_that_was_not_measured_names_it(table):
    with pytest.raises(ValueError, match="ray type 'bounce3' is not in the table of bumpy"):
        table.value("bumpy", "stack-lds", "bounce3", "mrays_per_s")
    with pytest.raises(ValueError, match="variant 'nope' is not in the table"):
        table.value("bumpy", "nope", "primary", "mrays_per_s")
    # the measurements' name of a row finds it
    assert table.value("bumpy", "singular_localStack", "ao", "l1_hit_rate") == table.value(
        "bumpy", "stack-lds", "ao", "l1_hit_rate")
    with pytest.raises(ValueError, match="scene 'sponza' is not in the table"):
        table.value("sponza", "stack-lds", "primary", "mrays_per_s")


def test_progress_counts_runs_not_slices():
    # 160x120 primary rays in slices of whole dispatch rounds (16,384 lanes for the LDS stack's 4 waves a CU):
    # two slices a run; the bar's total is runs, so one tick a run
    ticks = []
    measure(["bumpy"], variants=["stack-lds"], kinds=("primary", "ao"), resolution=(160, 120), chunk_lanes=1,
            progress=ticks.append)
    assert ticks == [1, 1]


def test_one_name_as_a_string_is_one_name_not_its_letters():
    # compare(kinds="primary") said "unknown ray type 'p'"; measure("bumpy") "unknown scene 'b'"
    c = compare("bumpy", kinds="primary", variants="singular_localStack", resolution="8x8")
    assert [(r.kind, r.variant) for r in c.runs] == [("primary", "stack-lds")] and c.resolution == (8, 8)
    t = measure("bumpy", kinds="ao", variants=["stack-lds"], resolution="8x8")
    assert [b.scene for b in t.blocks] == ["bumpy"] and t.blocks[0].kinds == ["ao"]
    with pytest.raises(ValueError, match="resolution must look like 256x192"):
        compare("bumpy", resolution="256 by 192")


def test_every_metric_of_a_cell_is_the_run_row_of_the_same_configuration(cmp, table):
    # the table's cells are rebuilt from counts; each must equal what `run` prints for the run
    for r in cmp.runs:
        row = r.row()
        for m in ("mrays_per_s", "simd_efficiency", "lines_per_request", "l1_hit_rate", "l2_hit_rate"):
            assert table.value("bumpy", r.variant, r.kind, m) == pytest.approx(row[m], rel=1e-12), (r.variant, m)
        assert table.value("bumpy", r.variant, r.kind, "bound") == row["bound"]


def test_measure_keeps_no_per_ray_arrays(monkeypatch):
    from simt_raycast import cells

    seen = []
    real = cells.Workspace.run

    def spy(self, spec, **k):
        seen.append(spec.keep_per_ray)
        run = real(self, spec, **k)
        assert run.traversal is None
        return run

    monkeypatch.setattr(cells.Workspace, "run", spy)
    t = measure(["bumpy"], variants=["stack-lds"], kinds=("primary",), resolution=(8, 8), workers=1)
    assert seen == [False] and t.value("bumpy", "stack-lds", "primary", "mrays_per_s") > 0


def test_each_scene_takes_its_own_resolution_and_underfill_is_told(monkeypatch, capsys):
    """A real scene defaults to 512x384 (3 waves a wave slot), a built-in one to 256x192; a run below
    2 waves a slot is named in one line on stderr and in the JSON."""
    from simt_raycast import experiment
    from simt_raycast.catalogue import load_scene
    from simt_raycast.scenes import Scene

    bumpy = load_scene("bumpy")
    # the same triangles as a file scene would load them: a real scene
    mesh = Scene(name="mesh", triangles=bumpy.triangles, source="/x/mesh.ply", camera=bumpy.camera,
                 ao_length=bumpy.ao_length)
    seen = {}
    real = experiment.plan_cells

    def small(sc, **k):  # record the resolution asked for, trace a small one
        seen[sc.name] = k["resolution"]
        return real(sc, **{**k, "resolution": (16, 16)})

    monkeypatch.setattr(experiment, "plan_cells", small)
    t = measure([bumpy, mesh], variants=["stack-lds"], kinds=("primary",))
    assert seen == {"bumpy": (256, 192), "mesh": (512, 384)}
    assert t.resolution == () and [b.resolution for b in t.blocks] == [(256, 192), (512, 384)]
    assert t.text().splitlines()[0].startswith("bumpy (4,604 triangles), fury-x model, 256x192")
    line = t.underfill_warning()
    assert line.startswith("2 of 2 dispatches underfill the fury-x model") and "4 waves for 1,024 slots" in line
    data = t.to_dict()
    assert data["warnings"] == [line] and data["scenes"][1]["resolution"] == [512, 384]
    monkeypatch.setattr(experiment, "plan_cells", real)
    assert main(["table", "--scenes", "bumpy", "--variants", "stack-lds", "--rays", "primary", "--resolution",
                 "16x16", "--no-progress"]) == 0
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("simt-raycast: warning: 1 of 1 dispatches underfill")
