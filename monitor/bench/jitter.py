"""``uavmon bench jitter``: how long this machine stops a busy process it did not ask to stop.

Each of ``--processes`` processes spins on the clock for ``--duration`` seconds, doing
nothing else, and counts the gaps between two readings: a gap is time the process was not
running (preempted by the kernel or, on a virtual machine, by the hypervisor, whose stolen
time a guest often books as the process's own). No receipt-to-publish latency on this host
can be shorter than these gaps, whatever the service does: run it with one process per core
to see the floor under ``bench service``'s p99 at full load.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import time

from . import write_rows

GAPS_MS = (5, 20, 50)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--processes", type=int, nargs="+", default=[1, 2], metavar="N",
                   help="busy processes at once, one row each (default: 1 2)")
    p.add_argument("--duration", type=float, default=20.0, metavar="S")
    p.add_argument("--out", default="bench-jitter.json", metavar="FILE")


def _spin(duration_s: float) -> list[float]:
    """Gaps (s) over 1 ms between successive clock readings of one busy loop."""
    clock = time.perf_counter
    gaps, last = [], clock()
    end = last + duration_s
    while last < end:
        now = clock()
        if now - last > 1e-3:
            gaps.append(now - last)
        last = now
    return gaps


def run(args: argparse.Namespace) -> int:
    rows = []
    for n in args.processes:
        with concurrent.futures.ProcessPoolExecutor(n) as pool:
            per_process = list(pool.map(_spin, [args.duration] * n))
        gaps = [g for p in per_process for g in p]
        minutes = n * args.duration / 60.0
        row = {"processes": n, "duration_s": args.duration,
               "longest_gap_ms": 1e3 * max(gaps, default=0.0),
               "stopped_share": sum(gaps) / (n * args.duration)}
        for ms in GAPS_MS:
            row[f"gaps_over_{ms}_ms_per_min"] = sum(g > ms / 1e3 for g in gaps) / minutes
        rows.append(row)
        print(f"{n} busy process(es): gaps per minute over " + ", ".join(
            f"{ms} ms {row[f'gaps_over_{ms}_ms_per_min']:.1f}" for ms in GAPS_MS)
            + f"; longest {row['longest_gap_ms']:.1f} ms; stopped {100 * row['stopped_share']:.2f} % of the time",
            flush=True)
    write_rows(args.out, rows)
    return 0
