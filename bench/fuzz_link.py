"""Fuzz the frame decoder and the server's input path (issue 14): 0 exceptions, 0 false frames.

Each input is one byte string, fed (1) to a StreamDecoder in two chunks, (2) as one UDP datagram to the unkeyed
and the keyed decoder, and (3) through the server's input path (decode, session binding, handle) with a sink
for its FORCE answers. A *false frame* is any frame the code returns (or answers) that an independent reference
decoder, written here from docs/protocol.md, does not find in the input: a misparse. Frames that really are in
the input (random bytes that happen to form a valid frame, CRC included) are counted apart as "valid_found";
for the keyed decoder a valid random frame would need a forged 128-bit tag (none expected).

Engine: atheris (coverage-guided libFuzzer, comparisons traced, seeded with valid frames) when installed,
else a random + mutation generator. JSON to bench/results/fuzz_link.json.
"""

from __future__ import annotations

import argparse
import binascii
import math
import os
import struct
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

LENGTHS = {0x01: 16, 0x02: 12, 0x10: 32, 0x11: 8, 0x12: 8, 0x13: 32}
KEY = bytes(range(32))


def ref_cobs(block: bytes):
    """Reference COBS decoder, independent of hardware/protocol.py."""
    out = []
    i = 0
    while i < len(block):
        code = block[i]
        if code == 0 or i + code > len(block):
            return None
        seg = block[i + 1:i + code]
        if 0 in seg:
            return None
        out.append(seg)
        i += code
        if code != 0xFF and i < len(block):
            out.append(b"\x00")
    return b"".join(out)


def ref_frames(data: bytes, max_block: int = 63) -> list:
    """Every payload the protocol says this byte string holds (blocks split at 0x00, complete ones only)."""
    parts = data.split(b"\x00")[:-1]
    found = []
    for blk in parts:
        if not blk or len(blk) > max_block:
            continue
        raw = ref_cobs(blk)
        if raw is None or len(raw) < 3:
            continue
        p, crc = raw[:-2], struct.unpack("<H", raw[-2:])[0]
        if binascii.crc_hqx(p, 0xFFFF) != crc:
            continue
        found.append(p)
    return found


def _same(msg, payload: bytes, ctr_payload: bytes | None = None) -> bool:
    """msg equals the frame this payload describes (NaN-aware)."""
    from vascsim.link.protocol import FRAME_TYPES

    if not payload or LENGTHS.get(payload[0]) != len(payload):
        return False
    cls = FRAME_TYPES[payload[0]]
    ref = cls.unpack(payload)
    if type(msg) is not cls:
        return False
    for f in ref.__dataclass_fields__:
        a, b = getattr(msg, f), getattr(ref, f)
        if f == "ctr":
            continue
        if isinstance(a, float) and math.isnan(a) and isinstance(b, float) and math.isnan(b):
            continue
        if a != b:
            return False
    return True


class Checker:
    def __init__(self):
        from vascsim.core.modelfile import CalibratedModel
        from vascsim.core.params import Params
        from vascsim.core.vessel import VesselModel
        from vascsim.link.profile import ConsoleProfile
        from vascsim.link.protocol import LinkKey, StreamDecoder
        from vascsim.runtime.server import Server
        from vascsim.geometry.synth import synth_vessel

        sv = synth_vessel("paper")
        v = VesselModel.from_profile(sv.centreline_m, sv.segment_radius_m(30))
        self.SD, self.LK = StreamDecoder, LinkKey
        outer = self

        from vascsim.link.protocol import Force, ForceDetail

        class Sink:
            last = None

            def send(self, msg, to=None):
                # a FORCE answers a STATE; a FORCE_DETAIL may only follow the FORCE of the same STATE
                if isinstance(msg, Force):
                    outer.answers += 1
                elif not (isinstance(msg, ForceDetail) and isinstance(self.last, Force) and self.last.seq == msg.seq):
                    outer.answers += 10 ** 6    # anything else is a false answer
                self.last = msg
        self.answers = 0
        self.server = Server(CalibratedModel(v, Params(), "paper"), Sink(), ConsoleProfile(), log=lambda s: None)
        self.keyed_dec = StreamDecoder(key=LinkKey(KEY, b"H"))
        self.n = self.exceptions = self.false_frames = self.frames = self.valid_found = 0
        self.keyed_frames = self.server_answers = self.false_answers = 0
        self.first_exception = None
        self.first_false = None

    def __call__(self, data: bytes) -> None:
        self.n += 1
        try:
            self._check(data)
        except Exception as e:  # noqa: BLE001 - counting is the point
            self.exceptions += 1
            if self.first_exception is None:
                self.first_exception = f"{type(e).__name__}: {e} on {data[:80].hex()}"

    def _false(self, data: bytes, where: str, m) -> None:
        self.false_frames += 1
        if self.first_false is None:
            self.first_false = f"{where}: {m!r} from {data.hex()}"

    def _check(self, data: bytes) -> None:
        ref = ref_frames(data)
        self.valid_found += len(ref)
        # (1) stream decoder, two chunks
        cut = data[0] % (len(data) + 1) if data else 0
        dec = self.SD()
        got = dec.feed(data[:cut]) + dec.feed(data[cut:])
        self.frames += len(got)
        pool = list(ref)
        for m in got:
            hit = next((i for i, p in enumerate(pool) if _same(m, p)), None)
            if hit is None:
                self._false(data, "stream", m)
            else:
                pool.pop(hit)
        # (2) one datagram, unkeyed and keyed
        dg = self.SD().decode_datagram(data)
        dd = data[1:] if len(data) > 2 and data[0] == 0 else data     # the leading delimiter is optional
        dref = ref_frames(dd) if dd.count(0) == 1 and dd.endswith(b"\x00") and len(data) <= 64 else []
        for m in dg:
            if not any(_same(m, p) for p in dref):
                self._false(data, "datagram", m)
        kd = self.keyed_dec.decode_datagram(data)
        self.keyed_frames += len(kd)
        for m in kd:   # a keyed frame must hold a payload + trailer whose tag verifies: check independently
            import hmac
            ok = False
            for p in dref:
                body, c, tag = p[:-24], p[-24:-16], p[-16:]
                if hmac.compare_digest(hmac.digest(KEY, b"C" + body + c, "sha256")[:16], tag) and _same(m, body):
                    ok = True
            if not ok:
                self._false(data, "keyed", m)
        # (3) the server's input path: what the transport hands over, then binding and handling
        before = self.answers
        t = time.perf_counter()
        for m in dg:
            self.server.on_message(m, ("127.0.0.1", 40000), t)
        answered = self.answers - before
        self.server_answers += answered
        if answered > sum(1 for p in dref if p and p[0] == 0x01 and len(p) == 16):
            self.false_answers += answered


def seeds() -> list[bytes]:
    from vascsim.link.protocol import Error, Force, Heartbeat, Hello, LinkKey, State, encode

    msgs = [State(1, 1, 1000, 12345, -7), Force(1, 1, 0.5, 250), Heartbeat(0, 7, 123456), Error(1, 42, 0),
            Hello(2e5, 4096, 0.125, 2.0, 1.5, 2.5, 3000)]
    out = [encode(m) for m in msgs] + [encode(m, LinkKey(KEY, b"C")) for m in msgs[:1]]
    out.append(b"".join(out))
    out.append(bytes(2048))
    return out


def random_inputs(n: int, seed: int = 0):
    import random

    rng = random.Random(seed)
    base = seeds()
    for k in range(n):
        r = k % 4
        if r == 0:
            yield os.urandom(rng.randrange(0, 80)) if k % 8 else bytes(rng.randrange(0, 2100))
        elif r == 1:      # a valid frame with a few random byte changes
            b = bytearray(rng.choice(base))
            for _ in range(rng.randrange(1, 4)):
                b[rng.randrange(len(b))] = rng.randrange(256)
            yield bytes(b)
        elif r == 2:      # right type, right length, random body, correct CRC: only the physical checks remain
            t = rng.choice(list(LENGTHS))
            p = bytes([t]) + os.urandom(LENGTHS[t] - 1)
            from vascsim.link.protocol import frame
            yield frame(p)
        else:             # random chunks of valid frames and noise
            yield b"".join(rng.choice(base)[rng.randrange(3):] + os.urandom(rng.randrange(3)) for _ in range(3))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--inputs", type=int, default=1_000_000)
    ap.add_argument("--engine", choices=["auto", "atheris", "random"], default="auto")
    ap.add_argument("--out")
    a, rest = ap.parse_known_args()
    engine = a.engine
    if engine == "auto":
        try:
            import atheris  # noqa: F401
            engine = "atheris"
        except ImportError:
            engine = "random"
    t0 = time.perf_counter()

    def finish(ck):
        from _common import write

        res = {"engine": engine, "inputs": ck.n, "seconds": time.perf_counter() - t0, "exceptions": ck.exceptions,
               "false_frames": ck.false_frames, "false_server_answers": ck.false_answers,
               "frames_decoded": ck.frames, "valid_frames_in_inputs": ck.valid_found,
               "keyed_frames_accepted": ck.keyed_frames, "server_answers": ck.server_answers,
               "first_exception": ck.first_exception, "first_false_frame": ck.first_false}
        print(f"{engine}: {ck.n} inputs in {res['seconds']:.0f} s: {ck.exceptions} exceptions, {ck.false_frames} false "
              f"frames, {ck.false_answers} false answers; {ck.frames} frames decoded ({ck.valid_found} valid frames "
              f"really in the inputs), {ck.keyed_frames} keyed accepted, {ck.server_answers} server answers")
        write("fuzz_link", res, a.out)
        return res

    if engine == "random":
        ck = Checker()
        for data in random_inputs(a.inputs):
            ck(data)
        res = finish(ck)
        sys.exit(0 if res["exceptions"] == 0 and res["false_frames"] == 0 and res["false_server_answers"] == 0 else 1)
    import atheris
    import tempfile

    with atheris.instrument_imports():
        import vascsim.link.protocol  # noqa: F401
        import vascsim.runtime.server  # noqa: F401
    ck = Checker()
    corpus = tempfile.mkdtemp(prefix="fuzz_link_")
    for i, s in enumerate(seeds()):
        Path(corpus, f"seed{i}").write_bytes(s)

    def one(data: bytes):
        ck(data)
        if ck.n >= a.inputs:
            res = finish(ck)
            sys.stdout.flush()
            os._exit(0 if res["exceptions"] == 0 and res["false_frames"] == 0 and res["false_server_answers"] == 0
                     else 1)
    atheris.Setup([sys.argv[0], "-max_len=2100", "-rss_limit_mb=4096", corpus, *rest], one)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
