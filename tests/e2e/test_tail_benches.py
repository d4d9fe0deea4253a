"""Tiny-budget smoke tests of bench/server.py --trace (the label tail's stalls) and bench/wal.py."""

from __future__ import annotations

import re

from bench import server, wal


def test_server_bench_lists_the_steady_tail_and_the_traced_server_events(capsys):
    assert server.main(["--concurrency", "4", "--rounds", "1", "--modes", "paced", "--offered", "40",
                        "--no-render", "--trace"]) == 0
    out = capsys.readouterr().out
    tail = re.search(r"steady tail: p99\.9 ([\d.]+) ms, max ([\d.]+) ms, (\d+) labels > 50 ms in (\d+) bursts", out)
    assert tail, out
    assert float(tail[1]) <= float(tail[2])
    # the server's own events, traced: its WAL checkpoints and the session transactions
    assert "trace checkpoint_passive:" in out and "trace session_sql:" in out, out


def test_wal_bench_reports_the_bound_and_the_size_after_a_pause(capsys):
    # the server's default bound: the file stays within it plus one interval's writes (up to ~9 MB here),
    # so within twice the bound (exit 0); a smaller bound is not, at this machine's 35 MB/s of log
    assert wal.main(["--seconds", "3", "--concurrency", "4"]) == 0
    out = capsys.readouterr().out
    assert "bound WAL_BOUND_MB=16" in out and "MB 1 s after the writes stopped" in out, out
