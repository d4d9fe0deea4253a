"""Tiny-budget smoke tests of bench/server.py --trace (the label tail's stalls), bench/wal.py and bench/hostile_headers.py --paired."""

from __future__ import annotations

import re

from bench import hostile_headers, server, wal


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


def test_hostile_bench_pairs_each_hostile_run_with_a_run_without_an_attacker(capsys):
    assert hostile_headers.main(["--concurrency", "4", "--rounds", "1", "--offered", "40", "--hostile", "1", "1",
                                 "--paired"]) == 0
    out = capsys.readouterr().out
    rows = [line.split("|")[0].strip() for line in out.splitlines() if re.match(r"^ +\d+ \|", line)]
    assert rows == ["0", "1", "0", "1", "0"], out  # the baseline, then each hostile run and its pair
    for part in ("whole-run", "steady"):
        summary = re.search(rf"# 2 pairs, {part} p99: <= 50 ms in (\d) of 2 runs with the attacker, (\d) of 2 without "
                            r".* median ([-+][\d.]+) ms, 95% interval ([-+][\d.]+) to ([-+][\d.]+) ms", out)
        assert summary, out
        assert float(summary[4]) <= float(summary[3]) <= float(summary[5])


def test_the_pairs_median_interval_is_the_sign_tests():
    # n = 30: the 95% interval is x(10) to x(21) (coverage 1 - 2 P(B <= 9) = 0.957)
    assert hostile_headers.median_interval([float(v) for v in range(30)]) == (14.5, 9.0, 20.0)
    # too few values for a 95% interval: the whole range
    assert hostile_headers.median_interval([3.0, 1.0, 2.0]) == (2.0, 1.0, 3.0)
    # the order of the values does not matter; an even count takes the middle two's mean
    assert hostile_headers.median_interval([4.0, 1.0, 3.0, 2.0])[0] == 2.5
