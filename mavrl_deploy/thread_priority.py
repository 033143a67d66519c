"""CPU scheduling of the flight daemon's threads: the loop's thread gets a core the moment it wakes, its helpers wait.

The loop sleeps to each 10 ms deadline and then needs ~2 ms of CPU at once; the depth worker, the log writer
(and, in a dry run, the simulator) need more CPU in all but none of it by a deadline. Linux's EEVDF scheduler
(6.6+) lets a running task finish its slice (~1.4 ms on a 2-core machine, 3 ms on larger ones) before a waking
one of equal priority runs, so a tick that woke behind a helper started that late (2-4 ms wall-time
stalls with 1.7 ms of CPU in the slowest ticks). Two remedies, both without privileges:
- `prioritize_this_thread()`, in the loop's thread: a short custom slice (sched_setattr's sched_runtime, Linux
  6.12+), which lets it preempt a longer-slice task on wake-up. Ignored by older kernels (CFS preempts on
  wake-up anyway); a thread already real-time (the systemd unit's CPUSchedulingPolicy=fifo) is left alone.
- `background_this_thread()`, in a helper's thread: nice + BACKGROUND_NICE (nice is per thread on Linux), or,
  under a real-time unit, back to SCHED_OTHER: a FIFO helper at the loop's priority would never yield to it.
Both return what they did (for the log) and never raise: scheduling is an optimisation, not a requirement.
"""

from __future__ import annotations

import ctypes
import os
import platform
import struct
import threading

LOOP_SLICE_NS = 500_000          # shorter than the default slice, longer than a typical tick's CPU time
BACKGROUND_NICE = 5
# sched_getattr / sched_setattr syscall numbers
_SYSCALLS = {"x86_64": (315, 314), "aarch64": (275, 274)}
# struct sched_attr up to sched_period (SCHED_ATTR_SIZE_VER0): size, policy, flags, nice, priority, runtime,
# deadline, period
_ATTR = struct.Struct("IIQiIQQQ")
_SCHED_OTHER = 0


def _libc():
    try:
        return ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None


def _get_attr() -> tuple | None:
    nrs, libc = _SYSCALLS.get(platform.machine()), _libc()
    if nrs is None or libc is None:
        return None
    buf = ctypes.create_string_buffer(_ATTR.size)
    if libc.syscall(nrs[0], 0, buf, _ATTR.size, 0) != 0:
        return None
    return _ATTR.unpack(buf.raw)


def _set_attr(policy: int, nice: int, priority: int, runtime_ns: int) -> bool:
    nrs, libc = _SYSCALLS.get(platform.machine()), _libc()
    if nrs is None or libc is None:
        return False
    buf = ctypes.create_string_buffer(_ATTR.pack(_ATTR.size, policy, 0, nice, priority, runtime_ns, 0, 0), _ATTR.size)
    return libc.syscall(nrs[1], 0, buf, 0) == 0


def this_thread_slice_ns() -> int | None:
    """The calling thread's scheduler slice request (sched_runtime), or None where it cannot be read."""
    attr = _get_attr()
    return None if attr is None else int(attr[5])


def prioritize_this_thread(slice_ns: int = LOOP_SLICE_NS) -> str:
    """Ask for a short slice for the calling thread (see the module docstring); returns what was done."""
    attr = _get_attr()
    if attr is None:
        return "no sched_setattr here: default scheduling"
    _, policy, _, nice, priority, runtime, _, _ = attr
    if policy != _SCHED_OTHER:
        return f"real-time policy {policy} (priority {priority}) kept"
    if runtime == slice_ns:
        return f"slice {slice_ns / 1e6:g} ms already"
    if not _set_attr(_SCHED_OTHER, nice, 0, slice_ns):
        return f"sched_setattr refused (errno {ctypes.get_errno()}): default slice"
    return f"slice {runtime / 1e6:g} -> {slice_ns / 1e6:g} ms"


def restore_this_thread_slice(slice_ns: int) -> None:
    """Put back a slice this_thread_slice_ns() read (a no-op under a real-time policy or without the syscall)."""
    attr = _get_attr()
    if attr is not None and attr[1] == _SCHED_OTHER and attr[5] != slice_ns:
        _set_attr(_SCHED_OTHER, attr[3], 0, slice_ns)


def background_this_thread(nice_delta: int = BACKGROUND_NICE) -> str:
    """Lower the calling thread below the loop's (see the module docstring); returns what was done."""
    attr = _get_attr()
    if attr is not None and attr[1] != _SCHED_OTHER:
        if _set_attr(_SCHED_OTHER, attr[3], 0, 0):
            return f"real-time policy {attr[1]} -> SCHED_OTHER"
        return f"could not leave real-time policy {attr[1]} (errno {ctypes.get_errno()})"
    if not hasattr(os, "setpriority") or not hasattr(threading, "get_native_id"):
        return "no per-thread nice here"
    tid = threading.get_native_id()
    try:
        old = os.getpriority(os.PRIO_PROCESS, tid)
        os.setpriority(os.PRIO_PROCESS, tid, min(19, old + nice_delta))
    except OSError as exc:
        return f"setpriority refused: {exc}"
    return f"nice {old} -> {min(19, old + nice_delta)}"
