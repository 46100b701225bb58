"""Test-session settings.

``make test`` runs the suite in two pytest-xdist workers (``-n 2 --dist loadfile``: each test file on one worker, so
a module's fixtures are built once). On a 2-core machine two workers with torch's default of one thread per core
would run four compute threads on two cores, whose OpenMP threads spin while they wait; each worker, and every
process a test starts, therefore gets one thread. A run without xdist keeps torch's default.
"""

from __future__ import annotations

import os

if os.environ.get("PYTEST_XDIST_WORKER"):
    # before torch is imported here, and inherited by the runners the tests start as subprocesses
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ["MKL_NUM_THREADS"] = "1"

    import torch

    torch.set_num_threads(1)
