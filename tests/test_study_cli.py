"""The study commands (table, picture, sweep) as a new user meets them: errors before the work, one line."""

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
