"""Process set-up that keeps a Python loop on time (docs/install.md and the realtime reference).

- ``prepare_torch``: torch is imported and its thread counts set before anything else touches it, at
  start-up, never later: importing torch takes ~1-2 s with the GIL held most of the time, which stalled a
  30 Hz loop in another thread by ~240 ms when measured here. Its deprecation warnings (TorchScript) are
  filtered so that no warning filter (``-W error``) can turn one into a failure.
- ``freeze_gc``: after warm-up, move everything allocated so far out of the collector's view
  (``gc.freeze``), so a full collection never walks the start-up objects inside a cycle.
- ``realtime_thread``: SCHED_FIFO (and mlockall) for the calling thread only; a warning where the
  process lacks the privilege (LimitRTPRIO / CAP_SYS_NICE), never a crash.
- ``SWITCH_INTERVAL_S``: how long another thread may hold the GIL before the control thread gets it.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import os
import sys
import warnings

log = logging.getLogger("dnctl.hygiene")

SWITCH_INTERVAL_S = 0.001
MCL_CURRENT, MCL_FUTURE = 1, 2


def quiet_torch_warnings() -> None:
    """TorchScript and other torch deprecation notices must never reach or break the daemon."""
    warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"torch(\..*)?")
    warnings.filterwarnings("ignore", category=FutureWarning, module=r"torch(\..*)?")
    warnings.filterwarnings("ignore", message=r".*TorchScript.*")


def prepare_torch(threads: int) -> None:
    """Import torch with ``threads`` intra-op threads and one inter-op thread, before any torch work."""
    quiet_torch_warnings()
    import torch

    torch.set_num_threads(int(threads))
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set (torch was used before us in this process)
        log.debug("torch inter-op threads already fixed")


def configure_interpreter() -> None:
    sys.setswitchinterval(SWITCH_INTERVAL_S)


def freeze_gc() -> None:
    """Collect once, then freeze every surviving object (call after warm-up)."""
    gc.collect()
    gc.freeze()


def realtime_thread(priority: int) -> bool:
    """SCHED_FIFO at ``priority`` for the calling thread, and lock memory. False (with a warning) where not
    permitted. ``priority`` 0 does nothing."""
    if priority <= 0:
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError) as error:
        log.warning("SCHED_FIFO %d not permitted (%s): the control thread runs at normal priority; "
                    "allow it with LimitRTPRIO= in the unit (docs/install.md)", priority, error)
        return False
    libc_name = ctypes.util.find_library("c")
    if libc_name:
        libc = ctypes.CDLL(libc_name, use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            log.warning("mlockall failed (%s): memory may be paged out; set LimitMEMLOCK=infinity",
                        os.strerror(ctypes.get_errno()))
    log.info("control thread runs SCHED_FIFO priority %d", priority)
    return True
