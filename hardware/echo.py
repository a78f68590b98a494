"""A minimal host that answers every STATE with a FORCE (constant force), and with a FORCE_DETAIL (that force as
its physical force, all drag) to a console whose HELLO asked for it: for tests and benchmarks."""

from __future__ import annotations

import threading
import time
from collections import deque

from vascsim.link.protocol import FORCE_ENABLED, Force, ForceDetail, Hello, State
from vascsim.link.transport import UdpTransport


class EchoHost:
    """``delay_s``: each answer goes out that long after its STATE was read (a slow link); ``stall(s)``: read
    nothing for ``s`` seconds, then answer the backlog at once (a host that hung); ``slew_N_s``: the slew limit
    its FORCE frames give the console's coil (0: none)."""

    def __init__(self, force_N: float = 0.5, bind=("127.0.0.1", 0), key=None, delay_s: float = 0.0,
                 slew_N_s: float = 0.0):
        self.tr = UdpTransport(bind, key=key)
        self.force_N = force_N
        self.delay_s = delay_s
        self.slew_N_s = slew_N_s
        self._due: deque = deque()
        self._stall_until = 0.0
        self.answered = 0
        self.paused = False  # stop answering at once (a host that hangs)
        self.detail_to: set = set()   # addresses whose HELLO asked for FORCE_DETAIL
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)

    @property
    def address(self):
        return self.tr.address

    def start(self) -> "EchoHost":
        self.thread.start()
        return self

    def stall(self, seconds: float) -> None:
        self._stall_until = time.perf_counter() + seconds

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(timeout=1.0)
        self.tr.close()

    def _answer(self, msg, addr):
        self.tr.send(Force(FORCE_ENABLED, msg.seq, self.force_N, int(self.force_N / 2.0 * 1000), self.slew_N_s,
                           ctr=msg.ctr), addr)
        if addr in self.detail_to:
            self.tr.send(ForceDetail(0, msg.seq, self.force_N, self.force_N, 0.0, 0.0, 0.0, 0.0, ctr=msg.ctr), addr)
        self.answered += 1

    def _loop(self):
        pc = time.perf_counter
        while not self._stop.is_set():
            if pc() < self._stall_until:
                time.sleep(1e-4)
                continue
            wait = 0.01
            if self._due:
                wait = max(0.0, min(0.01, self._due[0][0] - pc()))
            for msg, addr in self.tr.recv(wait):
                if isinstance(msg, Hello):
                    (self.detail_to.add if msg.detail else self.detail_to.discard)(addr)
                elif isinstance(msg, State) and not self.paused:
                    if self.delay_s:
                        self._due.append((pc() + self.delay_s, msg, addr))
                    else:
                        self._answer(msg, addr)
            while self._due and self._due[0][0] <= pc():
                _, msg, addr = self._due.popleft()
                self._answer(msg, addr)
