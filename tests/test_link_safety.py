"""Force safety no file can raise (issue 14): hard limits, haptic validation, hot swap, signatures, load errors."""

import json
import os
import subprocess
import sys
import time

import pytest

from vascsim.core.errors import InputError
from vascsim.core.hashing import HASH_KEY, content_hash
from vascsim.core.modelfile import CalibratedModel
from vascsim.core.params import Params
from vascsim.link.keys import load_key, write_new_key
from vascsim.link.profile import ConsoleProfile
from vascsim.link.protocol import CLUTCH, State
from vascsim.runtime.modelload import load_model, sign_model_file
from vascsim.runtime.server import Server


class Sink:
    def __init__(self):
        self.sent = []

    def send(self, msg, to=None):
        self.sent.append(msg)


def _edit(path, fn):
    """Edit a model file as an attacker would: change it, then recompute the unkeyed content hash."""
    doc = json.loads(path.read_text())
    fn(doc)
    doc.pop(HASH_KEY, None)
    doc[HASH_KEY] = content_hash(doc)
    path.write_text(json.dumps(doc))


@pytest.fixture
def model_file(paper_vessel, tmp_path):
    p = tmp_path / "model.json"
    CalibratedModel(paper_vessel, Params(), "paper").save(p)
    return p


def _drive(srv, n=3000, count=40000, k0=0):
    """n frames at 1 kHz (console stamps and host clock) at this encoder count (40000: beyond the route's end,
    the end stop pushes hard)."""
    for k in range(k0, k0 + n):
        srv.handle(State(CLUTCH, k & 0xFFFF, k * 1000, count, 0), None, k * 1e-3)
    return [m.force_N for m in srv.tr.sent]


def test_raised_force_limit_in_the_model_cannot_exceed_the_profile(model_file):
    _edit(model_file, lambda d: d["haptic"].update(max_force_N=1000.0, max_slew_N_s=1e6))
    srv = Server(load_model(model_file), Sink(), ConsoleProfile(max_force_N=2.5, max_slew_A_s=500.0))
    f = _drive(srv)
    assert max(abs(x) for x in f) <= 2.5 + 1e-12
    assert max(abs(b - a) for a, b in zip(f, f[1:])) <= 1000.0 * 1e-3 + 1e-9   # 500 A/s * 2 N/A
    assert max(abs(m.current_mA) for m in srv.tr.sent) <= 1500


@pytest.mark.parametrize("edit,match", [
    ({"max_slew_N_s": -200.0}, "positive"),
    ({"max_force_N": -1.0}, "positive"),
    ({"max_force_N": 0.0}, "positive"),
    ({"drag_gain": -300.0}, "between"),
    ({"max_froce_N": 1.0}, "unknown key"),
    ({"offset_N": "1"}, "number"),
    ({"contact_gain": True}, "number"),
])
def test_bad_haptic_values_are_refused_on_load(model_file, edit, match):
    _edit(model_file, lambda d: d["haptic"].update(edit))
    with pytest.raises(InputError, match=match) as e:
        load_model(model_file)
    assert "haptic." in str(e.value)


@pytest.mark.parametrize("raw,match", [
    (lambda t: t.replace('"viscosity_Pa_s": 0.0035', '"viscosity_Pa_s": 1e400', 1), "not finite"),
    (lambda t: t.replace('"offset_N": 0.0', '"offset_N": NaN', 1), "NaN"),
    (lambda t: '{"format": "vascsim.model", "version": 1, "x": ' + "[" * 100000 + "]" * 100000 + "}", "nested"),
    (lambda t: '{"format": "vascsim.model", "version": 1, "x": ' + "[" * 200 + "]" * 200 + "}", "nested"),
])
def test_malformed_model_files_give_one_clear_error(model_file, raw, match):
    model_file.write_text(raw(model_file.read_text()))
    with pytest.raises(InputError, match=match):
        load_model(model_file)


@pytest.mark.parametrize("edit", [lambda d: d.update(haptic=[1, 2]), lambda d: d.update(vessel=None),
                                  lambda d: d.update(parameters=[]), lambda d: d["vessel"].update(segments=None)])
def test_wrong_types_in_a_model_give_one_clear_error(model_file, edit):
    _edit(model_file, edit)
    with pytest.raises(InputError) as e:
        load_model(model_file)
    assert str(model_file) in str(e.value)


def test_serve_cli_bad_models_exit_2_without_traceback(model_file, tmp_path):
    _edit(model_file, lambda d: d.update(haptic=[1]))
    r = subprocess.run([sys.executable, "-m", "vascsim", "serve", "--model", str(model_file), "--udp", "127.0.0.1:0",
                        "--duration-s", "0.1"], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "haptic" in r.stderr


def test_hot_swap_of_a_bad_file_is_refused_with_a_line_and_the_old_model_serves(model_file, paper_vessel):
    lines = []
    srv = Server(load_model(model_file), Sink(), ConsoleProfile(), model_path=str(model_file), log=lines.append)
    before = _drive(srv, 10, 3000)[-1]
    for edit in ({"max_slew_N_s": -200.0}, {"typo": 1.0}):
        _edit(model_file, lambda d, e=edit: d["haptic"].update(e))
        srv._mtime = -1
        srv._check_model_file()
        for _ in range(100):
            if not srv._swapping:
                break
            time.sleep(0.02)
        assert srv._pending is None
    assert srv.stats.swaps_refused == 2 and sum("refused the changed model" in x for x in lines) == 2
    srv.tr.sent.clear()
    assert _drive(srv, 1, 3000, k0=10)[-1] == pytest.approx(before, rel=0.2)


def test_failure_inside_the_swap_thread_never_crashes(model_file):
    lines = []
    srv = Server(load_model(model_file), Sink(), ConsoleProfile(), model_path=str(model_file), log=lines.append)

    def boom(m):
        raise RuntimeError("out of memory, say")
    srv.request_swap = boom
    srv._mtime = -1
    srv._check_model_file()
    for _ in range(100):
        if not srv._swapping:
            break
        time.sleep(0.02)
    assert srv.stats.swaps_refused == 1 and "RuntimeError" in lines[-1]


def test_signatures_recomputed_hash_is_refused_signed_model_loads(model_file, tmp_path):
    key_path = tmp_path / "k.key"
    write_new_key(key_path)
    assert oct(os.stat(key_path).st_mode & 0o777) == "0o600"
    key = load_key(key_path)
    with pytest.raises(InputError, match="not signed"):
        load_model(model_file, key, require_signature=True)
    sign_model_file(model_file, key)
    assert load_model(model_file, key, require_signature=True).haptic["max_force_N"] == 2.0
    _edit(model_file, lambda d: d["haptic"].update(max_force_N=2.4))   # the unkeyed hash recomputed
    load_model(model_file)                                             # the checksum alone accepts it...
    with pytest.raises(InputError, match="signature does not verify"):
        load_model(model_file, key, require_signature=True)           # ...the signature does not
    other = tmp_path / "other.key"
    write_new_key(other)
    sign_model_file(model_file, load_key(other))
    with pytest.raises(InputError, match="another key"):
        load_model(model_file, key, require_signature=True)


def test_key_file_checks(tmp_path):
    p = tmp_path / "k"
    write_new_key(p)
    with pytest.raises(InputError, match="exists"):
        write_new_key(p)
    os.chmod(p, 0o644)
    with pytest.raises(InputError, match="chmod 600"):
        load_key(p)
    p.write_text("abcd\n")
    os.chmod(p, 0o600)
    with pytest.raises(InputError, match="at least 16"):
        load_key(p)


def test_cli_sign_and_require_signature(model_file, tmp_path):
    key = tmp_path / "k.key"
    run = lambda *a: subprocess.run([sys.executable, "-m", "vascsim", *a], capture_output=True, text=True)  # noqa
    assert run("keygen", str(key)).returncode == 0
    r = run("serve", "--model", str(model_file), "--udp", "127.0.0.1:0", "--require-signature", "--key", str(key),
            "--duration-s", "0.1")
    assert r.returncode == 2 and "not signed" in r.stderr and "Traceback" not in r.stderr
    assert run("model", "sign", str(model_file), "--key", str(key)).returncode == 0
    r = run("serve", "--model", str(model_file), "--udp", "127.0.0.1:0", "--require-signature", "--model-key",
            str(key), "--duration-s", "0.2", "--status-interval-s", "0")
    assert r.returncode == 0, r.stderr
