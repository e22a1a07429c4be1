"""The one TOML writer: its layout, its round trip through tomllib, and what it refuses."""

import math
import tomllib

import pytest

from cachemodel.tomlio import dumps, write


def test_layout_plain_keys_then_tables_with_comments_where_asked():
    text = dumps({"name": "x", "n": 3, "lds": {"banks": 32}, "variants": {"a-b": {"k": 1.5}}},
                 comments={"": "top line\nsecond", "n": "why n", "lds": "the LDS", "variants.a-b.k": "k's unit"})
    assert text == ('# top line\n# second\nname = "x"\n# why n\nn = 3\n\n# the LDS\n[lds]\nbanks = 32\n\n'
                    "[variants.a-b]\n# k's unit\nk = 1.5\n")


def test_a_file_of_tables_opens_with_its_first_table():
    assert dumps({"t": {"a": True}}) == "[t]\na = true\n"
    # after a header comment the first table is set apart by a blank line
    assert dumps({"t": {"a": False}}, {"": "c"}) == "# c\n\n[t]\na = false\n"


def test_every_value_reads_back_exactly():
    data = {
        "int": -7, "big": 2**62, "float": 0.1 + 0.2, "tiny": 5e-324, "huge": 1e300, "neg_zero": -0.0,
        "inf": math.inf, "minus_inf": -math.inf, "flag": True,
        "text": 'quote " backslash \\ newline \n tab \t bell \x07 del \x7f unicode é',
        "list": [1, 2.5, "s", [True, []]], "empty": [],
        "not bare": {"a.b": 1, "": 2, "deeper": {"x": "y"}}, "empty_table": {},
    }
    back = tomllib.loads(dumps(data))
    assert back == data
    assert math.copysign(1, back["neg_zero"]) == -1
    assert math.isnan(tomllib.loads(dumps({"nan": math.nan}))["nan"])


def test_numpy_scalars_are_written_as_numbers():
    np = pytest.importorskip("numpy")
    assert dumps({"a": np.int64(3), "b": np.float64(0.5)}) == "a = 3\nb = 0.5\n"


@pytest.mark.parametrize("data, message", [
    ({"a": None}, "key 'a'.*NoneType"),
    ({"t": {"a": object()}}, "key 't.a'"),
    ({"a": [{"b": 1}]}, "list of tables"),
    ({1: 2}, "keys are strings"),
])
def test_values_toml_cannot_hold_are_refused_naming_the_key(data, message):
    with pytest.raises(ValueError, match=message):
        dumps(data)


def test_a_comment_for_a_key_that_is_not_there_is_refused():
    with pytest.raises(ValueError, match="not in the data: b, t.c"):
        dumps({"a": 1, "t": {"d": 2}}, {"b": "x", "t.c": "y", "a": "fine"})


def test_write_replaces_the_file_whole(tmp_path):
    path = tmp_path / "f.toml"
    path.write_text("old = 1\n")
    assert write(path, {"new": 2}, {"": "hello"}) == path
    assert path.read_text() == "# hello\nnew = 2\n"
    assert [p.name for p in tmp_path.iterdir()] == ["f.toml"]  # no temporary left beside it


def test_inline_tables_read_back_as_tables():
    import tomllib

    from cachemodel.tomlio import Inline

    data = {"regions": {"FETCH_TRI": {"issue": Inline({"valu": 12.5, "salu": 3}), "waits": ["vmcnt(0)"],
                                      "empty": Inline({})}}}
    text = dumps(data)
    assert 'issue = { valu = 12.5, salu = 3 }' in text and "empty = {}" in text
    assert tomllib.loads(text) == data
    with pytest.raises(ValueError, match="inline table holds plain values only"):
        dumps({"a": Inline({"b": {"c": 1}})})
