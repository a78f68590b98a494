"""Incremental encoders: x4 quadrature decoding, 32-bit counter wrap, and the slide clutch."""

from __future__ import annotations

# (previous AB, new AB) -> step; AB = (A << 1) | B, Gray order 00 -> 01 -> 11 -> 10 -> 00 is +1
_STEP = {(0, 1): 1, (1, 3): 1, (3, 2): 1, (2, 0): 1, (1, 0): -1, (3, 1): -1, (2, 3): -1, (0, 2): -1}


def wrap_i32(x: int) -> int:
    x &= 0xFFFFFFFF
    return x - (1 << 32) if x & 0x80000000 else x


def delta_i32(new: int, old: int) -> int:
    """Counter difference across a 32-bit wrap."""
    return wrap_i32(new - old)


class QuadratureDecoder:
    """Counts every edge of the A/B pair (x4). A jump of both channels at once is illegal: counted, ignored."""

    def __init__(self):
        self.state = 0
        self.count = 0
        self.errors = 0

    def update(self, a: int, b: int) -> int:
        new = ((a & 1) << 1) | (b & 1)
        if new != self.state:
            step = _STEP.get((self.state, new))
            if step is None:
                self.errors += 1
            else:
                self.count = wrap_i32(self.count + step)
            self.state = new
        return self.count

    def feed(self, edges) -> int:
        for a, b in edges:
            self.update(a, b)
        return self.count


def quadrature_edges(count_from: int, count_to: int, state: int = 0):
    """The A/B sequence an encoder emits moving from one count to another (for tests and the console)."""
    order = [0, 1, 3, 2]
    pos = order.index(state)
    step = 1 if count_to >= count_from else -1
    out = []
    for _ in range(abs(count_to - count_from)):
        pos = (pos + step) % 4
        s = order[pos]
        out.append((s >> 1, s & 1))
    return out


class Clutch:
    """The slide is short (100 mm): a long insertion is many strokes. Catheter depth follows the carriage only
    while the catheter is gripped; releasing and moving the carriage back leaves the depth unchanged."""

    def __init__(self, slide_length_m: float):
        self.slide_length_m = slide_length_m
        self.carriage_m = 0.0
        self.depth_m = 0.0
        self.gripped = True

    def move(self, carriage_m: float, gripped: bool) -> float:
        carriage_m = min(max(carriage_m, 0.0), self.slide_length_m)
        if gripped and self.gripped:
            self.depth_m += carriage_m - self.carriage_m
        self.carriage_m = carriage_m
        self.gripped = gripped
        return self.depth_m
