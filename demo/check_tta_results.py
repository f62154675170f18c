#!/usr/bin/env python3
"""Checks a demo/tta_cnn.py run's OUT directory (scripts/test.sh runs it after the --quick run).

    python3 demo/check_tta_results.py OUT [--min-clean 90]

It checks that the run did what it says, never that one teacher beats another: results.json
has the fixed schema with the ten teachers in order; every accuracy is a percentage; each row's
mean and std are those of its per-seed numbers, and each per-seed number the mean of that
seed's per-batch curve (recomputed here from the curves); the stream has at least 10
corruptions; each source model is accurate on its clean held-out split; every merged run's
codebook ended with as many entries as it was given (the steps, up to the capacity); the paired
differences are the differences of the per-seed numbers; the plot is a PNG.
"""

import argparse
import json
import math
import os
import sys

TEACHERS = ["source", "bn_adapt", "tent", "self_training", "ema", "recent", "random", "kmeans++", "leverage", "released"]
MERGED = ["recent", "random", "kmeans++", "leverage", "released"]


def close(a, b, tol=1e-6):
    return abs(a - b) <= tol * max(1.0, abs(a), abs(b))


def check(out: str, min_clean: float) -> list:
    errors = []

    def expect(ok, msg):
        if not ok:
            errors.append(msg)

    with open(os.path.join(out, "results.json")) as f:
        r = json.load(f)
    seeds = r["seeds"]
    expect(isinstance(seeds, list) and len(seeds) >= 1 and all(isinstance(s, int) for s in seeds), f"seeds: {seeds!r}")
    expect([row["teacher"] for row in r["rows"]] == TEACHERS, f"teachers: {[row['teacher'] for row in r['rows']]}")
    if errors:
        return errors  # the rest is looked up by teacher and seed
    expect(len(r["corruptions"]) >= 10, f"only {len(r['corruptions'])} corruptions")
    cfg = r["config"]
    steps = cfg["rounds"] * len(r["corruptions"]) * cfg["batches"]
    for row in r["rows"]:
        t, ps = row["teacher"], row["per_seed"]
        expect(len(ps) == len(seeds), f"{t}: {len(ps)} per-seed numbers for {len(seeds)} seeds")
        expect(all(0.0 <= v <= 100.0 for v in ps + [row["mean"]]), f"{t}: accuracy outside [0, 100]: {ps}")
        expect(close(row["mean"], sum(ps) / len(ps)), f"{t}: mean {row['mean']} is not the mean of {ps}")
        if len(ps) > 1:
            m = sum(ps) / len(ps)
            sd = math.sqrt(sum((v - m) ** 2 for v in ps) / (len(ps) - 1))
            expect(close(row["std"], sd), f"{t}: std {row['std']} is not the sample std of {ps} ({sd})")
        for s, v in zip(seeds, ps):
            curve = r["curves"][t][str(s)]
            expect(len(curve) == steps, f"{t} seed {s}: {len(curve)} batches, expected {steps}")
            expect(all(0.0 <= a <= 1.0 for a in curve), f"{t} seed {s}: a batch accuracy outside [0, 1]")
            expect(close(v, 100.0 * sum(curve) / len(curve)), f"{t} seed {s}: {v} is not the mean of its curve")
        src = {s: v for s, v in zip(seeds, r["rows"][0]["per_seed"])}
        d = r["paired"][t]["source"]["per_seed"]
        expect(all(close(x, v - src[s]) for x, v, s in zip(d, ps, seeds)), f"{t}: paired difference vs source is off")
        expect(set(r["per_corruption"][t]) == set(r["corruptions"]), f"{t}: per-corruption keys")
        expect(len(r["per_round"][t]) == cfg["rounds"], f"{t}: per-round length")
    for s in seeds:
        acc = r["clean_accuracy"][str(s)]
        expect(acc >= min_clean, f"seed {s}: source model's clean accuracy {acc:.1f}% < {min_clean}%")
    want_entries = min(steps, cfg["capacity"])
    variants = ["all"] + ([] if cfg.get("no_bn_variant") else ["bn"])
    for t in MERGED:
        for v in variants:
            for s in seeds:
                got = r["merged_entries"].get(f"{t}/{v}/{s}")
                expect(got == want_entries, f"{t}/{v} seed {s}: codebook ended with {got} entries, expected {want_entries}")
    with open(os.path.join(out, "tta_cnn.png"), "rb") as f:
        expect(f.read(8) == b"\x89PNG\r\n\x1a\n", "tta_cnn.png is not a PNG")
    return errors


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out")
    ap.add_argument("--min-clean", type=float, default=90.0, help="lowest clean accuracy of a source model, in %%")
    args = ap.parse_args()
    try:
        errors = check(args.out, args.min_clean)
    except (KeyError, TypeError, ValueError, OSError) as e:
        errors = [f"results unreadable or incomplete: {type(e).__name__}: {e}"]
    for e in errors:
        print("FAIL:", e)
    print(f"tta_cnn results: {'ok' if not errors else f'{len(errors)} problem(s)'} ({args.out}/results.json)")
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
