#!/usr/bin/env python3
"""Slow and silent clients against srdh-server's HTTP side (--metrics-listen), and how long a
token-bearing GET /metrics takes to be answered meanwhile.

Scenarios:
  idle     COUNT TCP connections opened and left silent (over HTTPS: no handshake started).
  trickle  COUNT clients that send a request line, then one header line every INTERVAL
           seconds, never finishing the head.
  tls-idle COUNT connections that finish the TLS handshake and then say nothing (HTTPS only).
  bodies   one client at a time POSTs a body announced as 8 GiB with no token, sending as fast
           as the server takes it; prints the answer, the bytes sent before the server closed,
           and the server's RSS (with --pid).

Each sample opens its own slow clients, waits 0.5 s, times one GET and lets the slow clients
go. Each GET opens a fresh connection (as Prometheus does after its keep-alive has lapsed) and is
timed from before the connect to the last byte of the answer. Prints one line per sample and a
summary line `median=... max=...`. Standard library only.

Example:
  tests/load/http_slow_clients.py --port 9464 --token TOKEN --scenario idle --count 200 --samples 7
"""
import argparse
import socket
import ssl
import statistics
import sys
import threading
import time


def connect(port, tls_ctx=None, handshake=True, timeout=None):
    s = socket.create_connection(("127.0.0.1", port), timeout=timeout)
    if tls_ctx is not None and handshake:
        s = tls_ctx.wrap_socket(s, server_hostname="localhost")
    return s


def get_metrics(port, token, tls_ctx, timeout):
    """Seconds to a complete answer to GET /metrics, and its status (None on a timeout)."""
    start = time.monotonic()
    try:
        s = connect(port, tls_ctx, True, timeout)
        s.settimeout(max(0.1, timeout - (time.monotonic() - start)))
        req = "GET /metrics HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n"
        if token:
            req += "Authorization: Bearer " + token + "\r\n"
        s.sendall((req + "\r\n").encode())
        data = b""
        while True:
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
        s.close()
        status = int(data.split(b" ", 2)[1]) if data.startswith(b"HTTP/") else None
    except (socket.timeout, TimeoutError):
        status = None
    except OSError as e:
        print("GET failed: %s" % e, file=sys.stderr)
        status = None
    return time.monotonic() - start, status


def rss_mib(pid):
    try:
        with open("/proc/%d/status" % pid) as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--token", default="")
    p.add_argument("--tls", action="store_true", help="the HTTP side speaks HTTPS (its certificate is not checked)")
    p.add_argument("--scenario", choices=["idle", "trickle", "tls-idle", "bodies"], required=True)
    p.add_argument("--count", type=int, default=200)
    p.add_argument("--interval", type=float, default=4.0, help="trickle: seconds between header lines")
    p.add_argument("--samples", type=int, default=7)
    p.add_argument("--timeout", type=float, default=70.0, help="seconds a GET may take before it counts as unanswered")
    p.add_argument("--hold", type=float, default=0.0,
                   help="keep each sample's slow clients at least this long (to see when the server cuts them off)")
    p.add_argument("--pid", type=int, default=0, help="bodies: the server's pid, for its RSS")
    a = p.parse_args()

    tls_ctx = None
    if a.tls:
        tls_ctx = ssl.create_default_context()
        tls_ctx.check_hostname = False
        tls_ctx.verify_mode = ssl.CERT_NONE

    if a.scenario == "bodies":
        for path in ("/metrics", "/", "/api/stats", "/nowhere"):
            for chunked in (False, True):
                before = rss_mib(a.pid) if a.pid else float("nan")
                s = connect(a.port, tls_ctx, True, 10)
                head = "POST %s HTTP/1.1\r\nHost: 127.0.0.1\r\n%s\r\n" % (
                    path, "Transfer-Encoding: chunked\r\n" if chunked else "Content-Length: 8589934592\r\n")
                s.sendall(head.encode())
                s.settimeout(10)
                block = b"x" * 65536
                sent, start, answer = 0, time.monotonic(), b""
                try:
                    while sent < (1 << 30) and time.monotonic() - start < 30:
                        sent += s.send(block)
                except OSError:
                    pass
                try:
                    answer = s.recv(200)
                except OSError:
                    pass
                s.close()
                print("POST %s %s: %r after %.1f MiB sent in %.2f s; RSS %.1f -> %.1f MiB" % (
                    path, "chunked" if chunked else "Content-Length 8 GiB", answer.split(b"\r\n")[0], sent / 1048576.0,
                    time.monotonic() - start, before, rss_mib(a.pid) if a.pid else float("nan")))
        return

    def hold():
        """Opens the scenario's slow clients; returns a function that lets them go, and the
        seconds their opening took."""
        stop = threading.Event()
        begin = time.monotonic()
        held = []
        if a.scenario == "idle":
            held = [connect(a.port, tls_ctx, handshake=False) for _ in range(a.count)]
        elif a.scenario == "tls-idle":
            held = [connect(a.port, tls_ctx, handshake=True) for _ in range(a.count)]
        else:
            def trickle():
                start = time.monotonic()
                try:
                    s = connect(a.port, tls_ctx, True, 10)
                    s.sendall(b"GET /metrics HTTP/1.1\r\n")
                    k = 0
                    while not stop.is_set():
                        s.settimeout(a.interval)
                        try:
                            if not s.recv(4096):
                                raise ConnectionError("closed by the server")
                        except socket.timeout:
                            pass
                        k += 1
                        s.sendall(b"X-Slow-%d: 1\r\n" % k)
                    s.close()
                except OSError:
                    cut.append(time.monotonic() - start)
            threads = [threading.Thread(target=trickle, daemon=True) for _ in range(a.count)]
            for t in threads:
                t.start()
        took = time.monotonic() - begin
        time.sleep(0.5)  # the server has accepted them all
        opened = time.monotonic()

        def release():
            time.sleep(max(0.0, a.hold - (time.monotonic() - opened)))
            stop.set()
            for s in held:
                s.close()
        return release, took

    # Each sample has its own slow clients, opened just before it, so that samples do not
    # depend on how the earlier ones ended.
    times, cut = [], []
    for i in range(a.samples):
        release, took = hold()
        t, status = get_metrics(a.port, a.token, tls_ctx, a.timeout)
        release()
        times.append(t if status else float("inf"))
        print("sample %d: %s %s (the slow clients took %.2f s to open)" % (
            i, "%.4f s" % t if status else "no answer in %.0f s" % a.timeout, status or "", took))
        sys.stdout.flush()
        time.sleep(0.3)
    finite = [t for t in times if t != float("inf")]
    print("scenario=%s count=%d%s samples=%d median=%s max=%s unanswered=%d%s" % (
        a.scenario, a.count, " interval=%g" % a.interval if a.scenario == "trickle" else "", len(times),
        "%.4f" % statistics.median(times) if len(finite) * 2 > len(times) else "inf",
        "%.4f" % max(times) if finite and len(finite) == len(times) else "inf", len(times) - len(finite),
        " tricklers_cut=%d/%d%s" % (len(cut), a.count * a.samples, " after %.1f-%.1f s" % (min(cut), max(cut)) if cut else "")
        if a.scenario == "trickle" else ""))


if __name__ == "__main__":
    main()
