"""Transports carrying the same frames: UDP (one frame per datagram) and serial (a byte stream)."""

from __future__ import annotations

import select
import socket

from vascsim.core.errors import InputError
from vascsim.hardware.protocol import StreamDecoder, encode

DEFAULT_BAUD = 921_600


def parse_hostport(text: str, default_host: str = "127.0.0.1") -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    try:
        p = int(port)
    except ValueError:
        raise InputError(f"expected HOST:PORT, got {text!r}", field="--udp") from None
    if not 0 <= p < 65536:
        raise InputError(f"port {p} out of range", field="--udp")
    return host or default_host, p


class UdpTransport:
    """Non-blocking UDP. ``peer`` fixed (console side) or learnt from each datagram (host side)."""

    def __init__(self, bind: tuple[str, int] = ("127.0.0.1", 0), peer: tuple[str, int] | None = None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind(bind)
        self.sock.setblocking(False)
        self.peer = peer
        self.decoder = StreamDecoder()

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def send(self, msg, to=None) -> None:
        try:
            self.sock.sendto(encode(msg), to or self.peer)
        except (BlockingIOError, ConnectionRefusedError, OSError):
            pass  # a full buffer or an absent peer loses the frame; the watchdog deals with it

    def send_raw(self, data: bytes, to=None) -> None:
        try:
            self.sock.sendto(data, to or self.peer)
        except OSError:
            pass

    def recv(self, timeout_s: float = 0.0) -> list:
        """[(frame, address)] of every datagram waiting (waits up to timeout_s for the first)."""
        out = []
        if timeout_s > 0:
            r, _, _ = select.select([self.sock], [], [], timeout_s)
            if not r:
                return out
        while True:
            try:
                data, addr = self.sock.recvfrom(2048)
            except (BlockingIOError, ConnectionRefusedError):
                break
            except OSError:
                break
            for m in self.decoder.decode_datagram(data):
                out.append((m, addr))
        return out

    def fileno(self):
        return self.sock.fileno()

    def close(self):
        self.sock.close()


class SerialTransport:
    """pyserial at 921600 baud 8N1 by default; frames delimited by 0x00 in the byte stream."""

    def __init__(self, device: str, baud: int = DEFAULT_BAUD):
        try:
            import serial
        except ImportError:
            raise InputError("serial needs pyserial: pip install 'vascsim[serial]'", field="--serial") from None
        try:
            self.port = serial.Serial(device, baud, timeout=0, write_timeout=0)
        except (serial.SerialException, OSError) as e:
            raise InputError(f"cannot open serial device: {e}", field="--serial") from None
        self.decoder = StreamDecoder()

    def send(self, msg, to=None) -> None:
        try:
            self.port.write(encode(msg))
        except Exception:
            pass

    def send_raw(self, data: bytes, to=None) -> None:
        self.port.write(data)

    def recv(self, timeout_s: float = 0.0) -> list:
        if timeout_s > 0:
            select.select([self.port.fileno()], [], [], timeout_s)
        data = self.port.read(4096)
        return [(m, None) for m in self.decoder.feed(data)] if data else []

    def fileno(self):
        return self.port.fileno()

    def close(self):
        self.port.close()
