"""A minimal host that answers every STATE with a FORCE (constant force), and with a FORCE_DETAIL (that force as
its physical force, all drag) to a console whose HELLO asked for it: for tests and benchmarks."""

from __future__ import annotations

import threading

from vascsim.link.protocol import FORCE_ENABLED, Force, ForceDetail, Hello, State
from vascsim.link.transport import UdpTransport


class EchoHost:
    def __init__(self, force_N: float = 0.5, bind=("127.0.0.1", 0)):
        self.tr = UdpTransport(bind)
        self.force_N = force_N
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

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(timeout=1.0)
        self.tr.close()

    def _loop(self):
        while not self._stop.is_set():
            for msg, addr in self.tr.recv(0.01):
                if isinstance(msg, Hello):
                    (self.detail_to.add if msg.detail else self.detail_to.discard)(addr)
                elif isinstance(msg, State) and not self.paused:
                    self.tr.send(Force(FORCE_ENABLED, msg.seq, self.force_N, int(self.force_N / 2.0 * 1000)), addr)
                    if addr in self.detail_to:
                        self.tr.send(ForceDetail(0, msg.seq, self.force_N, self.force_N, 0.0, 0.0, 0.0, 0.0), addr)
                    self.answered += 1
