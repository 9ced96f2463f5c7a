"""How numba should compile the vector-maths lane kernels on this CPU (no numba import here).

On AVX-512 CPUs LLVM's tuning prefers 256-bit vectors. With ``maths="vector"`` the lane kernels run
1.3x faster with 512-bit ones, while the ``libm`` lane kernels (scalar maths calls inside the lane
loops) run 1.2x slower (``benchmarks/rollout.py --vector-width 512``; docs/kernels.md). numba reads
the CPU features once, when its code generator starts, for the whole process; so the wide setting is
given to processes that run vector maths only: the worker processes of ``experiment --maths vector``.
A tuning choice only: it changes no result (no fast-math flag is set, so the operations and their
order are the same; tested).
"""

import os


def wide_vector_environ():
    """Environment for a process whose kernels should use 512-bit vectors: ``{}`` if not applicable.

    ``{"NUMBA_CPU_FEATURES": host features + ",-prefer-256-bit"}`` on a CPU with AVX-512, unless the
    user has set ``NUMBA_CPU_FEATURES`` or ``NUMBA_CPU_NAME`` (their choice stands).
    """
    if "NUMBA_CPU_FEATURES" in os.environ or "NUMBA_CPU_NAME" in os.environ:
        return {}
    try:
        import llvmlite.binding as llvm

        features = llvm.get_host_cpu_features().flatten()
    except Exception:  # a host llvmlite cannot describe: numba's defaults
        return {}
    if "+avx512f" not in features.split(","):
        return {}
    return {"NUMBA_CPU_FEATURES": features + ",-prefer-256-bit"}
