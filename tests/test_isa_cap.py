"""The float32 parity tests again, on a capped instruction set and one thread (issue 15).

A parity test tuned on one CPU can fail on another whose kernels round differently (AVX-512 vs AVX2 vs plain
SSE, other summation orders). CI runs on whatever CPU it gets, so this test re-runs every test marked
``numerics`` in a fresh interpreter with the ISA capped: PyTorch's ``ATEN_CPU_CAPABILITY=avx2``, oneDNN's
``ONEDNN_MAX_CPU_ISA=AVX2``, OpenBLAS's ``OPENBLAS_CORETYPE=Haswell`` and one thread. On an AVX2-only machine the cap
changes only the thread count; the tolerances must hold either way.
"""
from __future__ import annotations

import os
import subprocess
import sys

from tests.conftest import REPO

CAP = {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2", "OPENBLAS_CORETYPE": "Haswell",
       "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "DEX_TEST_THREADS": "1"}


def test_numerics_tests_pass_with_the_isa_capped_to_avx2_and_one_thread():
    env = dict(os.environ, **CAP)
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-m", "numerics", "-p", "no:cacheprovider",
                        "-x", "--no-header"], cwd=REPO, env=env, capture_output=True, text=True, timeout=1500)
    tail = "\n".join((r.stdout + r.stderr).strip().splitlines()[-25:])
    assert r.returncode == 0, f"numerics tests fail under {CAP}:\n{tail}"
    assert " passed" in tail, tail  # they ran (pytest's exit code 5 would mean none were collected)
