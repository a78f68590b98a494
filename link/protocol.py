"""Wire protocol version 1 (docs/protocol.md): COBS framing, CRC-16/CCITT-FALSE, the frame types.

Every frame: payload, then CRC-16/CCITT-FALSE of the payload as little-endian u16, the whole COBS-encoded and
terminated by one 0x00. The same bytes go over serial or as one UDP datagram each.
"""

from __future__ import annotations

import binascii
import hmac
import re
import struct
from dataclasses import dataclass, field

PROTOCOL_VERSION = 1
MAX_PAYLOAD = 32            # the largest frame payload (HELLO)
TAG_BYTES = 16              # keyed mode: HMAC-SHA256 truncated to 128 bits
CTR_BYTES = 8               # keyed mode: the sender's u64 frame counter
TRAILER_BYTES = CTR_BYTES + TAG_BYTES
# The largest frame on the wire: 1 leading delimiter + keyed HELLO 32 + 24 trailer + 2 CRC + 1 COBS + 1 delimiter
# = 61 bytes.
# Anything longer is not a frame: a datagram (or a run between delimiters) over MAX_WIRE bytes is dropped
# before any decoding ("oversize"), so bad input costs at most a length check per byte it brings.
MAX_WIRE = 64
MIN_BLOCK = 11  # the smallest frame between delimiters: 8-byte payload + 2 CRC + 1 COBS
T_STATE, T_FORCE, T_HELLO, T_ERROR, T_HEARTBEAT, T_FORCE_DETAIL = 0x01, 0x02, 0x10, 0x11, 0x12, 0x13

# STATE flags
CLUTCH = 0x01
BUTTON = 0x02
# FORCE flags
FORCE_ENABLED = 0x01
FORCE_CLAMPED = 0x02
FORCE_FAULT = 0x04


def crc16_ccitt_false(data: bytes) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, xorout 0 (check("123456789") = 0x29B1).

    binascii.crc_hqx is exactly this CRC when started at 0xFFFF (C speed, standard library).
    """
    return binascii.crc_hqx(data, 0xFFFF)


_CODE = [bytes((n + 1,)) for n in range(254)]


def cobs_encode(data: bytes) -> bytes:
    """COBS: every 0x00 replaced by the distance to the next; blocks of at most 254 data bytes."""
    parts = bytes(data).split(b"\x00")
    if len(data) < 254:  # every frame: no block can reach 254 bytes, so each part just gets its length code
        return b"".join([_CODE[len(p)] + p for p in parts])
    out = bytearray()
    last = len(parts) - 1
    for j, block in enumerate(parts):
        while len(block) >= 254:
            out.append(0xFF)
            out += block[:254]
            block = block[254:]
            if j == last and not block:
                return bytes(out)
        out.append(len(block) + 1)
        out += block
    return bytes(out)


def cobs_decode(data: bytes) -> bytes | None:
    """Decode one COBS block (without the 0x00 delimiter); None if malformed."""
    if 0 in data:           # one C-speed scan instead of one per block
        return None
    n = len(data)
    if n and data[0] != 0xFF:
        # no block of 254 bytes (every frame): each block but the last ends in a 0x00, so the output is data[1:]
        # with each later code byte made 0; one step per block, no slicing (a keyed frame's counter holds many
        # zeros, so many blocks). A code 0xFF falls back to the general loop below.
        out = bytearray(data)
        i = data[0]
        while i < n:
            c = data[i]
            if c == 0xFF:
                break
            out[i] = 0
            i += c
        else:
            return bytes(out[1:]) if i == n else None
    out = bytearray()
    i = 0
    n = len(data)
    while i < n:
        code = data[i]
        end = i + code
        if end > n:
            return None
        out += data[i + 1:end]
        i = end
        if code < 0xFF and i < n:
            out.append(0)
    return bytes(out)


def frame(payload: bytes) -> bytes:
    """payload -> b'\\x00' + COBS(payload + crc16 LE) + b'\\x00'. The leading 0x00 ends whatever came
    before on a byte stream (garbage, a cut frame), so the frame after it is always read."""
    return b"\x00" + cobs_encode(payload + struct.pack("<H", crc16_ccitt_false(payload))) + b"\x00"


# ---- frame types --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class State:
    """Console -> host, 16 bytes: flags (bit0 clutch, bit1 button), seq, console time (us), encoder counts."""

    flags: int
    seq: int
    time_us: int
    translation_count: int
    rotation_count: int
    ctr: int = field(default=0, compare=False, repr=False, kw_only=True)  # keyed mode only
    FMT = struct.Struct("<BBHIii")
    TYPE = T_STATE

    def pack(self) -> bytes:
        return self.FMT.pack(T_STATE, self.flags & 0xFF, self.seq & 0xFFFF, self.time_us & 0xFFFFFFFF,
                             _i32(self.translation_count), _i32(self.rotation_count))

    @classmethod
    def unpack(cls, p: bytes, ctr: int = 0) -> "State":
        _, flags, seq, t, tr, rot = cls.FMT.unpack(p)
        return cls(flags, seq, t, tr, rot, ctr=ctr)


SLEW_UNIT_N_S = 0.1   # FORCE's slew field counts tenths of a newton per second


@dataclass(frozen=True)
class Force:
    """Host -> console, 12 bytes: flags (bit0 enabled, bit1 clamped, bit2 fault), seq answered, force (N), mA, and
    the host's slew limit (N/s; 0: none given), which the console's coil then applies too, so that a force
    coming back after a gap or a watchdog ramp rises no faster than the model allows (docs/protocol.md)."""

    flags: int
    seq: int
    force_N: float
    current_mA: int
    slew_N_s: float = 0.0   # sent in tenths of a N/s (u16), rounded down (a limit is never raised by rounding)
    ctr: int = field(default=0, compare=False, repr=False, kw_only=True)  # keyed: the answered STATE's ctr
    FMT = struct.Struct("<BBHfhH")
    TYPE = T_FORCE

    def pack(self) -> bytes:
        ma = max(-32768, min(32767, int(self.current_mA)))
        return self.FMT.pack(T_FORCE, self.flags & 0xFF, self.seq & 0xFFFF, self.force_N, ma,
                             slew_field(self.slew_N_s))

    @classmethod
    def unpack(cls, p: bytes, ctr: int = 0) -> "Force":
        _, flags, seq, f, ma, slew = cls.FMT.unpack(p)
        return cls(flags, seq, f, ma, slew / 10.0, ctr=ctr)   # tenths of a N/s


def slew_field(slew_N_s: float) -> int:
    """A slew limit (N/s) -> FORCE's u16 field: tenths of a N/s rounded down, at least 1 (0.1 N/s) when a limit
    is given, at most 65535 (6553.5 N/s: a higher limit is sent lowered); 0 for none."""
    if not slew_N_s > 0.0:           # 0, negative or NaN: none given
        return 0
    return max(1, min(0xFFFF, int(slew_N_s * 10.0))) if slew_N_s < 1e9 else 0xFFFF


@dataclass(frozen=True)
class Hello:
    """Console -> host at start (and on request), 32 bytes: the console's encoders, coil and limits."""

    counts_per_m: float
    counts_per_rev: float
    slide_length_m: float
    coil_N_per_A: float
    max_current_A: float
    max_force_N: float
    watchdog_timeout_us: int
    translation_reversed: bool = False
    rotation_reversed: bool = False
    version: int = PROTOCOL_VERSION
    ctr: int = field(default=0, compare=False, repr=False, kw_only=True)
    detail: bool = field(default=False, kw_only=True)  # flags bit2: send FORCE_DETAIL after each FORCE (recording)
    FMT = struct.Struct("<BBBBffffffI")
    TYPE = T_HELLO

    def pack(self) -> bytes:
        fl = (1 if self.translation_reversed else 0) | (2 if self.rotation_reversed else 0) | (4 if self.detail else 0)
        return self.FMT.pack(T_HELLO, self.version, fl, 0, self.counts_per_m, self.counts_per_rev,
                             self.slide_length_m, self.coil_N_per_A, self.max_current_A, self.max_force_N,
                             self.watchdog_timeout_us)

    @classmethod
    def unpack(cls, p: bytes, ctr: int = 0) -> "Hello":
        _, ver, fl, _r, cpm, cpr, sl, k, imax, fmax, wd = cls.FMT.unpack(p)
        return cls(cpm, cpr, sl, k, imax, fmax, wd, bool(fl & 1), bool(fl & 2), ver, ctr=ctr, detail=bool(fl & 4))


ERROR_CODES = {1: "watchdog expired", 2: "velocity limit", 3: "force clamp", 4: "bad frame", 5: "encoder error",
               6: "model fault"}


@dataclass(frozen=True)
class Error:
    """Either direction, 8 bytes: an error code (ERROR_CODES), the seq it refers to, a detail word."""

    code: int
    seq: int
    detail: int = 0
    ctr: int = field(default=0, compare=False, repr=False, kw_only=True)
    FMT = struct.Struct("<BBHI")
    TYPE = T_ERROR

    def pack(self) -> bytes:
        return self.FMT.pack(T_ERROR, self.code & 0xFF, self.seq & 0xFFFF, self.detail & 0xFFFFFFFF)

    @classmethod
    def unpack(cls, p: bytes, ctr: int = 0) -> "Error":
        _, code, seq, detail = cls.FMT.unpack(p)
        return cls(code, seq, detail, ctr=ctr)


@dataclass(frozen=True)
class Heartbeat:
    """Either direction, 8 bytes: keeps a link alive while no STATE/FORCE flows (e.g. clutch idle)."""

    flags: int
    seq: int
    time_us: int
    ctr: int = field(default=0, compare=False, repr=False, kw_only=True)
    FMT = struct.Struct("<BBHI")
    TYPE = T_HEARTBEAT

    def pack(self) -> bytes:
        return self.FMT.pack(T_HEARTBEAT, self.flags & 0xFF, self.seq & 0xFFFF, self.time_us & 0xFFFFFFFF)

    @classmethod
    def unpack(cls, p: bytes, ctr: int = 0) -> "Heartbeat":
        _, fl, seq, t = cls.FMT.unpack(p)
        return cls(fl, seq, t, ctr=ctr)


@dataclass(frozen=True)
class ForceDetail:
    """Host -> console after each FORCE, only to a console whose HELLO asked for it (it records), 32 bytes: the
    model force behind that FORCE and its parts (N), before any haptic gain or limit, and the depth (m) and
    velocity (m/s) the host computed it at (the encoder's depth; the host's filtered velocity)."""

    flags: int          # bit0: the catheter is beyond the vessel's route (the force is then the end stop's)
    seq: int            # the STATE answered (the same as its FORCE)
    force_N: float      # model force: drag + shear + contact (+ the model's fitted sensor offset), N
    drag_N: float
    shear_N: float
    contact_N: float
    depth_m: float
    velocity_m_s: float
    ctr: int = field(default=0, compare=False, repr=False, kw_only=True)  # keyed: the answered STATE's ctr
    FMT = struct.Struct("<BBHffffdf")  # depth in binary64: the force is a steep function of it in contact
    TYPE = T_FORCE_DETAIL

    def pack(self) -> bytes:
        return self.FMT.pack(T_FORCE_DETAIL, self.flags & 0xFF, self.seq & 0xFFFF, self.force_N, self.drag_N,
                             self.shear_N, self.contact_N, self.depth_m, self.velocity_m_s)

    @classmethod
    def unpack(cls, p: bytes, ctr: int = 0) -> "ForceDetail":
        _, fl, seq, f, d, sh, c, x, v = cls.FMT.unpack(p)
        return cls(fl, seq, f, d, sh, c, x, v, ctr=ctr)


FRAME_TYPES = {c.TYPE: c for c in (State, Force, Hello, Error, Heartbeat, ForceDetail)}


def _i32(x: int) -> int:
    x &= 0xFFFFFFFF
    return x - (1 << 32) if x & 0x80000000 else x


class LinkKey:
    """Keyed mode: every frame carries ``ctr`` (u64 LE) and ``tag`` = HMAC-SHA256(key, dir + payload + ctr)[:16]
    after its payload, inside the CRC and the COBS encoding. ``dir`` is b"C" for console -> host and b"H" for
    host -> console, so a frame cannot be reflected back to its sender. ``send_dir`` is this end's direction.
    """

    def __init__(self, key: bytes, send_dir: bytes):
        if len(key) < 16:
            raise ValueError("a link key has at least 16 bytes")
        if send_dir not in (b"C", b"H"):
            raise ValueError("send_dir is b'C' (console) or b'H' (host)")
        self.key = bytes(key)
        self.send_dir = send_dir
        self.recv_dir = b"H" if send_dir == b"C" else b"C"

    def tag(self, direction: bytes, payload: bytes, ctr8: bytes) -> bytes:
        return hmac.digest(self.key, direction + payload + ctr8, "sha256")[:TAG_BYTES]

    def seal(self, payload: bytes, ctr: int) -> bytes:
        c = _CTR.pack(ctr & 0xFFFFFFFFFFFFFFFF)
        return payload + c + self.tag(self.send_dir, payload, c)

    def open(self, body: bytes):
        """(payload, ctr) if the tag verifies, else None. ``body`` = payload + ctr + tag."""
        if len(body) < TRAILER_BYTES + 1:
            return None
        payload, c, tag = body[:-TRAILER_BYTES], body[-TRAILER_BYTES:-TAG_BYTES], body[-TAG_BYTES:]
        if not hmac.compare_digest(tag, self.tag(self.recv_dir, payload, c)):
            return None
        return payload, _CTR.unpack(c)[0]


_CTR = struct.Struct("<Q")
_DELIMS = re.compile(b"\x00+")


def encode(msg, key: LinkKey | None = None) -> bytes:
    """A frame on the wire; keyed when ``key`` is given (``msg.ctr`` is sent and authenticated)."""
    p = msg.pack()
    return frame(key.seal(p, msg.ctr) if key is not None else p)


def parse_payload(payload: bytes, ctr: int = 0):
    """A frame object, or a string naming the error ('length', 'type')."""
    if not payload:
        return "length"
    cls = FRAME_TYPES.get(payload[0])
    if cls is None:
        return "type"
    if len(payload) != cls.FMT.size:
        return "length"
    return cls.unpack(payload, ctr)


class StreamDecoder:
    """Frames from bytes in any chunking. Resynchronises on 0x00; never raises; counts what it drops.

    With ``key`` (a LinkKey) only keyed frames whose tag verifies are returned (others count as 'auth').
    Cost is bounded per byte: runs between delimiters are split in C (bytes.split) and anything over
    ``max_frame`` bytes is dropped unread.
    """

    def __init__(self, max_frame: int = MAX_WIRE, key: LinkKey | None = None):
        self.buf = bytearray()
        self.max_frame = max_frame          # the longest frame on the wire, its 0x00 included
        self.max_block = max_frame - 1
        self.key = key
        self._skip = False                  # inside an over-long run: discard up to the next 0x00
        self.stats = {"frames": 0, "cobs": 0, "crc": 0, "length": 0, "type": 0, "overflow": 0, "auth": 0,
                      "oversize": 0}

    def reset(self) -> None:
        """Forget a partial frame (a serial line reopened)."""
        self.buf.clear()
        self._skip = False

    def bad(self) -> int:
        """Every datagram or block dropped so far."""
        st = self.stats
        return st["cobs"] + st["crc"] + st["length"] + st["type"] + st["overflow"] + st["auth"] + st["oversize"]

    def feed(self, data) -> list:
        out = []
        data = bytes(data)
        z = data.find(b"\x00")
        if z < 0:
            self._keep(data)
            return out
        head = data[:z]
        if self._skip:                      # the end of an over-long run: never decode a suffix of it
            head = b""
            self._skip = False
        elif self.buf:
            if len(self.buf) + len(head) <= self.max_block:
                head = bytes(self.buf) + head
            else:
                self.stats["overflow"] += 1
                head = b""
        self.buf.clear()
        last = data.rfind(b"\x00")
        blocks = [head] if head else []
        if last > z:
            mid = data[z + 1:last]
            # split in C, not per byte: a regular expression where 0x00 is dense (runs), bytes.split elsewhere
            blocks += _DELIMS.split(mid) if mid.count(0) * 8 > len(mid) else mid.split(b"\x00")
        for block in blocks:
            if len(block) < MIN_BLOCK:      # shorter than the smallest frame: no decoding
                if block:
                    self.stats["length"] += 1
                continue
            msg = self._decode_block(block)
            if msg is not None:
                out.append(msg)
        self._keep(data[last + 1:])
        return out

    def _keep(self, tail: bytes) -> None:
        if not tail or self._skip:
            return
        if len(self.buf) + len(tail) > self.max_block:
            self.stats["overflow"] += 1
            self.buf.clear()
            self._skip = True
        else:
            self.buf += tail

    def _decode_block(self, block: bytes):
        if len(block) > self.max_block:
            self.stats["overflow"] += 1
            return None
        raw = cobs_decode(block)
        if raw is None:
            self.stats["cobs"] += 1
            return None
        if len(raw) < 3:
            self.stats["length"] += 1
            return None
        payload, crc = raw[:-2], raw[-2] | (raw[-1] << 8)
        if crc16_ccitt_false(payload) != crc:
            self.stats["crc"] += 1
            return None
        ctr = 0
        if self.key is not None:
            opened = self.key.open(payload)
            if opened is None:
                self.stats["auth"] += 1
                return None
            payload, ctr = opened
        msg = parse_payload(payload, ctr)
        if isinstance(msg, str):
            self.stats[msg] += 1
            return None
        self.stats["frames"] += 1
        return msg

    def decode_datagram(self, data) -> list:
        """One UDP datagram holds one whole frame, 0x00 + block + 0x00 (or block + 0x00): longer than MAX_WIRE,
        no 0x00 at its end, or a 0x00 inside is dropped (counted) before decoding; nothing is carried into the
        next datagram."""
        n = len(data)
        if n > self.max_frame:
            self.stats["oversize"] += 1
            return []
        data = bytes(data)
        if n > 2 and data[0] == 0:          # the leading delimiter (senders before it lacked it: both read)
            data = data[1:]
            n -= 1
        if n < 2 or data[-1] != 0 or data.find(b"\x00", 0, n - 1) >= 0:
            self.stats["length" if n < 2 or data[-1] != 0 else "cobs"] += 1
            return []
        msg = self._decode_block(data[:-1])
        return [] if msg is None else [msg]
