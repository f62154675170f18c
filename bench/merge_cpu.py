#!/usr/bin/env python3
"""Server CPU seconds per merge, binaries side by side: the A/B of a kernel change.

    target/test-venv/bin/python bench/merge_cpu.py --bins OLD,NEW [--mib 64] [--rounds 3]
        [--repeats 5] [--only WORD,...] [--window SECONDS]

For each round and each binary in turn: a fresh server (merge cache off) on a fresh data
directory, a base and 6 entries of --mib MiB F32 each (4 tensors of rows of 1,024, for the
per-row methods; entry = base + 1e-3 N(0, 1), the same seeded data for every binary), then --repeats merges of 5 per method through
POST .../merge with the default selection (the top 5 by leverage, weighted by their scores;
the same 5 for every binary, as the fingerprints are seeded), each read to the end. A merge's cost is the server's user + system
CPU time over the request (/proc/PID/stat): on a shared machine it moves less than the wall
clock, which is printed beside it. The output's SHA-256 is taken too, and the script exits 1
if two binaries (or two repeats) give different bytes for one method: a kernel change that
is meant to keep the bytes is checked here at full size.

With --window W the servers run with --verify-window-seconds W and every merge waits W + 0.5 s
first, so that each one re-checks all its inputs (the cost of a merge whose inputs were last
read more than a window ago); without it every merge after the first finds them checked.

Needs numpy, requests and safetensors (the test venv has them).
"""
import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np
import requests
from safetensors.numpy import save

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from merge_cache_admission import cpu_seconds, start_server  # noqa: E402  (the servers of the merge benches)

METHODS = [
    ("sign_consistent", {}),
    ("ties density 1", {"method": "ties"}),
    ("ties density 0.5", {"method": "ties", "density": 0.5}),
    ("task_arithmetic", {"method": "task_arithmetic"}),
    ("task_arithmetic normalize", {"method": "task_arithmetic", "normalize": True}),
    ("dare_ties density 1", {"method": "dare_ties", "density": 1.0}),
    ("dare_linear density 0.3", {"method": "dare_linear", "density": 0.3, "seed": 1}),
    ("model_stock", {"method": "model_stock"}),
    ("karcher", {"method": "karcher"}),
    ("model_stock filter_wise", {"method": "model_stock", "filter_wise": True}),
    ("nuslerp per row", {"method": "nuslerp", "k": 2, "nuslerp_flatten": False}),
    ("nuslerp per column", {"method": "nuslerp", "k": 2, "nuslerp_flatten": False,
                            "nuslerp_row_wise": True}),
]


def session(binary, mib, methods, repeats, work, window=None):
    """{method: [(cpu s, wall s, sha256)]} for one server of `binary`."""
    data = tempfile.mkdtemp(dir=work)
    env = dict(os.environ, CODEMERGE_MERGE_CACHE_BYTES="0")
    if window is not None:
        env["CODEMERGE_VERIFY_WINDOW_SECONDS"] = str(window)
    p, port = start_server(binary, data, env)
    url = f"http://127.0.0.1:{port}/v1/codebooks/b"
    try:
        requests.put(url, json={"fingerprint_dim": 8}).raise_for_status()
        rng = np.random.default_rng(0)
        n = mib * 2**20 // 16
        base = {f"t{j}": rng.standard_normal(n).astype(np.float32).reshape(-1, 1024) for j in range(4)}
        requests.put(f"{url}/base", data=save(base)).raise_for_status()
        for _ in range(6):
            ck = save({k: v + 1e-3 * rng.standard_normal(v.shape).astype(np.float32) for k, v in base.items()})
            fp = json.dumps(rng.standard_normal(8).tolist())
            requests.post(f"{url}/entries", files={"checkpoint": ("c.safetensors", ck)},
                          data={"fingerprint": fp}).raise_for_status()
        time.sleep(2)  # the uploads' background work settles
        out = {}
        for name, body in methods:
            for _ in range(repeats):
                if window is not None:
                    time.sleep(window + 0.5)
                c0, t0, h = cpu_seconds(p.pid), time.time(), hashlib.sha256()
                r = requests.post(f"{url}/merge", json={"k": 5, **body}, stream=True)
                r.raise_for_status()
                for part in r.iter_content(1 << 20):
                    h.update(part)
                out.setdefault(name, []).append((cpu_seconds(p.pid) - c0, time.time() - t0, h.hexdigest()))
        return out
    finally:
        p.kill()
        p.wait()
        subprocess.run(["rm", "-rf", data])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bins", required=True, help="comma-separated server binaries")
    ap.add_argument("--mib", type=int, default=64, help="MiB per checkpoint")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--only", default=None, help="methods whose name contains one of these words")
    ap.add_argument("--work", default=None, help="scratch directory (default: the system's)")
    ap.add_argument("--window", type=int, default=None,
                    help="the servers' --verify-window-seconds; each merge waits past it first")
    args = ap.parse_args()
    bins = args.bins.split(",")
    words = args.only.split(",") if args.only else None
    methods = [m for m in METHODS if not words or any(w in m[0] for w in words)]
    runs = {b: {} for b in bins}
    for rnd in range(args.rounds):
        for b in bins:
            load = os.getloadavg()[0]
            got = session(b, args.mib, methods, args.repeats, args.work, args.window)
            for name, xs in got.items():
                runs[b].setdefault(name, []).extend(xs)
            medians = {name: round(statistics.median(c for c, _, _ in xs), 3) for name, xs in got.items()}
            print(f"round {rnd} {b} (load {load:.1f}): cpu s {medians}", flush=True)
    same = True
    print(f"\nmedians over {args.rounds} x {args.repeats} merges of 5 (top by leverage) of 6 x {args.mib} MiB F32:")
    for name, _ in methods:
        cells, digests = [], set()
        for b in bins:
            xs = runs[b][name]
            digests.update(d for _, _, d in xs)
            cells.append(f"{os.path.basename(b)} cpu {statistics.median(c for c, _, _ in xs):.3f} s"
                         f" wall {statistics.median(w for _, w, _ in xs):.3f} s")
        same &= len(digests) == 1
        print(f"  {name:<26} " + " | ".join(cells) + ("" if len(digests) == 1 else "  OUTPUTS DIFFER"))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
