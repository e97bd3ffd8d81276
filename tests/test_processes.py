"""ballbeam_env.processes: a child process that dies with its parent, by its pid or by a lifeline."""

from __future__ import annotations

import multiprocessing
import subprocess
import sys
import time

from ballbeam_env.processes import EXIT_PARENT_GONE, die_with_parent


def test_a_parent_already_gone_ends_the_process():
    """``parent_pid`` that is not the parent's any more (it died before the call): the process
    ends with :data:`EXIT_PARENT_GONE`, long before its own end."""
    code = (
        "import os, time\n"
        "from ballbeam_env.processes import die_with_parent\n"
        "die_with_parent(os.getpid())  # never the parent's pid\n"
        "time.sleep(30)\n"
    )
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-c", code], timeout=60, capture_output=True, text=True)
    assert proc.returncode == EXIT_PARENT_GONE, proc.stderr
    assert time.monotonic() - t0 < 25


def test_a_live_parent_keeps_the_process():
    """The parent's own pid: the watch thread lets the process run to its end."""
    code = (
        "import os, time\n"
        "from ballbeam_env.processes import die_with_parent\n"
        "die_with_parent(os.getppid(), poll=0.05)\n"
        "time.sleep(0.5)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], timeout=60, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def _sleep_on_lifeline(lifeline) -> None:
    die_with_parent(lifeline=lifeline)
    time.sleep(60)


def test_a_closed_lifeline_ends_the_process():
    """The parent closes the only write end of the lifeline: the child ends, though the parent lives."""
    ctx = multiprocessing.get_context("spawn")
    read_end, write_end = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_sleep_on_lifeline, args=(read_end,), daemon=True)
    proc.start()
    read_end.close()
    try:
        time.sleep(0.5)
        assert proc.is_alive()  # the lifeline holds while its write end is open
        write_end.close()
        proc.join(timeout=30)
        assert proc.exitcode == EXIT_PARENT_GONE
    finally:
        if proc.is_alive():
            proc.kill()
            proc.join()
