"""Slow clients against a real ``clipfields serve`` process (issue 28): 300 connections that
never finish a request (nothing sent, headers cut short, a body stalled after the token), kept
at 300 by opening a new one as each is closed, beside 20 normal clients
(``soak_client.py``'s mix of valid and invalid requests) and a ``/health`` prober.

The server runs with short read deadlines (``--header-timeout 3 --body-timeout 3``) and is
started under an open-file soft limit of 256 (as in the issue's probe, where 300 such
connections starved it): ``serve`` raises the limit to fit its ``max_connections``.
"""

from __future__ import annotations

import collections
import json
import os
import resource
import selectors
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from test_rel_server import TOKEN, Prober, assert_healthy

from benchmarks.server_load import ServerProcess
from conftest import count

pytestmark = [pytest.mark.slow, pytest.mark.serial]  # /health p99 while nothing else runs

TIMEOUT_S = 3.0
#: How late past its deadline a stalled connection may be closed: the event loop's timers on
#: this project's 2 shared cores, beside 20 clients' heavy uploads.
SLACK_S = 2.0
STALLED = 300
SOAK_CLIENT = Path(__file__).with_name("soak_client.py")
#: What each kind of stalled connection sends, then nothing more.
STALLS = {
    "nothing": b"",
    "headers cut short": b"POST /query HTTP/1.1\r\nhost: x\r\nauthorization: Bearer rel-",
    "body stalled after the token": (
        b"POST /query HTTP/1.1\r\nhost: x\r\nauthorization: Bearer " + TOKEN.encode()
        + b"\r\ncontent-type: application/json\r\ncontent-length: 200\r\n\r\n{\"text\": \"ch"
    ),
}  # fmt: skip


class Stallers:
    """A thread holding ``n`` stalled connections to ``url`` (the kinds of :data:`STALLS` in
    turn), opening a new one as the server closes each, until :meth:`stop`; records for each
    closed connection its kind, seconds open and the first bytes it was answered."""

    def __init__(self, url: str, n: int):
        host, port = url.split("//", 1)[1].rstrip("/").rsplit(":", 1)
        self.addr, self.n = (host, int(port)), n
        self.closed: list[tuple[str, float, bytes]] = []
        self.open_now = 0
        self.connect_errors: list[str] = []
        self._sel = selectors.DefaultSelector()
        self._refill = True
        self._stop = threading.Event()
        self._kinds = list(STALLS)
        self._made = 0
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _open(self) -> None:
        kind = self._kinds[self._made % len(self._kinds)]
        self._made += 1
        try:
            s = socket.create_connection(self.addr, timeout=5)
            if STALLS[kind]:
                s.sendall(STALLS[kind])
        except OSError as e:
            self.connect_errors.append(f"{kind}: {e}")
            return
        s.setblocking(False)
        self._sel.register(s, selectors.EVENT_READ, [kind, time.monotonic(), b""])
        self.open_now += 1

    def _run(self) -> None:
        while not self._stop.is_set():
            while self._refill and self.open_now < self.n:
                self._open()
            for key, _ in self._sel.select(timeout=0.05):
                s, rec = key.fileobj, key.data
                try:
                    chunk = s.recv(4096)
                except OSError:
                    chunk = b""
                if chunk:
                    rec[2] += chunk
                    continue
                self._sel.unregister(s)
                s.close()
                self.open_now -= 1
                self.closed.append((rec[0], time.monotonic() - rec[1], bytes(rec[2][:12])))
            if not self._refill and self.open_now == 0:
                return

    def start(self) -> Stallers:
        self._thread.start()
        return self

    def drain(self, timeout: float) -> None:
        """Stop opening new ones and wait for the server to close the rest."""
        self._refill = False
        self._thread.join(timeout)
        self._stop.set()
        for key in list(self._sel.get_map().values()):
            key.fileobj.close()


def _limits(pid: int) -> str:
    with open(f"/proc/{pid}/limits") as f:
        return next(line for line in f if line.startswith("Max open files"))


def test_slow_client_soak(demo_run_dir, tmp_path):
    """300 stalled connections (kept at 300 for the whole soak) plus 20 normal clients:
    every stalled connection is closed within its 3 s timeout (408), the normal clients get
    no 5xx and no status outside their kind's, /health p99 stays under 100 ms, and the
    server's log holds no traceback and no flood (counts, one line per 10 s of each kind)."""
    env = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    args = ["--token", TOKEN, "--header-timeout", str(TIMEOUT_S), "--body-timeout",
            str(TIMEOUT_S)]  # fmt: skip
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard != resource.RLIM_INFINITY and hard < STALLED + 1000 + 256:
        pytest.skip(f"the open-file hard limit {hard} is below what the test serves")
    resource.setrlimit(resource.RLIMIT_NOFILE, (256, hard))  # the child inherits 256
    try:
        srv = ServerProcess(demo_run_dir, extra_args=args, env=env)
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
    with srv:
        limits = _limits(srv.proc.pid)
        assert int(limits.split()[3]) >= 1000 + 256, limits  # raised to fit max_connections
        stallers = Stallers(srv.url, STALLED).start()
        t_end = time.monotonic() + 30
        while stallers.open_now < STALLED:
            assert time.monotonic() < t_end and not stallers.connect_errors, (
                stallers.open_now,
                stallers.connect_errors[:3],
            )
            time.sleep(0.05)
        with Prober(srv.url, srv.proc.pid, timeout=10) as probe:
            p = subprocess.run(
                [sys.executable, str(SOAK_CLIENT), srv.url, TOKEN, str(tmp_path / "soak.json"),
                 "--requests", "120", "--clients", "20", "--time-limit", "25"],
                capture_output=True, text=True, timeout=180, env={**os.environ, **env},
            )  # fmt: skip
            peak_open = stallers.open_now
        stallers.drain(TIMEOUT_S + SLACK_S + 5)
        assert p.returncode == 0, p.stderr[-3000:]
        res = json.loads((tmp_path / "soak.json").read_text())
        assert_healthy(srv)
        alive = srv.proc.poll() is None
    log = srv.stderr_lines
    lat = np.array(probe.latencies) * 1000
    p50, p99 = np.percentile(lat, 50), np.percentile(lat, 99)
    secs = np.array([c[1] for c in stallers.closed])
    by_kind = {k: np.array([c[1] for c in stallers.closed if c[0] == k]) for k in STALLS}
    print(
        f"\nslow clients: {len(stallers.closed)} stalled connections closed (at most "
        f"{STALLED} open at once, {peak_open} at the end of the soak), open for "
        + ", ".join(f"{k}: {v.min():.2f}-{v.max():.2f} s" for k, v in by_kind.items())
        + f"; normal clients: {res['sent']} requests in {res['seconds']:.1f} s, statuses "
        f"{res['statuses']}; /health: {len(lat)} probes, p50 {p50:.1f} ms, p99 {p99:.1f} "
        f"ms, max {lat.max():.1f} ms; server log: {len(log)} lines; {limits.strip()}"
    )
    assert alive
    assert len(stallers.closed) >= STALLED and not stallers.connect_errors
    assert secs.min() >= TIMEOUT_S - 0.1, secs.min()  # not closed before its deadline
    assert secs.max() <= TIMEOUT_S + SLACK_S, sorted(secs)[-5:]
    answers = {c[2][:12] for c in stallers.closed}
    assert answers == {b"HTTP/1.1 408"}, answers
    assert res["sent"] >= 20 and not res["errors"], res["errors"][:5]
    assert not [s for s in res["statuses"] if int(s) >= 500], res["samples_5xx"]
    assert res["wrong"] == [], res["wrong"][:5]
    assert not probe.failures, probe.failures[:5]
    assert p99 < 100, (p50, p99, lat.max())
    assert not [ln for ln in log if "Traceback" in ln or "Too many open files" in ln], log[-20:]
    assert len(log) < 40, collections.Counter(ln[:80] for ln in log).most_common(5)
    count("server: stalled connections", len(stallers.closed))
    count("server: soak requests", res["sent"])
