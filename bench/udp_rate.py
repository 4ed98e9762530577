"""How fast a drive can be replayed over ``udp_multicast`` to a ``serve`` in another process without losing frames.

Run: ``python bench/udp_rate.py [--rates 10,50,100,200,400,0]`` (as root: it needs a private network namespace, made
with ``unshare -n`` with loopback alone, so that nothing leaves the machine; about a minute).

For each rate, ``lmn-replay TEST.csv -i udp_multicast --rate R`` sends the default data's test part (750 cycles,
2,250 frames) to ``online-lmn serve`` in its own process (``tests/netns_helper.py`` runs the pair); the serve's stats
tell how many input frames arrived, how many were lost (alive-counter gaps), how many ticks were complete and after
how many the lag history started afresh (``gaps``: losses beyond what the counters tolerate).
Rate 0 is no pacing at all. The highest rate with nothing lost is the one to document.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import online_lmn
from online_lmn.studies import split_train_test

ROOT = Path(__file__).resolve().parents[1]
HELPER = ROOT / "tests" / "netns_helper.py"
NETNS = ("ip link set lo up && ip link set lo multicast on && ip route add 239.0.0.0/8 dev lo && exec \"$@\"")
CHANNEL = "239.74.163.7"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rates", default="10,50,100,200,400,0")
    args = ap.parse_args()
    if shutil.which("unshare") is None:
        print("needs unshare (util-linux) and root for a private network namespace", file=sys.stderr)
        return 2
    rates = [float(r) for r in args.rates.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        train, test = split_train_test(online_lmn.load_default_dataset())
        online_lmn.VehicleIdentifier("extended", training="one-step").fit(train).save(d / "model.json")
        online_lmn.write_drive_csv(test[list(online_lmn.schema.REQUIRED)], d / "test.csv")
        phases = []
        for k, rate in enumerate(rates):
            bus = ["-i", "udp_multicast", "-c", CHANNEL]
            phases.append({"serve": ["serve", "--model", str(d / "model.json"), *bus, "--record",
                                     str(d / f"est{k}.csv"), "--stats-json", str(d / f"stats{k}.json"), "-q"],
                           "replay": [str(d / "test.csv"), *bus, "--rate", f"{rate:g}", "-q"],
                           "record": str(d / f"est{k}.csv"), "expect_ticks": len(test)})
        (d / "spec.json").write_text(json.dumps({"phases": phases}))
        subprocess.run(["unshare", "-n", "bash", "-c", NETNS, "_", sys.executable, str(HELPER), str(d / "spec.json"),
                        str(d / "result.json")], check=True, timeout=900, cwd=str(ROOT))
        results = json.loads((d / "result.json").read_text())
        print(f"{'rate':>6} {'sent':>6} {'arrived':>8} {'lost':>6} {'ticks':>6} {'incomplete':>10} {'gaps':>5}   "
              f"(of {3 * len(test)} frames, {len(test)} cycles)")
        best = None
        for k, (rate, res) in enumerate(zip(rates, results)):
            st = json.loads((d / f"stats{k}.json").read_text())
            sent = json.loads(res["replay_stdout"])["frames_sent"] if res.get("replay_stdout") else 0
            arrived = st["frames"]["decoded"] + sum(st["frames"]["rejected"].values())
            lost = 3 * len(test) - arrived
            print(f"{rate:>6g} {sent:>6} {arrived:>8} {lost:>6} {st['ticks_processed']:>6} "
                  f"{st['ticks']['incomplete_cycles']:>10} {st['ticks'].get('gaps', 0):>5}")
            if lost == 0 and st["ticks"]["incomplete_cycles"] == 0 and rate > 0:
                best = rate if best is None else max(best, rate)
        print(f"\nhighest rate with nothing lost: {best:g}x real time" if best else "\nframes lost at every rate")
    return 0


if __name__ == "__main__":
    sys.exit(main())
