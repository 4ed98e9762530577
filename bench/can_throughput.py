"""CAN edge throughput and latency.

Run: ``python bench/can_throughput.py [--log ../shared/real/comma2k19_rav4_seg40.log]``.

1. Decode rate of the real RAV4 log through the adapter (Toyota map, 10 Hz ticks; frames already in memory),
   against the log's recorded frame rate (aim: 100x or more), and against a straightforward loop that asks
   cantools to decode every frame (``db.decode_message``), measured in the same run.
2. Latency from a tick's last input frame (LMN_MOTION) to its LMN_ESTIMATE frame on python-can's virtual bus,
   service running (notifier thread, online identifier learning), median and p99, against the bare virtual-bus
   hop of a frame measured in the same run. Cycles are sent 20 ms apart so that no queue builds up.
"""

from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path

import can
import numpy as np

import online_lmn
from online_lmn.canbus.adapter import TickAdapter
from online_lmn.canbus.database import LMNCodec, load_dbc
from online_lmn.canbus.encode import drive_frames
from online_lmn.canbus.service import IdentifierService
from online_lmn.canbus.signal_map import load_signal_map
from online_lmn.studies import split_train_test

DEFAULT_LOG = Path(__file__).resolve().parents[1].parent / "shared" / "real" / "comma2k19_rav4_seg40.log"


def decode_rate(log: Path, repeat: int):
    with can.LogReader(str(log)) as reader:
        frames = list(reader)
    recorded = len(frames) / (frames[-1].timestamp - frames[0].timestamp)
    smap = load_signal_map("toyota_rav4")
    db = load_dbc(log.with_name("toyota_2017.dbc"), strict=False)
    best = float("inf")
    for _ in range(repeat):
        adapter = TickAdapter(smap, db, lambda t: None, codec=LMNCodec())
        t0 = time.perf_counter()
        for f in frames:
            adapter.on_message_received(f)
        best = min(best, time.perf_counter() - t0)
    naive = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for f in frames:
            try:
                db.decode_message(f.arbitration_id, f.data)
            except Exception:
                pass
        naive = min(naive, time.perf_counter() - t0)
    return len(frames), recorded, len(frames) / best, len(frames) / naive, adapter.stats


def latency(n_cycles: int):
    df = online_lmn.load_default_dataset()
    train, test = split_train_test(df)
    ident = online_lmn.VehicleIdentifier("extended").fit(train)
    codec = LMNCodec()
    frames = list(drive_frames(test, codec))
    kw = {"interface": "virtual", "channel": "bench-latency", "preserve_timestamps": True}
    est_id = codec.frame_id["LMN_ESTIMATE"]
    with can.Bus(**kw) as tx, can.Bus(**kw) as rx, can.Bus(**kw) as mon:
        service = IdentifierService(online_lmn.OnlineIdentifier(ident, min_excitation=0.0),
                                    load_signal_map("identity"), codec.db, LMNCodec(), bus=rx)
        th = threading.Thread(target=service.serve, args=(rx,), daemon=True)
        th.start()
        received = {}

        def watch():
            while len(received) < n_cycles:
                m = mon.recv(1.0)
                if m is None:
                    return
                if m.arbitration_id == est_id:
                    received[codec.decode("LMN_ESTIMATE", m.data)["COUNTER"], len(received)] = time.perf_counter()
        w = threading.Thread(target=watch, daemon=True)
        w.start()
        sent = []
        for k in range(n_cycles):
            cyc = frames[3 * (k % len(test)): 3 * (k % len(test)) + 3]
            for f in cyc:
                tx.send(f)
            sent.append(time.perf_counter())
            time.sleep(0.02)
        w.join(timeout=10)
        service.stop()
        th.join(timeout=10)
        got = sorted(received.items(), key=lambda kv: kv[0][1])
        lat = np.array([t - sent[i] for i, (_, t) in enumerate(got)]) * 1e6
        # the bare hop: one frame through the virtual bus to another end
        hop = []
        for k in range(n_cycles):
            t0 = time.perf_counter()
            tx.send(frames[0])
            while True:
                m = mon.recv(1.0)
                if m is None or m.arbitration_id == frames[0].arbitration_id:
                    break
            hop.append(time.perf_counter() - t0)
            rx_drain = rx.recv(0)  # keep the service's end empty
            del rx_drain
    return lat, np.array(hop) * 1e6


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", type=Path, default=DEFAULT_LOG)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--cycles", type=int, default=500)
    args = ap.parse_args(argv)
    if args.log.exists():
        n, recorded, rate, naive, stats = decode_rate(args.log, args.repeat)
        print(f"1. decode rate, {args.log.name}: {n} frames, recorded at {recorded:.0f} frames/s")
        print(f"   adapter (Toyota map, ticks): {rate:,.0f} frames/s = {rate / recorded:.0f}x the recorded rate")
        print(f"   plain cantools decode of every frame: {naive:,.0f} frames/s; adapter / plain = {rate / naive:.1f}x")
        print(f"   decoded {stats['decoded']}, unknown ids {stats['unknown']}, rejected "
              f"{sum(v for k, v in stats.items() if k.startswith('rejected_'))}, ticks {stats['ticks']}")
    else:
        print(f"1. skipped: no real log at {args.log}")
    lat, hop = latency(args.cycles)
    print(f"\n2. last input frame -> estimate frame, virtual bus, {len(lat)} cycles (microseconds)")
    print(f"   service: median {np.median(lat):.0f}, p99 {np.percentile(lat, 99):.0f}")
    print(f"   bare virtual-bus hop: median {np.median(hop):.0f}, p99 {np.percentile(hop, 99):.0f}; "
          f"service / hop (median) = {np.median(lat) / np.median(hop):.1f}x; tick budget 100,000")


if __name__ == "__main__":
    main()
