"""Transports carrying the same frames: UDP (one frame per datagram) and serial (a byte stream).

Addresses are resolved once, here, with clear errors (unresolvable host, IPv6 in brackets, busy port, an
address not on this machine). A console-side UDP socket is ``connect``-ed to its host, so the kernel itself
drops datagrams from any other address; the code checks the sender again.
"""

from __future__ import annotations

import errno
import ipaddress
import select
import socket
import struct
import sys
import time

from vascsim.core.errors import InputError
from vascsim.link.protocol import MAX_WIRE, LinkKey, StreamDecoder, encode

DEFAULT_BAUD = 921_600
# kernel receive time stamps (Linux: SO_TIMESTAMPNS = SCM_TIMESTAMPNS = 35, struct timespec; Python lacks the name)
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None)
_TS = struct.Struct("@qq")


def parse_hostport(text: str, default_host: str = "127.0.0.1", field: str = "--udp") -> tuple[str, int]:
    """'HOST:PORT', '[IPv6]:PORT' or ':PORT' -> (host, port)."""
    text = text.strip()
    if text.startswith("["):
        host, sep, rest = text[1:].partition("]")
        if not sep or not rest.startswith(":"):
            raise InputError(f"expected [IPv6]:PORT, got {text!r}", field=field)
        port = rest[1:]
    else:
        host, _, port = text.rpartition(":")
        if host.count(":"):
            raise InputError(f"an IPv6 address goes in brackets: [{host}]:{port}", field=field)
    try:
        p = int(port)
    except ValueError:
        raise InputError(f"expected HOST:PORT, got {text!r}", field=field) from None
    if not 0 <= p < 65536:
        raise InputError(f"port {p} out of range 0..65535", field=field)
    return host or default_host, p


def resolve(host: str, port: int, field: str = "--udp") -> tuple[int, tuple]:
    """(address family, socket address) of a UDP endpoint; InputError if the name does not resolve."""
    try:
        infos = socket.getaddrinfo(host, port, 0, socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError, OSError) as e:
        raise InputError(f"cannot resolve host {host!r}: {getattr(e, 'strerror', None) or e}", field=field) from None
    infos.sort(key=lambda i: i[0] != socket.AF_INET)  # prefer IPv4 when a name has both
    fam, _, _, _, addr = infos[0]
    return fam, addr


def is_loopback(host: str) -> bool:
    """True when every address ``host`` resolves to is a loopback address."""
    try:
        infos = socket.getaddrinfo(host, 0, 0, socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError, OSError):
        return False
    try:
        return all(ipaddress.ip_address(i[4][0].split("%")[0]).is_loopback for i in infos)
    except ValueError:
        return False


def _norm(addr):
    """Socket addresses compared by (host, port) only (IPv6 adds flowinfo and scope id)."""
    return None if addr is None else (addr[0], addr[1])


class UdpTransport:
    """Non-blocking UDP. ``peer`` fixed and connected (console side) or learnt from each datagram (host side).

    ``recv`` returns ``[(frame, address)]``; datagrams over MAX_WIRE bytes are dropped before decoding. With
    ``timestamps`` the kernel's receive time of the last datagram is kept in ``rx_ns`` (CLOCK_REALTIME, ns).
    """

    def __init__(self, bind: tuple[str, int] = ("127.0.0.1", 0), peer: tuple[str, int] | None = None,
                 key: LinkKey | None = None, timestamps: bool = False, field: str = "--udp"):
        self.key = key
        fam = None
        if peer is not None:
            fam, peer = resolve(peer[0], peer[1], field)
        bfam, baddr = resolve(bind[0] if bind[0] else ("::" if fam == socket.AF_INET6 else "0.0.0.0"), bind[1],
                              field)
        if fam is not None and bfam != fam:
            bfam, baddr = fam, ("::1" if fam == socket.AF_INET6 else "127.0.0.1", bind[1])
        self.sock = socket.socket(bfam, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            self.sock.bind(baddr)
            if peer is not None:
                self.sock.connect(peer)
        except OSError as e:
            self.sock.close()
            if e.errno == errno.EADDRINUSE:
                msg = f"port {baddr[1]} is in use (another server?)"
            elif e.errno == errno.EADDRNOTAVAIL:
                msg = f"{baddr[0]} is not an address of this machine"
            elif e.errno == errno.EACCES:
                msg = f"no permission to bind port {baddr[1]}"
            else:
                msg = f"cannot open the UDP socket at {baddr[0]}:{baddr[1]}: {e.strerror or e}"
            raise InputError(msg, field=field) from None
        self.sock.setblocking(False)
        self.peer = _norm(peer)
        self.connected = peer is not None
        self.decoder = StreamDecoder(key=key)
        self._buf = bytearray(2048)
        self._view = memoryview(self._buf)
        self.rx_ns = 0
        self.timestamps = False
        if timestamps and _SO_TIMESTAMPNS is not None:
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self.timestamps = True
            except OSError:
                pass

    @property
    def address(self) -> tuple[str, int]:
        return _norm(self.sock.getsockname())

    def send(self, msg, to=None) -> None:
        self.send_raw(encode(msg, self.key), to)

    def send_raw(self, data: bytes, to=None) -> None:
        try:
            if self.connected and to is None:
                self.sock.send(data)
            else:
                self.sock.sendto(data, to or self.peer)
        except OSError:
            pass  # a full buffer or an absent peer loses the frame; the watchdog deals with it

    def _readable(self, timeout_s: float) -> bool:
        """Wait up to timeout_s for a datagram (no wait at 0: the receive loop below reads what is there)."""
        if timeout_s <= 0:
            return True
        try:
            r, _, _ = select.select([self.sock], [], [], timeout_s)
        except (OSError, ValueError):   # a closed socket
            return False
        return bool(r)

    def recv(self, timeout_s: float = 0.0) -> list:
        """[(frame, address)] of every datagram waiting (waits up to timeout_s for the first)."""
        out = []
        if not self._readable(timeout_s):
            return out
        dec = self.decoder
        while True:
            try:
                if self.timestamps:
                    n, anc, _fl, addr = self.sock.recvmsg_into([self._buf], 64)
                    for lvl, typ, data in anc:
                        if typ == _SO_TIMESTAMPNS and len(data) >= _TS.size:
                            sec, ns = _TS.unpack_from(data)
                            self.rx_ns = sec * 1_000_000_000 + ns
                else:
                    n, addr = self.sock.recvfrom_into(self._buf)
            except OSError:  # nothing waiting (BlockingIOError), ICMP errors, a closed socket
                break
            if n > MAX_WIRE:
                dec.stats["oversize"] += 1  # dropped unread: costs nothing per byte
                continue
            for m in dec.decode_datagram(self._view[:n]):
                out.append((m, _norm(addr)))
        return out

    def recv_raw(self, timeout_s: float = 0.0) -> list:
        """[(datagram bytes, address)] of every datagram waiting (waits up to timeout_s for the first), not
        decoded: the host's session checks the source before any decoding. Datagrams over MAX_WIRE bytes are
        dropped unread (counted as oversize)."""
        out = []
        if not self._readable(timeout_s):
            return out
        buf = self._buf
        while True:
            try:
                if self.timestamps:
                    n, anc, _fl, addr = self.sock.recvmsg_into([buf], 64)
                    for lvl, typ, data in anc:
                        if typ == _SO_TIMESTAMPNS and len(data) >= _TS.size:
                            sec, ns = _TS.unpack_from(data)
                            self.rx_ns = sec * 1_000_000_000 + ns
                else:
                    n, addr = self.sock.recvfrom_into(buf)
            except OSError:  # nothing waiting (BlockingIOError), ICMP errors, a closed socket
                break
            if n > MAX_WIRE:
                self.decoder.stats["oversize"] += 1
                continue
            out.append((self._view[:n].tobytes(), (addr[0], addr[1])))
        return out

    def fileno(self):
        return self.sock.fileno()

    def close(self):
        self.sock.close()


class LinkLost(Exception):
    """The serial line hung up and did not come back within its reconnect time."""


class SerialTransport:
    """pyserial at 921600 baud 8N1 by default; frames delimited by 0x00 in the byte stream.

    A hang-up (the device gone, EIO: a USB adapter pulled, the far end closed) is detected on the next read
    or wait, logged, and the device reopened every 0.1 s for up to ``reconnect_s``; if it does not come back,
    ``recv``/``recv_raw`` raise LinkLost (``serve`` and ``console`` then exit non-zero). Never a silent spin."""

    def __init__(self, device: str, baud: int = DEFAULT_BAUD, key: LinkKey | None = None, *,
                 reconnect_s: float = 2.0, log=None):
        try:
            import serial
        except ImportError:
            raise InputError("serial needs pyserial: pip install 'vascsim[serial]'", field="--serial") from None
        self._errors = (serial.SerialException, OSError, ValueError)
        self._open = lambda: serial.Serial(device, baud, timeout=0, write_timeout=0)
        try:
            self.port = self._open()
        except self._errors as e:
            raise InputError(f"cannot open serial device: {e}", field="--serial") from None
        self.device = device
        self.reconnect_s = float(reconnect_s)
        self.log = log or (lambda s: print(s, file=sys.stderr, flush=True))
        self.key = key
        self.decoder = StreamDecoder(key=key)
        self.timestamps = False
        self.rx_ns = 0
        self.stream = True          # a byte stream: the line is the peer
        self.hangups = 0
        self.reconnects = 0

    def send(self, msg, to=None) -> None:
        try:
            self.port.write(encode(msg, self.key))
        except Exception:
            pass  # a hung-up line: the next read notices it

    def send_raw(self, data: bytes, to=None) -> None:
        try:
            self.port.write(data)
        except Exception:
            pass

    def _read(self, timeout_s: float) -> bytes:
        try:
            if timeout_s > 0:
                select.select([self.port.fileno()], [], [], timeout_s)
            return self.port.read(4096)
        except self._errors as e:
            self._hung_up(e)
            return b""

    def _hung_up(self, err) -> None:
        """Log the hang-up, reopen the device for up to reconnect_s (every 0.1 s), else raise LinkLost."""
        self.hangups += 1
        why = str(err).split("\n")[0][:160] or type(err).__name__
        self.log(f"serial: {self.device} hung up ({why}); reopening it for up to {self.reconnect_s:g} s")
        try:
            self.port.close()
        except Exception:  # noqa: BLE001 - closing a dead line
            pass
        deadline = time.monotonic() + self.reconnect_s
        while True:
            try:
                self.port = self._open()
                break
            except self._errors:
                pass
            if time.monotonic() >= deadline:
                raise LinkLost(f"the serial line {self.device} hung up ({why}) and did not come back within "
                               f"{self.reconnect_s:g} s")
            time.sleep(0.1)
        self.reconnects += 1
        self.decoder.reset()        # a partial frame from before the hang-up is not glued to the next
        self.log(f"serial: {self.device} reopened; the link goes on")

    def recv(self, timeout_s: float = 0.0) -> list:
        data = self._read(timeout_s)
        return [(m, None) for m in self.decoder.feed(data)] if data else []

    def recv_raw(self, timeout_s: float = 0.0) -> list:
        """[(bytes, None)]: what the line brought (the host's session decodes the stream)."""
        data = self._read(timeout_s)
        return [(data, None)] if data else []

    def fileno(self):
        return self.port.fileno()

    def close(self):
        try:
            self.port.close()
        except Exception:  # noqa: BLE001
            pass


def now_ns() -> int:
    """CLOCK_REALTIME in ns: the clock of the kernel's receive time stamps."""
    return time.time_ns()
