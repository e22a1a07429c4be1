"""The code version a result was computed with: a hash of the simulator's code, blind to comments and docs.

A result (a sweep cell, a shipped notebook's outputs) is tied to the code that
computed it by :func:`code_version`: the package version and a SHA-256 over
the modules it ran, each hashed by its syntax tree with docstrings left out
(:func:`file_digest`), so an edited comment or docstring keeps the version and
any change of code changes it; the data files the code reads (the kernel
resource table, the shipped calibration, the OpenCL renderings) count by their
content. :func:`stamp` names the project modules a process has loaded, so a
notebook can record exactly what its outputs depend on and a test can check
that the shipped outputs are those of the code beside them.
"""

from __future__ import annotations

import ast
import hashlib
import re
import sys
from pathlib import Path

#: The three import packages of the project.
PACKAGES = ("simt_raycast", "kernels", "cachemodel")
#: Data files the code reads, by package-relative glob; they count whatever modules ran.
DATA = ("kernels/resources.toml", "kernels/opencl/*.cl", "kernels/opencl/*.h", "cachemodel/calibration.toml")
ROOT = Path(__file__).resolve().parent.parent

_DIGESTS: dict = {}


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
                    and isinstance(body[0].value.value, str):
                node.body = body[1:] or [ast.Pass()]
    return tree


def file_digest(path) -> str:
    """SHA-256 of one file as the code sees it: a module's syntax tree without docstrings, a data file's bytes."""
    p = Path(path)
    st = p.stat()
    key = (str(p), st.st_mtime_ns, st.st_size)
    if key not in _DIGESTS:
        data = p.read_bytes()
        if p.suffix == ".py":
            data = ast.dump(_strip_docstrings(ast.parse(data, filename=str(p)))).encode()
        _DIGESTS[key] = hashlib.sha256(data).hexdigest()
    return _DIGESTS[key]


def data_files() -> list:
    """The data files of :data:`DATA`, sorted, relative to the repository root."""
    out = set()
    for pattern in DATA:
        out.update(p.relative_to(ROOT).as_posix() for p in ROOT.glob(pattern) if p.is_file())
    return sorted(out)


def package_modules() -> list:
    """Every module of the three packages, relative paths, sorted."""
    return sorted(p.relative_to(ROOT).as_posix() for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")
                  if "__pycache__" not in p.parts)


def code_version(files=None) -> str:
    """``<package version>+<12 hex digits>`` over ``files`` (relative paths; default every module) and the data."""
    from . import __version__

    files = package_modules() if files is None else sorted(set(files))
    h = hashlib.sha256()
    for rel in list(files) + data_files():
        h.update(rel.encode() + b"\0" + file_digest(ROOT / rel).encode() + b"\n")
    return f"{__version__}+{h.hexdigest()[:12]}"


def loaded_modules() -> list:
    """The project's modules this process has imported, as relative paths."""
    out = []
    for name, mod in list(sys.modules.items()):
        if name.split(".")[0] not in PACKAGES:
            continue
        f = getattr(mod, "__file__", None)
        if not f:
            continue
        p = Path(f).resolve()
        if p.suffix == ".py" and ROOT in p.parents:
            out.append(p.relative_to(ROOT).as_posix())
    return sorted(set(out))


#: ``code version 0.1.0+0123456789ab: simt_raycast/{accel,cli}.py kernels/{emitter}.py ...``
STAMP = re.compile(r"^code version (\S+) of (\d+) modules: (.+)$", re.M)


def stamp() -> str:
    """One line naming the code version of the modules loaded now, and those modules (see :data:`STAMP`)."""
    mods = loaded_modules()
    groups: dict = {}
    for rel in mods:
        folder, name = rel.rsplit("/", 1)
        groups.setdefault(folder, []).append(name[:-3])
    listed = " ".join(f"{folder}/{{{','.join(names)}}}.py" for folder, names in sorted(groups.items()))
    return f"code version {code_version(mods)} of {len(mods)} modules: {listed}"


def parse_stamp(line: str) -> tuple[str, list]:
    """The version and the module paths of a :func:`stamp` line.

    Raises:
        ValueError: the text holds no stamp.
    """
    m = STAMP.search(line)
    if m is None:
        raise ValueError("no code version stamp in the text")
    files = []
    for group in m.group(3).split():
        g = re.fullmatch(r"(.+)/\{(.*)\}\.py", group)
        if g is None:
            raise ValueError(f"malformed module group {group!r} in the stamp")
        files += [f"{g.group(1)}/{n}.py" for n in g.group(2).split(",") if n]
    if len(files) != int(m.group(2)):
        raise ValueError(f"the stamp names {len(files)} modules but counts {m.group(2)}")
    return m.group(1), files
