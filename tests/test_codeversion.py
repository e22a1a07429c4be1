"""The code version: blind to comments and docstrings, moved by any change of code or data, and its stamp."""

import pytest

from simt_raycast import codeversion


def test_docstrings_and_comments_do_not_move_the_version_code_does(tmp_path):
    a = tmp_path / "a.py"
    a.write_text('"""Doc."""\n\ndef f(x):\n    """What f is."""\n    return x + 1  # why\n')
    b = tmp_path / "b.py"
    b.write_text('"""Another doc."""\n# a comment\n\ndef f(x):\n    return x + 1\n')
    c = tmp_path / "c.py"
    c.write_text('def f(x):\n    return x + 2\n')
    assert codeversion.file_digest(a) == codeversion.file_digest(b)
    assert codeversion.file_digest(a) != codeversion.file_digest(c)


def test_the_version_covers_modules_and_data():
    mods = codeversion.package_modules()
    assert "simt_raycast/experiment.py" in mods and "cachemodel/eventsim.py" in mods
    assert "kernels/resources.toml" in codeversion.data_files()
    v = codeversion.code_version()
    assert v.startswith(__import__("simt_raycast").__version__ + "+") and len(v.split("+")[1]) == 12
    assert codeversion.code_version(mods[:3]) != codeversion.code_version(mods[:4])


def test_a_stamp_names_what_was_loaded_and_parses_back():
    import simt_raycast.experiment  # noqa: F401

    line = codeversion.stamp()
    version, files = codeversion.parse_stamp("output before\n" + line + "\nafter")
    assert "simt_raycast/experiment.py" in files and version == codeversion.code_version(files)
    with pytest.raises(ValueError, match="no code version stamp"):
        codeversion.parse_stamp("nothing here")
    with pytest.raises(ValueError, match="counts"):
        codeversion.parse_stamp(line.replace(" of ", " of 9", 1))
