"""The study commands (table, picture, sweep) as a new user meets them: errors before the work, one line."""

from pathlib import Path

import pytest

from simt_raycast import plots, table
from simt_raycast.cli import main


@pytest.fixture
def no_work(monkeypatch):
    """Make the long work of table and picture fail loudly, so a test proves an error came before it."""
    def boom(*a, **k):
        raise AssertionError("the work started before the argument was refused")

    monkeypatch.setattr(table, "measure", boom)
    monkeypatch.setattr(plots, "save_pixel_picture", boom)


def _err(capsys):
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


@pytest.mark.parametrize("command", [["table", "--no-progress"], ["picture"]])
def test_output_into_a_directory_or_under_a_file_is_refused_before_the_work(command, tmp_path, capsys, no_work):
    (tmp_path / "afile").write_text("x")
    for out, why in ((tmp_path, "is a directory"), (tmp_path / "afile" / "x.png", "is a file, not a folder")):
        assert main(command + ["--out", str(out)]) == 2
        assert why in _err(capsys)


def test_picture_wants_a_png_name_and_known_variants_before_the_work(tmp_path, capsys, no_work):
    assert main(["picture", "--out", str(tmp_path / "b1.jpg")]) == 2
    assert "ending in .png" in _err(capsys)
    assert main(["picture", "--variant", "stack-lds,nope", "--out", str(tmp_path / "b1.png")]) == 2
    assert "unknown traversal variant 'nope'" in _err(capsys)


def test_table_and_picture_arguments_read_as_typed_and_reach_the_variants(monkeypatch, tmp_path, capsys):
    from simt_raycast.cli import build_parser

    sub = build_parser()._subparsers._group_actions[0].choices
    for name in ("table", "picture"):
        helptext = " ".join(sub[name].format_help().split())
        assert "(256, 192)" not in helptext, name
        assert ("(default: 512x384 for a catalogued or file scene" if name == "table" else "(default: 256x192)") \
            in helptext, name
        assert "--treelet-nodes" in helptext and "--stack-entry-bytes" in helptext, name
    seen = {}

    def fake_plan_table(scenes, **kw):
        seen.update(kw, scenes=scenes)
        raise ValueError("planned")  # what the command asked for is all this test needs

    monkeypatch.setattr(table, "plan_table", fake_plan_table)
    assert main(["table", "--scenes", "bumpy,bumpy", "--rays", "primary,ao,primary", "--no-progress",
                 "--variants", "stack-lds,singular_localStack,implicit", "--treelet-nodes", "64",
                 "--stack-entry-bytes", "2"]) == 2
    assert "planned" in _err(capsys)
    assert seen["scenes"] == ["bumpy"] and seen["kinds"] == ["primary", "ao"]
    assert seen["variants"] == ["stack-lds", "implicit"]  # an alias and its name are one row, traced once
    assert seen["treelet_nodes"] == 64 and seen["stack_entry_bytes"] == 2
    for bad in (["--seed", "-1"], ["--ao-samples", "0"], ["--treelet-nodes", "0"], ["--leaf-size", "0"]):
        with pytest.raises(SystemExit) as exc:
            main(["table", "--no-progress"] + bad)
        assert exc.value.code == 2 and "must be at least" in _err(capsys)


def test_a_reader_that_leaves_early_is_not_an_error(monkeypatch, capsys):
    # `simt-raycast sweep FILE --dry-run | head` used to end in "simt-raycast: error: [Errno 32] Broken pipe"
    class Closed:
        def write(self, text):
            raise BrokenPipeError(32, "Broken pipe")

        def flush(self):
            pass

    monkeypatch.setattr("sys.stdout", Closed())
    assert main(["scenes"]) == 141
    assert "error" not in capsys.readouterr().err


def test_a_wrong_calibration_file_is_named(tmp_path, capsys):
    bad = tmp_path / "l1.toml"
    bad.write_text('scenes = ["bumpy"]\n')
    assert main(["run", "--resolution", "8x8", "--calibration", str(bad), "--no-progress"]) == 2
    err = _err(capsys)
    assert f"calibration file {bad}: unknown keys scenes" in err and "overhead_ops" in err


def test_run_traces_a_variant_named_twice_once(capsys):
    assert main(["run", "--resolution", "8x8", "--variants", "stack-lds,singular_localStack",
                 "--rays", "primary,primary", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "1 variant" in out and out.count("primary  ") == 1


def test_run_header_does_not_call_bounce_rays_primary(capsys):
    assert main(["run", "--resolution", "8x8", "--variants", "stack-lds", "--rays", "bounce1", "--no-progress"]) == 0
    head = capsys.readouterr().out.splitlines()[0]
    assert "8x8 pixels in tile8 order, 1 variant" in head and "primary" not in head


def test_every_command_help_says_what_it_does():
    from simt_raycast.cli import build_parser

    sub = build_parser()._subparsers._group_actions[0]
    for action in sub._choices_actions:
        text = sub.choices[action.dest].format_help()
        assert " ".join(action.help.split()[:4]).lower() in " ".join(text.split()).lower(), action.dest


def test_scenes_says_why_a_folder_set_by_the_user_gives_nothing(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("SIMT_RAYCAST_SCENES", str(tmp_path / "missing"))
    assert main(["scenes"]) == 0
    out, err = capsys.readouterr()
    assert out.split() == ["bumpy", "interior"]
    assert f"$SIMT_RAYCAST_SCENES={tmp_path / 'missing'} is not a folder" in err


def test_run_json_says_at_what_resolution_it_ran(tmp_path):
    import json

    js = tmp_path / "r.json"
    assert main(["run", "--resolution", "8x4", "--variants", "stack-lds", "--rays", "primary", "--no-progress",
                 "--json", str(js)]) == 0
    d = json.loads(js.read_text())
    assert d["resolution"] == [8, 4] and d["runs"][0]["rays_kind"] == "primary"


def test_picture_without_matplotlib_says_how_to_get_it(monkeypatch, tmp_path, capsys, no_work):
    import sys

    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib now raises ImportError
    assert main(["picture", "--out", str(tmp_path / "b1.png")]) == 2
    assert "picture needs matplotlib" in _err(capsys)


def test_a_trace_file_holds_the_ray_and_hit_members_the_docs_name(tmp_path, capsys):
    import re

    import numpy as np

    from simt_raycast.tracefile import RAY_EXTRAS

    out = tmp_path / "t.npz"
    assert main(["trace-dump", "--variant", "singular_implicit", "--rays", "ao", "--resolution", "8x8",
                 "--out", str(out), "--no-progress"]) == 0
    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    named = set(re.findall(r"`(x_(?:ray|hit)_\w+)`", readme))
    assert named == {f"x_{n}" for n in RAY_EXTRAS}
    with np.load(out) as z:
        assert named <= set(z.files)
        assert len(z["x_hit_tri"]) == len(z["x_ray_origins"]) > 0
