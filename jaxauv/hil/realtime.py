"""Real-time scheduling for the 10 Hz loops (host and emulated Due), where the operating system allows it.

A loop at normal priority on a busy machine waits behind every other runnable
thread; under load that wait reached 180-280 ms, past the Due's 300 ms link
timeout.  ``SCHED_FIFO`` puts the loop's threads ahead of all normal work.  It
is asked for, never assumed: without root or ``CAP_SYS_NICE`` (or an
``RLIMIT_RTPRIO``) the loop runs at normal priority and says so.  The loops
sleep most of each period and spin at most a few milliseconds before a
deadline, so they cannot starve the machine (and the kernel's real-time
throttling caps them at 95 % of a core in any case).
"""

from __future__ import annotations

import os

PRIORITY = 20  # of 1-99: above normal threads, below the kernel's own real-time work


def request(priority: int = PRIORITY) -> str:
    """Put every thread of this process under ``SCHED_FIFO`` at ``priority``; returns what happened.

    Call it after the JIT warm-up, when XLA's worker threads exist: each thread
    is set by its id from ``/proc/self/task`` (Linux sets the policy per
    thread), and threads started later inherit the caller's policy.
    """
    if not hasattr(os, "sched_setscheduler"):
        return "normal priority: this platform has no SCHED_FIFO"
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    done = 0
    for tid in tids:
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
            done += 1
        except ProcessLookupError:  # a thread that ended meanwhile
            continue
        except PermissionError:
            return ("normal priority: SCHED_FIFO was refused (it needs root, CAP_SYS_NICE or an RLIMIT_RTPRIO "
                    f"of at least {priority})")
    return f"SCHED_FIFO {priority} on {done} threads"
