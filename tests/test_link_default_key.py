"""Issue 21 item 1: serve and console are keyed by default, with a key created on first use; --insecure says so."""

import os
import socket
import stat
import subprocess
import sys
import threading
import time

import pytest

from vascsim.core.errors import InputError
from vascsim.core.modelfile import CalibratedModel
from vascsim.core.params import Params
from vascsim.hardware.console import Motion, VirtualConsole
from vascsim.link.keys import KEY_ENV, default_link_key_path, link_key_for_cli, link_key_on_first_use
from vascsim.link.profile import ConsoleProfile
from vascsim.link.protocol import FORCE_ENABLED, Force, LinkKey, encode
from vascsim.link.transport import UdpTransport


def _free_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def _env(key_path):
    return dict(os.environ, **{KEY_ENV: str(key_path)}, RERUN_TELEMETRY="0")


def _start_serve(model_path, port, env, *extra):
    proc = subprocess.Popen([sys.executable, "-m", "vascsim", "serve", "--model", str(model_path), "--udp",
                             f"127.0.0.1:{port}", "--status-interval-s", "0", "--duration-s", "30", *extra],
                            env=env, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    line = proc.stderr.readline()          # the start line comes once the socket is open
    return proc, line


def _stop(proc):
    proc.terminate()
    return proc.communicate(timeout=30)[1]


@pytest.fixture
def model_path(paper_vessel, tmp_path):
    p = tmp_path / "m.json"
    CalibratedModel(paper_vessel, Params(), "paper").save(p)
    return p


def test_readme_flow_pairs_with_a_key_created_on_first_use(model_path, tmp_path):
    key = tmp_path / "cfg" / "vascsim" / "link.key"
    env = _env(key)
    port = _free_port()
    proc, line = _start_serve(model_path, port, env)
    try:
        assert "keyed (key" in line and "created now" in line and "UNKEYED" not in line, line
        assert stat.S_IMODE(key.stat().st_mode) == 0o600 and stat.S_IMODE(key.parent.stat().st_mode) == 0o700
        r = subprocess.run([sys.executable, "-m", "vascsim", "console", "--udp", f"127.0.0.1:{port}",
                            "--duration-s", "0.5"], env=env, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        assert "keyed (key" in r.stderr.splitlines()[0] and "created now" not in r.stderr
        # an unkeyed console is not answered by the default (keyed) server
        r = subprocess.run([sys.executable, "-m", "vascsim", "console", "--udp", f"127.0.0.1:{port}",
                            "--duration-s", "0.3", "--insecure"], env=env, capture_output=True, text=True,
                           timeout=60)
        assert r.returncode == 1 and "UNKEYED" in r.stderr.splitlines()[0] and "lost the host" in r.stderr
    finally:
        err = _stop(proc)
    assert "auth" in err


def test_insecure_is_said_in_the_start_line_and_contradicting_flags_refused(model_path, tmp_path):
    env = _env(tmp_path / "k" / "link.key")
    proc, line = _start_serve(model_path, _free_port(), env, "--insecure")
    _stop(proc)
    assert "UNKEYED (--insecure)" in line and "set the force" in line
    assert not (tmp_path / "k" / "link.key").exists()          # no key made for an unkeyed link
    r = subprocess.run([sys.executable, "-m", "vascsim", "serve", "--model", str(model_path), "--udp",
                        "127.0.0.1:0", "--insecure", "--key", str(tmp_path / "x.key"), "--duration-s", "0.1"],
                       env=env, capture_output=True, text=True)
    assert r.returncode == 2 and "contradict" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_default_key_path_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv(KEY_ENV, str(tmp_path / "a.key"))
    assert default_link_key_path() == tmp_path / "a.key"
    monkeypatch.delenv(KEY_ENV)
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))
    assert default_link_key_path() == tmp_path / "xdg" / "vascsim" / "link.key"
    monkeypatch.delenv("XDG_CONFIG_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_link_key_path() == tmp_path / "home" / ".config" / "vascsim" / "link.key"


def test_both_ends_starting_at_once_get_the_same_whole_key(tmp_path):
    path = tmp_path / "cfg" / "link.key"
    got, errors = [], []
    go = threading.Event()

    def one():
        go.wait()
        try:
            got.append(link_key_on_first_use(path))
        except Exception as e:  # noqa: BLE001 - reported below
            errors.append(e)
    ths = [threading.Thread(target=one) for _ in range(8)]
    for t in ths:
        t.start()
    go.set()
    for t in ths:
        t.join()
    assert not errors and len({k for k, _, _ in got}) == 1 and sum(c for _, _, c in got) == 1
    assert [p.name for p in path.parent.iterdir()] == ["link.key"]       # no temporary file left behind


def test_a_default_key_readable_by_others_is_refused(tmp_path, monkeypatch):
    monkeypatch.setenv(KEY_ENV, str(tmp_path / "link.key"))
    link_key_for_cli(None, False)
    os.chmod(tmp_path / "link.key", 0o644)
    with pytest.raises(InputError, match="chmod 600"):
        link_key_for_cli(None, False)


def _forged_force_attack(secret):
    """A host that never answers; forged 2.7 N FORCE frames sent from the host's own address (socket), answering
    every STATE: the issue's attack on loopback. Returns the coil's largest current (A)."""
    host = UdpTransport(("127.0.0.1", 0))
    tr = UdpTransport(("127.0.0.1", 0), host.address, key=LinkKey(secret, b"C") if secret else None)
    con = VirtualConsole(tr, ConsoleProfile(), Motion("push", 0.3))

    def tick(c, k, t):
        host.send_raw(encode(Force(FORCE_ENABLED, c.seq & 0xFFFF, 2.7, 1350)), tr.address)
    time.sleep(0.01)
    con.run(0.3, on_tick=tick)
    host.close()
    tr.close()
    return max(abs(x[2]) for x in con.trace), tr.decoder.stats["auth"]


def test_forged_force_with_the_hosts_address_sets_no_force_by_default():
    secret, words = link_key_for_cli(None, False)
    assert words.startswith("keyed")
    current, auth = _forged_force_attack(secret)
    assert current == 0.0 and auth >= 250
    current, _ = _forged_force_attack(link_key_for_cli(None, True)[0])   # --insecure: the attack works
    assert current > 1.0
