"""Monte-Carlo Swarm Policy Search (MCSPS) for ROS 2.

Core (no ROS import): :mod:`.plants`, :mod:`.policies`, :mod:`.rollout`,
:mod:`.problems`, :mod:`.swarm`, :mod:`.search`. ROS nodes live in
:mod:`.nodes` and are thin adapters over the core.
"""

import os
import sys

__version__ = "0.1.0"


def _prefer_512_bit_vectors():
    """On an AVX-512 CPU, let LLVM vectorise with 512-bit registers (``NUMBA_CPU_FEATURES``).

    LLVM's tuning for these CPUs prefers 256-bit vectors; the lane kernels run 1.1-1.3x faster with
    512 (``docs/kernels.md``, Speed). A tuning choice only: it changes no result (no fast-math flag is
    set, so the operations and their order are the same). Runs before any kernel of this package is
    defined, as numba's code generator reads the setting when it starts (so it has no effect in a
    process that defined numba functions of its own first); worker processes and nodes inherit it. Left
    alone if ``NUMBA_CPU_FEATURES`` or ``NUMBA_CPU_NAME`` is set.
    """
    if "NUMBA_CPU_FEATURES" in os.environ or "NUMBA_CPU_NAME" in os.environ:
        return
    try:
        import llvmlite.binding as llvm

        features = llvm.get_host_cpu_features().flatten()
    except Exception:  # no llvmlite, or a host it cannot describe: keep numba's defaults
        return
    if "+avx512f" in features.split(","):
        os.environ["NUMBA_CPU_FEATURES"] = features + ",-prefer-256-bit"
        config = sys.modules.get("numba.core.config")
        if config is not None:  # numba imported first: its settings are already read
            config.CPU_FEATURES = os.environ["NUMBA_CPU_FEATURES"]


_prefer_512_bit_vectors()
