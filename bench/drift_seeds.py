"""How robust the drift claim is: the demo's drift study (fit before the friction drop, run across it) over several
simulated drives, both regressor presets.

Run: ``python bench/drift_seeds.py [--seeds 0,1,2,3,4]``. Prints online / offline RMSE before and after the drop
per seed and output; the bar (online_lmn.studies.ACCEPTANCE) is <= 0.75 after the drop for ay and yaw_rate, <= 1.05
before for all.
"""

from __future__ import annotations

import argparse

from online_lmn.studies import ACCEPTANCE, DRIFT_SETTINGS, drift_study


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2,3,4")
    ap.add_argument("--samples", type=int, default=DRIFT_SETTINGS["n_samples"])
    args = ap.parse_args(argv)
    print(f"simulate({args.samples}, seed, 'drift'); online/offline RMSE ratio; demo seed {DRIFT_SETTINGS['seed']}")
    print("'offline ay after/before': how much the drop hurts the offline network's ay at all on that drive")
    print(f"{'preset':<9} {'seed':>4} | {'before vx':>9} {'ay':>6} {'yaw':>6} | {'after vx':>8} {'ay':>6} {'yaw':>6} | "
          f"{'offline ay after/before':>23} | bar")
    for preset in ("paper", "extended"):
        passed = 0
        seeds = [int(s) for s in args.seeds.split(",")]
        for seed in seeds:
            study = drift_study(preset, n_samples=args.samples, seed=seed)
            r, sc = study["ratios"], study["scores"]
            b, a = r["before"], r["after"]
            hurt = sc["after"]["offline"]["ay"]["rmse"] / sc["before"]["offline"]["ay"]["rmse"]
            ok = (max(a["ay"], a["yaw_rate"]) <= ACCEPTANCE["drift_after"]
                  and max(b.values()) <= ACCEPTANCE["drift_before"])
            passed += ok
            print(f"{preset:<9} {seed:>4} | {b['vx']:>9.3f} {b['ay']:>6.3f} {b['yaw_rate']:>6.3f} | "
                  f"{a['vx']:>8.3f} {a['ay']:>6.3f} {a['yaw_rate']:>6.3f} | {hurt:>23.2f} | "
                  f"{'met' if ok else 'missed'}")
        print(f"{preset}: bar met on {passed} of {len(seeds)} drives")


if __name__ == "__main__":
    main()
