"""The kernels' builds: the parallel build really is a parallel one (also from the cache)."""

import subprocess
import sys

CODE = """
import numpy as np, numba
from tetraloc import solver
g = solver.regular_tetrahedron(0.5)
r = np.zeros((64, 4)); r[:, 0] = 0.1
solver.solve(r, g, "farfield", parallel=True)  # the cheapest to compile; all share _compile
print(numba.threading_layer())
"""


def test_parallel_build_launches_threads_when_loaded_from_cache():
    # run twice: the second run loads every kernel from numba's on-disk cache, where a
    # parallel build once came back as its serial twin
    for _ in range(2):
        p = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True)
        assert p.returncode == 0, p.stderr
        assert p.stdout.strip() in ("omp", "tbb", "workqueue"), p.stdout + p.stderr
