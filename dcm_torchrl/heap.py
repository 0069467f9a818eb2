"""glibc's ``malloc`` set up for a training loop: memory a step frees is kept for the next one.

Why: an eager training step allocates its temporaries and frees them, several MB a step at
``B = 16384``. PyTorch's CPU tensors come from ``malloc``, and glibc, by default, gives the free
top of its heap back to the OS once it exceeds ``M_TRIM_THRESHOLD``, and serves blocks above
``M_MMAP_THRESHOLD`` with fresh ``mmap``\\ s (both thresholds adjust themselves as a program
runs). Either way the next step's tensors fault their pages back in: measured here, 113 to
1071 minor page faults a step at ``B = 16384, n = 8``, 0.2-1.8 s of system time in 1000 steps,
differing from one process to the next (docs/performance.md, eighth round). The careful
reference and the native step preallocate, and fault nothing.

Setting both thresholds (which also stops glibc adjusting them) keeps the freed memory in the
heap: no fault a step. The cost is that up to :data:`TRIM_THRESHOLD` of free memory stays
with the process, which a training process reuses every step anyway.

:func:`keep_freed_memory` does it once per process, from the constructor of a
:class:`~dcm_torchrl.trainer.Trainer` on a CPU (a GPU's tensors do not come from ``malloc``).
It leaves ``malloc`` alone where it is not glibc's, where the user has chosen (any of glibc's
``MALLOC_TRIM_THRESHOLD_``, ``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TOP_PAD_`` set, or a
``glibc.malloc.`` tunable in ``GLIBC_TUNABLES``), and with ``DCM_TORCHRL_KEEP_HEAP=0`` (the
package's own off switch, which keeps glibc's defaults). Setting the trim threshold alone is
the worst case, by the way: it freezes the mmap threshold at 128 KiB, and every large tensor
is a fresh ``mmap`` (measured here, 8000+ faults a step).
"""

from __future__ import annotations

import ctypes
import functools
import os
import platform
import sys

#: ``mallopt`` parameters (glibc's ``malloc.h``).
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
#: Free memory at the top of the heap that glibc keeps instead of returning it to the OS.
TRIM_THRESHOLD = 256 * 2**20
#: Blocks from this size on get an ``mmap`` of their own (glibc's largest allowed value on a
#: 64-bit system: every tensor of a 16384-environment step comes from the heap).
MMAP_THRESHOLD = 32 * 2**20
#: The variables by which a user sets glibc's thresholds; any of them set: left alone.
USER_SETTINGS = ("MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TOP_PAD_")
#: ``DCM_TORCHRL_KEEP_HEAP=0``: leave glibc's defaults.
SWITCH = "DCM_TORCHRL_KEEP_HEAP"


@functools.cache
def keep_freed_memory() -> bool:
    """Sets glibc's trim and mmap thresholds, once per process; whether they are set (False
    where ``malloc`` is not glibc's, where ``mallopt`` refused, or where the user set them)."""
    if not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc":
        return False
    if os.environ.get(SWITCH, "1") == "0" or any(name in os.environ for name in USER_SETTINGS):
        return False
    if "glibc.malloc." in os.environ.get("GLIBC_TUNABLES", ""):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    # mmap first: setting the trim threshold alone would freeze the mmap threshold at its
    # start value (128 KiB), and every large tensor would be a fresh mmap (measured: 8000+
    # faults a step). Either setting stops glibc adjusting both, so one refused is refused.
    if not mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD):
        return False
    return bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
