"""Haptic UDP round trip on loopback at 1 kHz (protocol v1, docs/haptics-protocol.md).

A RealtimeLoop at 1 kHz over the small reduced block of tests/realtime_model.py serves UDP on
127.0.0.1; a ``viscera.haptics.HapticClient`` sends poses at 1 kHz for 3 s (pressing in, then
holding) and times every reply. Reports the median over 3 runs of: round-trip latency median,
p99, p99.9, max, loss and the client's achieved send rate. Table to stdout, JSON to ``--out``
(default benchmarks/results/haptics_latency.json).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "tests"))
from realtime_model import build_runtime, probe_above_centre  # noqa: E402

from viscera.haptics import HapticClient  # noqa: E402
from viscera.realtime import RealtimeLoop  # noqa: E402

OUT = pathlib.Path(__file__).resolve().parent / "results" / "haptics_latency.json"
KEYS = ("rtt_median_s", "rtt_p99_s", "rtt_p999_s", "rtt_max_s", "loss", "lost", "send_rate_hz", "late_sends")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=pathlib.Path, default=OUT, metavar="PATH",
                    help="results JSON [path] (default: benchmarks/results/haptics_latency.json)")
    out: pathlib.Path = ap.parse_args().out
    runtime = build_runtime()
    runs = []
    with RealtimeLoop(runtime, rate_hz=1000.0, udp_bind="127.0.0.1:0", log_overruns=False) as loop:
        for _ in range(3):
            with HapticClient(loop.udp_address) as client:
                r = client.run_fixed_rate(1000.0, 3.0, lambda t: probe_above_centre(min(t, 1.0) * 3e-3))
            runs.append({k: float(r[k]) for k in KEYS} | {"sent": r["sent"], "received": r["received"]})
        udp = loop.stats()["udp"]
        loop_stats = {k: v for k, v in loop.stats().items() if k != "udp"}
    med = {k: float(np.median([r[k] for r in runs])) for k in KEYS}
    print(f"{'':>14} {'median':>9} {'p99':>9} {'p99.9':>9} {'max':>9}   loss   send Hz")
    for i, r in enumerate(runs + [med]):
        label = f"run {i + 1}" if i < len(runs) else "median of 3"
        print(f"{label:>14} {r['rtt_median_s']*1e6:>7.0f}us {r['rtt_p99_s']*1e6:>7.0f}us {r['rtt_p999_s']*1e6:>7.0f}us "
              f"{r['rtt_max_s']*1e6:>7.0f}us {r['loss']*100:>6.2f}% {r['send_rate_hz']:>8.1f}")
    print(f"server counters: {udp}")
    print(f"loop: {loop_stats['rate_hz']:.1f} Hz, {loop_stats['deadline_misses']} misses, SCHED_FIFO {loop_stats['realtime_priority']}; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"runs": runs, "median_of_3": med, "server": udp, "loop": loop_stats,
                               "load_avg": os.getloadavg()}, indent=2))


if __name__ == "__main__":
    main()
