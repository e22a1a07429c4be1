"""The project's one TOML writer: flat and nested tables of strings, numbers, booleans and lists, with comments.

Python reads TOML (``tomllib``) but does not write it, and the files the
project writes (a calibration, a hardware description, the kernel resource
table) need only a small part of the format: :func:`dumps` writes that part,
so that ``tomllib.loads(dumps(d)) == d``, and :func:`write` puts it in a file
atomically.

Layout: a table's plain keys first, in the mapping's order, then each nested
mapping as a ``[dotted.name]`` table after a blank line. A table that holds
only tables gets no header line of its own (TOML defines it implicitly, as in
``[variants.stack-lds]``). A mapping wrapped in :class:`Inline` is written as
an inline table on its key's line (``issue = { valu = 12, salu = 3 }``), for
small tables of many that a header each would bury. Comments are given per
key path: ``comments["a.b"]`` is written above key (or table) ``b`` of table
``a``, ``comments[""]`` at the top of the file; a text of several lines becomes
several comment lines.
"""

from __future__ import annotations

import numbers
import re
from collections.abc import Mapping
from pathlib import Path

from .atomicio import atomic_write

_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")
# TOML basic strings escape these by name; any other control character as \uXXXX
_ESCAPES = {"\\": "\\\\", '"': '\\"', "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r"}


class Inline(dict):
    """A mapping :func:`dumps` writes as an inline table (of plain values); it reads back as a dict."""


def dumps(data: Mapping, comments: Mapping[str, str] | None = None) -> str:
    """TOML text of ``data`` (see the module docstring for the layout).

    Args:
        data: str keys; values str, int, float, bool, lists of those (nested lists too), or
            mappings of the same (tables).
        comments: key path (dotted; ``""`` = the top of the file) -> comment text.

    Returns:
        The text, ending in a newline.

    Raises:
        ValueError: a value TOML cannot hold here (None, an object, a list of tables), a key
            that is not a string, or a comment for a key path that ``data`` does not have.
    """
    comments = dict(comments or {})
    lines = _comment(comments.pop("", None))
    _table(data, (), lines, comments)
    if comments:
        raise ValueError(f"TOML comments for keys that are not in the data: {', '.join(sorted(comments))}")
    if lines and lines[0] == "":
        del lines[0]  # a file that opens with a table: no blank line before it
    return "\n".join(lines) + "\n"


def write(path, data: Mapping, comments: Mapping[str, str] | None = None) -> Path:
    """Write :func:`dumps` of ``data`` to ``path`` atomically (readers see the old file or the whole new one)."""
    text = dumps(data, comments)
    with atomic_write(path, "w") as f:
        f.write(text)
    return Path(path)


def _table(data: Mapping, path: tuple, lines: list, comments: dict) -> None:
    plain = [(k, v) for k, v in data.items() if not isinstance(v, Mapping) or isinstance(v, Inline)]
    tables = [(k, v) for k, v in data.items() if isinstance(v, Mapping) and not isinstance(v, Inline)]
    name = ".".join(path)
    if path and (plain or not tables or name in comments):
        lines.append("")
        lines.extend(_comment(comments.pop(name, None)))
        lines.append(f"[{'.'.join(_key(k) for k in path)}]")
    for k, v in plain:
        key_path = ".".join(path + (_check_key(k, path),))
        lines.extend(_comment(comments.pop(key_path, None)))
        lines.append(f"{_key(k)} = {_value(v, key_path)}")
    for k, v in tables:
        _table(v, path + (_check_key(k, path),), lines, comments)


def _check_key(k, path: tuple) -> str:
    if not isinstance(k, str):
        where = ".".join(path) or "the top level"
        raise ValueError(f"TOML keys are strings: {k!r} in {where} is a {type(k).__name__}")
    return k


def _key(k: str) -> str:
    return k if _BARE_KEY.fullmatch(k) else _string(k)


def _string(s: str) -> str:
    return '"' + "".join(_ESCAPES.get(c, f"\\u{ord(c):04x}" if ord(c) < 0x20 or ord(c) == 0x7F else c)
                         for c in s) + '"'


def _value(v, key_path: str) -> str:
    # bool before the numbers: True is an int to Python, a boolean to TOML
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, numbers.Integral):
        return str(int(v))
    if isinstance(v, numbers.Real):
        # repr is the shortest text that reads back to the same double, and spells the
        # non-finite ones inf, -inf and nan as TOML does
        return repr(float(v))
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, Inline):
        if any(isinstance(x, Mapping) for x in v.values()):
            raise ValueError(f"cannot write key {key_path!r} to TOML: an inline table holds plain values only")
        items = ", ".join(f"{_key(_check_key(k, (key_path,)))} = {_value(x, key_path + '.' + k)}"
                          for k, x in v.items())
        return "{ " + items + " }" if items else "{}"
    if isinstance(v, (list, tuple)):
        if any(isinstance(x, Mapping) for x in v):
            raise ValueError(f"cannot write key {key_path!r} to TOML: a list of tables is not supported")
        return "[" + ", ".join(_value(x, key_path) for x in v) + "]"
    raise ValueError(f"cannot write key {key_path!r} to TOML: {v!r} is a {type(v).__name__}")


def _comment(text: str | None) -> list:
    if text is None:
        return []
    return [f"# {line}".rstrip() for line in str(text).splitlines()]
