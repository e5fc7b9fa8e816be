#!/usr/bin/env python3
"""Side-by-side table of `mapswarm bench` runs and `scripts/torch-reference.py` runs made on
one machine in one session (docs/PERFORMANCE.md): each figure's median over the runs, and
mapswarm's ratio over the faster PyTorch, run by run (run i of each side), with the least.

    python3 scripts/bench-compare.py --bench bench-{1,2,3}.json \
        --eager torch-eager-{1,2,3}.json --compiled torch-compiled-{1,2,3}.json
"""

import argparse
import json
import statistics


def figures(report):
    """(name, value, higher is better) of every figure both sides measure."""
    out = []
    for n, v in report.get("eval_robot_steps_per_s", {}).items():
        out.append((f"eval robot-steps/s, N = {n}", v, True))
    if report.get("mission_n80_t15_ms"):
        out.append(("one mission N = 80, T = 15 (ms)", report["mission_n80_t15_ms"], False))
    if report.get("train_steps_per_s"):
        out.append(("training steps/s (N = 5, B = 64)", report["train_steps_per_s"], True))
    for fusion, by_n in report.get("train_robot_steps_per_s", {}).items():
        for n in sorted(by_n, key=int):
            out.append((f"training {fusion} robot-steps/s, N = {n}", by_n[n], True))
    return out


def load(paths):
    return [dict((name, (v, up)) for name, v, up in figures(json.load(open(p)))) for p in paths]


def speedup(ours, theirs, higher_is_better):
    return ours / theirs if higher_is_better else theirs / ours


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bench", nargs="+", required=True)
    ap.add_argument("--eager", nargs="+", required=True)
    ap.add_argument("--compiled", nargs="+", required=True)
    a = ap.parse_args()
    ours, eager, compiled = load(a.bench), load(a.eager), load(a.compiled)
    print("| figure | PyTorch eager | PyTorch compiled | mapswarm | ratio (median; least) |")
    print("|---|---|---|---|---|")
    for name, (_, up) in ours[0].items():
        if name not in eager[0] or name not in compiled[0]:
            continue
        runs = range(min(len(ours), len(eager), len(compiled)))
        ratios = []
        for i in runs:
            best = max if up else min
            faster = best(eager[i][name][0], compiled[i][name][0])
            ratios.append(speedup(ours[i][name][0], faster, up))
        med = lambda side: statistics.median(r[name][0] for r in side)  # noqa: E731
        fmt = lambda v: f"{v / 1000:.1f}k" if v >= 1000 else f"{v:.2f}"  # noqa: E731
        print(
            f"| {name} | {fmt(med(eager))} | {fmt(med(compiled))} | {fmt(med(ours))} | "
            f"{statistics.median(ratios):.2f}×; {min(ratios):.2f}× |"
        )


if __name__ == "__main__":
    main()
