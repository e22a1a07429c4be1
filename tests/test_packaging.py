"""What ``pip install .`` (not editable) ships: every package and every data file the code reads.

An editable install (what CI and the test command use) finds any subpackage on disk, so a package left out
of ``pyproject.toml`` only fails for a user who runs the README's main command.
"""

from __future__ import annotations

import fnmatch
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TOP = ("simt_raycast", "kernels", "cachemodel")


def _setuptools() -> dict:
    with open(ROOT / "pyproject.toml", "rb") as f:
        return tomllib.load(f)["tool"]["setuptools"]


def test_every_package_on_disk_is_listed():
    on_disk = {".".join(p.parent.relative_to(ROOT).parts) for top in TOP for p in (ROOT / top).rglob("__init__.py")}
    listed = set(_setuptools()["packages"])
    assert on_disk - listed == set(), f"packages missing from pyproject.toml's [tool.setuptools] packages: {sorted(on_disk - listed)}"
    assert listed - on_disk == set(), f"pyproject.toml lists packages that do not exist: {sorted(listed - on_disk)}"


def test_every_data_file_is_package_data():
    data = _setuptools().get("package-data", {})
    missing = []
    for top in TOP:
        for path in (ROOT / top).rglob("*"):
            if not path.is_file() or path.suffix in (".py", ".pyc") or "__pycache__" in path.parts:
                continue
            pkg_dir = path.parent
            while not (pkg_dir / "__init__.py").exists():
                pkg_dir = pkg_dir.parent
            pkg = ".".join(pkg_dir.relative_to(ROOT).parts)
            rel = path.relative_to(pkg_dir).as_posix()
            if not any(fnmatch.fnmatch(rel, pattern) for pattern in data.get(pkg, ())):
                missing.append(f"{pkg}: {rel}")
    assert not missing, f"files the packages hold but a wheel would not ship: {missing}"
