"""Execute the study notebooks in place, so they are shipped with their outputs.

    python notebooks/run_all.py                 # every notebook
    python notebooks/run_all.py treelets hardware

Set SIMT_RAYCAST_NOTEBOOK_SCENE and SIMT_RAYCAST_NOTEBOOK_RES (e.g. ``bumpy`` and ``48x32``) to run them
on another scene or resolution; by default they use Sponza at 512x384 when the shared scenes are found (the variants notebook runs the
cooperative variants on a quarter of that frame, see its text).
"""

import sys
import time
from pathlib import Path

import nbclient
import nbformat

HERE = Path(__file__).resolve().parent


def main(names) -> int:
    paths = [HERE / f"{n}.ipynb" for n in names] if names else sorted(HERE.glob("*.ipynb"))
    for p in paths:
        t0 = time.perf_counter()
        nb = nbformat.read(p, as_version=4)
        nbclient.NotebookClient(nb, timeout=1800, kernel_name="python3",
                                resources={"metadata": {"path": str(HERE)}}).execute()
        nbformat.write(nb, p)
        print(f"{p.name}: {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
