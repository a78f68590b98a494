"""A short version of bench/fuzz_link.py: the decoder and the server's input path, 0 exceptions, 0 false frames."""

import importlib.util
import subprocess
import sys
from pathlib import Path

from hypothesis import given, settings
from hypothesis import strategies as st

BENCH = Path(__file__).resolve().parents[1] / "bench"
_spec = importlib.util.spec_from_file_location("fuzz_link", BENCH / "fuzz_link.py")
fuzz = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fuzz)
CHECK = fuzz.Checker()
SEEDS = fuzz.seeds()


@given(st.one_of(st.binary(max_size=200),
                 st.tuples(st.sampled_from(SEEDS), st.lists(st.tuples(st.integers(0, 4000), st.integers(0, 255)),
                                                             max_size=4))
                 .map(lambda t: bytes(_mutate(*t)))))
@settings(max_examples=3000, deadline=None)
def test_fuzzed_inputs_give_no_exception_and_no_false_frame(data):
    n = CHECK.exceptions, CHECK.false_frames, CHECK.false_answers
    CHECK(data)
    assert (CHECK.exceptions, CHECK.false_frames, CHECK.false_answers) == n, CHECK.first_exception


def _mutate(base, muts):
    b = bytearray(base)
    for pos, val in muts:
        b[pos % len(b)] = val
    return b


def test_the_reference_decoder_finds_what_the_protocol_holds():
    from vascsim.link.protocol import State, encode

    raw = encode(State(1, 2, 3, 4, 5))
    assert fuzz.ref_frames(raw) == [State(1, 2, 3, 4, 5).pack()]
    assert fuzz.ref_frames(raw[:-1]) == [] and fuzz.ref_frames(b"\x00" + raw + raw) == [State(1, 2, 3, 4, 5).pack()] * 2


def test_fuzz_bench_script_runs(tmp_path):
    out = tmp_path / "fuzz.json"
    r = subprocess.run([sys.executable, str(BENCH / "fuzz_link.py"), "--inputs", "3000", "--engine", "random",
                        "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    import json

    doc = json.loads(out.read_text())
    assert doc["inputs"] == 3000 and doc["exceptions"] == 0 and doc["false_frames"] == 0
    assert doc["valid_frames_in_inputs"] > 500      # the generator does reach the deep checks
