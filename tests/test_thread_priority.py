"""thread_priority.py: the loop's thread asks for a short slice, a helper thread steps back, each thread alone."""

import os
import platform
import threading

import pytest

from mavrl_deploy import thread_priority as tp

linux_only = pytest.mark.skipif(platform.system() != "Linux" or platform.machine() not in ("x86_64", "aarch64"),
                                reason="per-thread scheduling attributes are Linux's")


def _in_thread(fn):
    out = {}

    def run():
        out["result"] = fn()

    t = threading.Thread(target=run)
    t.start()
    t.join(5.0)
    return out["result"]


@linux_only
def test_the_loop_thread_gets_the_short_slice_and_gives_it_back():
    def body():
        before = tp.this_thread_slice_ns()
        note = tp.prioritize_this_thread(700_000)
        during = tp.this_thread_slice_ns()
        tp.restore_this_thread_slice(before)
        return before, note, during, tp.this_thread_slice_ns()

    main_before = tp.this_thread_slice_ns()
    before, note, during, after = _in_thread(body)
    release = tuple(int(x) for x in platform.release().split("-")[0].split(".")[:2])
    if release < (6, 12):
        pytest.skip(f"Linux {platform.release()} keeps no custom slice for SCHED_OTHER (6.12+ does): {note}")
    assert during == 700_000 and "0.7 ms" in note
    assert after == before
    assert tp.this_thread_slice_ns() == main_before          # only the calling thread changed


@linux_only
def test_a_helper_thread_steps_back_by_its_nice_alone():
    def body():
        tid = threading.get_native_id()
        old = os.getpriority(os.PRIO_PROCESS, tid)
        note = tp.background_this_thread(3)
        return old, note, os.getpriority(os.PRIO_PROCESS, tid)

    main_nice = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    old, note, new = _in_thread(body)
    assert new == min(19, old + 3) and note == f"nice {old} -> {new}"
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == main_nice


@linux_only
def test_under_a_real_time_unit_a_helper_leaves_the_real_time_policy_and_the_loop_keeps_it():
    def body():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        except PermissionError:
            return None
        loop_note = tp.prioritize_this_thread()
        helper_note = tp.background_this_thread()
        return loop_note, helper_note, os.sched_getscheduler(0)

    got = _in_thread(body)
    if got is None:
        pytest.skip("needs CAP_SYS_NICE to start a SCHED_FIFO thread")
    loop_note, helper_note, policy = got
    assert loop_note.startswith("real-time policy") and "kept" in loop_note
    assert helper_note == f"real-time policy {os.SCHED_FIFO} -> SCHED_OTHER" and policy == os.SCHED_OTHER
