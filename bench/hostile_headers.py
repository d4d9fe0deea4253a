"""Label PUT latency of 200 paced participants while hostile clients stream oversized headers.

One server process (`clear-study serve`, SQLite in a temp DATA_DIR, placeholder videos)
on loopback. The participants are bench/server.py's (``measure_crowd``: app/crowd_client.py
in their own processes, pacing their labels to offer ``--offered`` labels/s together).
Alongside them, ``--hostile`` connections (threads of this process) each send a request
line and then one header without end, in 64 KiB pieces as fast as the server takes them
(or paced to ``--hostile-mbit``); when the server answers 431 or closes, the hostile client
connects again at once and starts over. With ``--burst BYTES`` each connection sends one header
of that size in one write instead, reads the answer and closes: the server's cost per refused
connection, which no buffer bound changes. Before the request size bound (#21) one such
connection sending 60 MiB raised a polling participant's worst latency to 2.4 s, and four
raised the label p99 from 7 to 203 ms.

The attacker runs on the same cores as the server and the participants, so its own CPU is
part of what the participants feel. Printed per run, to tell the two apart:

- the participants' label PUT p50/p99 over the whole run and the steady part (bench/server.py's
  definitions);
- the server's CPU per label (ms: all of the server process's CPU in the run, the hostile
  connections' share included, over the labels) and its event loop's longest stall (ms: the
  server's loop-lag probe, app/core/stalls.py, which reports a 2 ms sleep woken more than
  5 ms late; "<5" when it never was);
- what the hostile clients did: connections per second, their own CPU (cores: the threads'
  user + system time over the run; on loopback the kernel's work of sending is partly theirs),
  and MiB/s their kernel accepted from them (most of it queued in their own send buffers and
  thrown away by the reset, not read by the server).

``--control`` adds, after each hostile run, a run without hostile connections but with a
busy loop using the same CPU as that run's attacker: what the participants feel from the
attacker's CPU alone, without any connection to the server.

``--paired`` adds, after each hostile run, a run with no attacker at all, and ends with a
summary of the pairs, for the whole-run and the steady p99: in each arm, the runs that met the
target, and the median of the paired differences (hostile minus none) with a distribution-free 95%
interval (order statistics of the differences, by the binomial sign test). A machine whose
speed varies from minute to minute (a shared virtual machine) moves both runs of a pair
alike, so the difference is the attacker's own effect, where one arm alone mixes it with
the machine's.

    .venv/bin/python -m bench.hostile_headers                     # 0, 1 and 4 hostile connections
    .venv/bin/python -m bench.hostile_headers --hostile 1 1 1 --control
    .venv/bin/python -m bench.hostile_headers --hostile 1 --hostile-mbit 1000   # one 1 Gbit/s link
    .venv/bin/python -m bench.hostile_headers --hostile 1 --burst 17408         # 17 KiB, answer, again
    .venv/bin/python -m bench.hostile_headers --hostile 1 1 1 --trace          # what each slow burst met
    .venv/bin/python -m bench.hostile_headers --hostile 1 1 1 1 1 1 1 1 1 1 --paired   # the attacker's own effect
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import secrets
import socket
import statistics
import tempfile
import threading
import time
from pathlib import Path

from app.core.stalls import STALL_TRACE_ENV
from app.live_server import ONE_ADDRESS_CROWD, LiveServer
from bench.server import measure_crowd, prepare, print_stalls, read_trace

#: a label slower than this (ms) misses the target
TARGET_P99_MS = 50.0
PIECE = b"a" * 65536
#: the control's busy loop spins for its share of each slice this long (s)
BURN_SLICE_S = 0.01


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--concurrency", type=int, default=200, help="paced participants (default 200)")
    parser.add_argument("--offered", type=float, default=1000.0, help="labels/s they offer together (default 1000)")
    parser.add_argument("--rounds", type=int, default=2, help="sessions per participant slot (default 2)")
    parser.add_argument("--hostile", type=int, nargs="+", default=[1, 4],
                        help="hostile connections of each run after the baseline, 0 for a run with none (default 1 4)")
    parser.add_argument("--hostile-mbit", type=float, default=0.0,
                        help="pace each hostile client to this many Mbit/s (default 0: as fast as loopback takes it)")
    parser.add_argument("--burst", type=int, default=0, metavar="BYTES",
                        help="instead of streaming, each hostile connection sends one header of BYTES in one write, "
                             "reads the answer and closes (default 0: stream)")
    parser.add_argument("--control", action="store_true",
                        help="after each hostile run, a run with a busy loop of the attacker's CPU instead")
    parser.add_argument("--paired", action="store_true",
                        help="after each hostile run, a run with no attacker; then a summary of the pairs")
    parser.add_argument("--trace", action="store_true",
                        help="after each run, its slow steady labels (> 50 ms) in bursts, with the server's events "
                             "during each burst (bench/server.py --trace's listing)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.concurrency < 1 or args.rounds < 1 or args.offered <= 0 or min(args.hostile) < 0 or args.hostile_mbit < 0:
        parser.error("--concurrency, --rounds and --offered must be positive, --hostile and --hostile-mbit not negative")
    return args


class HostileClient(threading.Thread):
    """One connection at a time that streams an endless header; reconnects when the server ends it.

    ``bytes_per_s``: the client's link (0: unpaced). ``burst``: send one header of this many bytes, read
    the answer and close, instead of streaming (0: stream). ``cpu_s``: the thread's CPU time once it has stopped.
    """

    def __init__(self, port: int, stop: threading.Event, bytes_per_s: float = 0.0, burst: int = 0) -> None:
        super().__init__(daemon=True)
        self.port = port
        self.stop = stop
        self.bytes_per_s = bytes_per_s
        self.burst = burst
        self.connections = 0
        self.bytes_sent = 0
        self.most_per_connection = 0
        self.cpu_s = 0.0

    def run(self) -> None:
        cpu_started = time.thread_time()
        link_free_at = time.perf_counter()  # when the paced link has sent everything so far
        while not self.stop.is_set():
            try:
                s = socket.create_connection(("127.0.0.1", self.port), timeout=5)
            except OSError:
                continue
            self.connections += 1
            sent = 0
            try:
                s.sendall(b"GET /api/study HTTP/1.1\r\nHost: x\r\nX-Hostile: ")
                if self.burst:
                    s.sendall(b"a" * self.burst)
                    sent = self.burst
                    while s.recv(65536):  # the 431, then the close
                        pass
                while not self.burst and not self.stop.is_set():
                    if self.bytes_per_s:
                        link_free_at = max(link_free_at, time.perf_counter() - 0.01) + len(PIECE) / self.bytes_per_s
                        time.sleep(max(0.0, link_free_at - time.perf_counter()))
                    s.sendall(PIECE)
                    sent += len(PIECE)
            except OSError:  # answered 431 and closed, or reset: start over
                pass
            finally:
                s.close()
                self.bytes_sent += sent
                self.most_per_connection = max(self.most_per_connection, sent)
        self.cpu_s = time.thread_time() - cpu_started


def burn(share: float, stop_at: float) -> None:
    """Spin for ``share`` of every BURN_SLICE_S until the wall clock passes ``stop_at`` (one process)."""
    while time.time() < stop_at:
        slice_end = time.perf_counter() + BURN_SLICE_S
        busy_until = time.perf_counter() + share * BURN_SLICE_S
        while time.perf_counter() < busy_until:
            pass
        time.sleep(max(0.0, slice_end - time.perf_counter()))


def loop_max_stall_ms(trace_path: Path, start: float, end: float) -> float:
    """The longest event-loop lag (ms) the server's probe recorded between wall clocks ``start`` and ``end``; 0 if none."""
    if not trace_path.exists():
        return 0.0
    lags = [e["ms"] for line in trace_path.read_text().splitlines() if line.strip()
            for e in [json.loads(line)] if e["kind"] == "loop_lag" and start <= e["at"] <= end]
    return max(lags, default=0.0)


def run_once(server: LiveServer, args: argparse.Namespace, hostile: int, seed: int, trace_path: Path,
             burn_cores: float = 0.0) -> dict:
    """One measurement: the participants beside ``hostile`` hostile clients, or beside a busy loop of ``burn_cores``."""
    stop = threading.Event()
    clients = [HostileClient(server.port, stop, args.hostile_mbit * 1e6 / 8, args.burst) for _ in range(hostile)]
    burners = []
    if burn_cores > 0:
        n = int(burn_cores) + 1
        stop_at = time.time() + 3600.0  # ended by terminate() below
        burners = [multiprocessing.Process(target=burn, args=(burn_cores / n, stop_at), daemon=True) for _ in range(n)]
    started = time.time()
    for worker in [*clients, *burners]:
        worker.start()
    try:
        f = measure_crowd(server, args.concurrency, args.rounds, seed, 2, args.concurrency / args.offered)
    finally:
        stop.set()
        for c in clients:
            c.join(timeout=10)
        for b in burners:
            b.terminate()
            b.join(timeout=10)
    seconds = time.time() - started
    server_cpu_s = f["server_cpu_ms"] * f["requests"] / 1000.0
    return {**f, "hostile": hostile, "burn_cores": burn_cores,
            "server_cpu_per_label_ms": 1000.0 * server_cpu_s / max(f["labels"], 1),
            "loop_max_stall_ms": loop_max_stall_ms(trace_path, started, started + seconds),
            "connections_per_s": sum(c.connections for c in clients) / seconds,
            "attacker_cores": sum(c.cpu_s for c in clients) / seconds,
            "attacker_mib_per_s": sum(c.bytes_sent for c in clients) / 2**20 / seconds}


def print_row(r: dict) -> None:
    who = f"{r['hostile']:>7}" if not r["burn_cores"] else f"burn {r['burn_cores']:.2f}"
    stall = f"{r['loop_max_stall_ms']:>6.1f}" if r["loop_max_stall_ms"] else "    <5"
    print(f"{who:>9} | {r['labels']:>6} {r['errors']:>6} | {r['p50_ms']:>7.1f} {r['p99_ms']:>6.1f} | "
          f"{r['steady_p50_ms']:>6.1f} {r['steady_p99_ms']:>6.1f} {r['steady_max_ms']:>6.1f} | "
          f"{r['server_cpu_per_label_ms']:>9.2f} {stall} | {r['connections_per_s']:>7.0f} {r['attacker_cores']:>5.2f} "
          f"{r['attacker_mib_per_s']:>6.0f} | {r['load_average']:>5.1f}", flush=True)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    pace = f"{args.hostile_mbit:g} Mbit/s each" if args.hostile_mbit else "unpaced"
    if args.burst:
        pace += f", each connection one {args.burst}-byte header and its answer"
    print(f"# bench/hostile_headers.py  {args.concurrency} paced participants offering {args.offered:.0f} labels/s, "
          f"rounds {args.rounds}; hostile clients {pace}; target label p99 <= {TARGET_P99_MS:.0f} ms; "
          f"load average at start {os.getloadavg()[0]:.1f}")
    with tempfile.TemporaryDirectory(prefix="clear-study-bench-") as tmp:
        tmp_dir = Path(tmp)
        prepare(tmp_dir / "data")
        trace_path = tmp_dir / "stalls.jsonl"
        env = {"DATA_DIR": str(tmp_dir / "data"), "ADMIN_TOKEN": secrets.token_urlsafe(24),
               "ENVIRONMENT": "development", STALL_TRACE_ENV: str(trace_path), **ONE_ADDRESS_CROWD}
        for name in ("DATABASE_URL", "MEDIA_DIR", "STUDY_FILE"):
            env[name] = ""
        with LiveServer(tmp_dir / "server.log", env) as server:
            print("          |    labels     |   all run ms   |  steady ms          |   server        |  "
                  "hostile clients      |")
            print("  hostile | labels errors |     p50    p99 |    p50    p99    max | ms/label stall | "
                  "conn/s cores  MiB/s |  load")
            # each run's participants are new ones (measure_crowd's worker IDs include the seed)
            seeds = iter(range(args.seed, args.seed + 10**6, 10))
            pairs: list[tuple[dict, dict]] = []
            for hostile in [0, *args.hostile]:
                r = run_once(server, args, hostile, next(seeds), trace_path)
                print_row(r)
                if args.trace:
                    print_stalls(r, read_trace(trace_path))
                if args.control and hostile:
                    print_row(run_once(server, args, 0, next(seeds), trace_path, burn_cores=r["attacker_cores"]))
                if args.paired and hostile:
                    alone = run_once(server, args, 0, next(seeds), trace_path)
                    print_row(alone)
                    pairs.append((r, alone))
            if pairs:
                print_pairs(pairs)
    return 0


def median_interval(values: list[float], level: float = 0.95) -> tuple[float, float, float]:
    """The median of ``values`` and a distribution-free interval for it: the order statistics
    x(k) and x(n+1-k) with the largest k for which P(Binomial(n, 1/2) < k) <= (1 - level)/2
    (the sign test's interval); the whole range when n is too small for one."""
    from scipy.stats import binom

    x = sorted(values)
    n = len(x)
    median = statistics.median(x)
    k = 0
    while k + 1 <= n // 2 and binom.cdf(k, n, 0.5) <= (1 - level) / 2:
        k += 1
    if k == 0:
        return median, x[0], x[-1]
    return median, x[k - 1], x[n - k]


def print_pairs(pairs: list[tuple[dict, dict]]) -> None:
    """The summary of ``--paired``: each pair is (the hostile run, the run with no attacker after it)."""
    n = len(pairs)
    for key, part in (("p99_ms", "whole-run"), ("steady_p99_ms", "steady")):
        hostile = [h[key] for h, _ in pairs]
        alone = [a[key] for _, a in pairs]
        median, low, high = median_interval([h - a for h, a in zip(hostile, alone)])
        print(f"# {n} pairs, {part} p99: <= {TARGET_P99_MS:.0f} ms in {sum(v <= TARGET_P99_MS for v in hostile)} of {n} "
              f"runs with the attacker, {sum(v <= TARGET_P99_MS for v in alone)} of {n} without (medians "
              f"{statistics.median(hostile):.1f} and {statistics.median(alone):.1f} ms); the attacker's effect "
              f"(hostile minus none, paired): median {median:+.1f} ms, 95% interval {low:+.1f} to {high:+.1f} ms")


if __name__ == "__main__":
    raise SystemExit(main())
