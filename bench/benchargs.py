"""The command-line options that the table benchmarks share (scene, resolution, ray types, variants).

``bench_table.py``, ``bench_dask_table.py`` and ``profile_table.py`` each measure a table of
``simt-raycast``; they take what to measure with the words and defaults of the command they time,
so these options are declared once here. Run the scripts as ``python bench/NAME.py``: this folder
is then on ``sys.path``.
"""

from __future__ import annotations

import argparse

#: Every ray type a table measures: the default of the scripts that time the full table.
ALL_RAYS = "primary,ao,bounce1,bounce2,bounce3"


def table_parser(doc: str, *, scene_option: str = "--scene", resolution: str = "512x384", rays: str = ALL_RAYS
                 ) -> argparse.ArgumentParser:
    """A parser with the options of the table that a benchmark measures; the script adds its own.

    Args:
        doc: the script's docstring, whose first line describes it in ``--help``.
        scene_option: ``--scene`` (one scene) or ``--scenes`` (a comma-separated list, as ``table`` takes).
        resolution: the default ``--resolution``.
        rays: the default ``--rays``.

    Returns:
        The parser, with ``scene_option`` (default sponza), ``--resolution``, ``--rays`` and ``--variants``
        (default all).
    """
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument(scene_option, default="sponza")
    ap.add_argument("--resolution", default=resolution)
    ap.add_argument("--rays", default=rays)
    ap.add_argument("--variants", default="all")
    return ap
