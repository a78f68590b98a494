"""Real-time priority of the serve loop: taken where permitted, said where not, always given back."""

import os
import subprocess
import sys
import threading

import pytest

from vascsim.core.errors import InputError
from vascsim.runtime import realtime as rt

linux = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux scheduling only")


def _in_thread(fn):
    out = {}

    def run():
        try:
            out["value"] = fn()
        except BaseException as e:  # noqa: BLE001 - handed back to the test
            out["error"] = e
    t = threading.Thread(target=run)
    t.start()
    t.join()
    if "error" in out:
        raise out["error"]
    return out["value"]


@linux
def test_auto_takes_fifo_where_permitted_and_restores():
    def body():
        before = os.sched_getscheduler(0)
        restore, what = rt.enter("auto", 7)
        during = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
        restore()
        return before, what, during, os.sched_getscheduler(0)
    before, what, during, after = _in_thread(body)
    assert after == before
    if what.startswith("SCHED_FIFO"):
        assert what == "SCHED_FIFO 7" and during == (os.SCHED_FIFO, 7)
    else:
        assert "ordinary priority" in what and during[0] == before


@linux
def test_not_permitted_auto_says_so_and_on_refuses(monkeypatch):
    def deny(*a):
        raise PermissionError(1, "Operation not permitted")
    monkeypatch.setattr(os, "sched_setscheduler", deny)
    restore, what = rt.enter("auto")
    restore()
    assert what.startswith("not permitted") and "rtprio" in what
    with pytest.raises(InputError) as e:
        rt.enter("on", 30)
    assert e.value.field == "--realtime" and "rtprio" in str(e.value)
    restore, what = rt.enter("off")
    assert what == "off"


@linux
def test_leave_puts_an_inheriting_thread_back_at_ordinary_priority():
    def body():
        restore, what = rt.enter("auto", 5)
        if not what.startswith("SCHED_FIFO"):
            restore()
            return None
        got = {}

        def child():  # a thread started by the real-time loop inherits its policy ...
            got["inherited"] = os.sched_getscheduler(0)
            rt.leave()  # ... and gives it up for work off the loop
            got["after"] = os.sched_getscheduler(0)
        t = threading.Thread(target=child)
        t.start()
        t.join()
        restore()
        return got
    got = _in_thread(body)
    if got is None:
        pytest.skip("real-time priority not permitted here")
    assert got == {"inherited": os.SCHED_FIFO, "after": os.SCHED_OTHER}


def test_serve_rejects_a_priority_out_of_range_in_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "vascsim", "serve", "--model", str(tmp_path / "none.json"), "--udp",
                        "127.0.0.1:0", "--rt-priority", "0"], capture_output=True, text=True)
    assert r.returncode == 2 and "--rt-priority" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_a_stall_does_not_stretch_the_loops_frame_period():
    from vascsim.runtime.server import next_period

    p = 1e-3
    for gap in [1e-3] * 50 + [5e-3, 20e-3, 4e-3]:     # a few stalls of the console
        p = next_period(p, gap)
    assert abs(p - 1e-3) < 0.1e-3             # still expects the next frame about 1 ms after the last (was 3.3 ms)
    p = 1e-3
    for _ in range(100):                      # a console that really runs at 500 Hz: followed
        p = next_period(p, 2e-3)
    assert abs(p - 2e-3) < 0.05e-3
