"""Jupytext percent-script notebooks, thin views over ``analysis``; :func:`execute` runs one headless.

    python -m analysis.notebooks stability multirun/run/<time> [--out stability.ipynb]
    python -m analysis.notebooks training outputs/run/<time>
"""

from __future__ import annotations

import os
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
NOTEBOOKS = ("stability", "training")


def execute(name: str, run_dir: str | Path, out: str | Path | None = None, timeout: float = 300):
    """Execute notebook ``name`` on ``run_dir`` in a fresh kernel (jupytext + nbclient + ipykernel); write the
    executed notebook to ``out`` when given; return it (an nbformat NotebookNode). Raises
    nbclient.exceptions.CellExecutionError on a failing cell."""
    import jupytext
    import nbclient
    import nbformat

    notebook = jupytext.read(HERE / f"{name}.py")
    previous = os.environ.get("FORMATION_RUN_DIR")
    os.environ["FORMATION_RUN_DIR"] = str(Path(run_dir).resolve())  # the kernel inherits the environment
    try:
        client = nbclient.NotebookClient(notebook, timeout=timeout, kernel_name="python3",
                                         resources={"metadata": {"path": str(ROOT)}})
        client.execute()
    finally:
        if previous is None:
            os.environ.pop("FORMATION_RUN_DIR", None)
        else:
            os.environ["FORMATION_RUN_DIR"] = previous
    if out is not None:
        nbformat.write(notebook, str(out))
    return notebook
