#!/usr/bin/env python3
"""The adaptation step's pattern: push a checkpoint, then at once merge the newest 5; binaries
side by side.

    target/test-venv/bin/python bench/first_merge.py --bins OLD[,NEW...] [--mib 64] [--steps 5]
        [--rounds 2]

For each round and each binary in turn: a fresh server (merge cache off, so that a repeat is
computed again) on a fresh data directory and a codebook keeping 8 entries (eviction
`oldest`), 4 entries pushed, then --steps steps of: half a second of pause, a push of a new
checkpoint (F32, 4 tensors of --mib / 4 MiB of random normal values, a seed per file: every
chunk is new), `GET .../merged?k=5` three times (the first right after the push, then two
repeats), each to /dev/null with curl, and `cat` of the 5 newest checkpoint files to
/dev/null (best of 3; the files are in the page cache, as they are for the merge's repeats).
Printed per step and as medians over the steps: the wall clock and the server's CPU (user +
system from /proc/PID/stat, in ticks of 10 ms, over the request; the first merge's includes
the push's read-back, which runs on a thread of its own meanwhile) of the push, the first
merge and the first repeat, and each merge "of cat" (cat's seconds over the merge's). The
files are made once under --work and reused.

Needs numpy, requests and safetensors (the test venv has them) and curl.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np
from safetensors.numpy import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from merge_cache_admission import cpu_seconds, start_server  # noqa: E402  (the servers of the merge benches)


def checkpoints(work: str, mib: int, n: int) -> list[str]:
    """n checkpoint files of `mib` MiB under `work`, made once."""
    os.makedirs(work, exist_ok=True)
    files = [os.path.join(work, f"ck{mib}-{i}.safetensors") for i in range(n)]
    per = mib * 2**20 // 16
    for i, f in enumerate(files):
        if not os.path.exists(f):
            rng = np.random.default_rng(i)
            save_file({f"t{j}": rng.standard_normal(per, dtype=np.float32) for j in range(4)}, f)
    return files


def timed(pid: int, *curl_args: str) -> tuple[float, float]:
    """curl's wall seconds and the server's CPU seconds over it."""
    c0, t = cpu_seconds(pid), time.perf_counter()
    subprocess.run(["curl", "-sSf", "-o", "/dev/null", *curl_args], check=True)
    return time.perf_counter() - t, cpu_seconds(pid) - c0


def cat(files: list[str]) -> float:
    t = time.perf_counter()
    subprocess.run(["cat", *files], stdout=subprocess.DEVNULL, check=True)
    return time.perf_counter() - t


def run(binary: str, files: list[str], steps: int) -> list[dict]:
    data = tempfile.mkdtemp(prefix="first-merge-")
    env = dict(os.environ, CODEMERGE_MERGE_CACHE_BYTES="0")
    server, port = start_server(binary, data, env)
    url = f"http://127.0.0.1:{port}/v1/codebooks/b"
    rows = []
    try:
        config = {"fingerprint_dim": 4, "capacity": 8, "eviction": "oldest"}
        subprocess.run(["curl", "-sSf", "-o", "/dev/null", "-X", "PUT", url, "-H",
                        "content-type: application/json", "-d", json.dumps(config)], check=True)

        def push(i: int) -> tuple[float, float]:
            fp = json.dumps([float(i + 1), 1.0, 0.5, 0.25])
            return timed(server.pid, "-X", "POST", f"{url}/entries", "-F", f"fingerprint={fp}",
                         "-F", f"checkpoint=@{files[i]}")

        for i in range(4):
            push(i)
        for i in range(4, 4 + steps):
            time.sleep(0.5)
            up = push(i)
            merges = [timed(server.pid, f"{url}/merged?k=5") for _ in range(3)]
            c = min(cat(files[i - 4:i + 1]) for _ in range(3))
            rows.append({"push": up, "first": merges[0], "repeat": merges[1], "cat": c})
            print(f"  step {i - 4}: push {up[0] * 1e3:.0f} ms (cpu {up[1] * 1e3:.0f}); merges "
                  + " ".join(f"{w * 1e3:.0f}/{cpu * 1e3:.0f}" for w, cpu in merges)
                  + f" ms wall/cpu; cat {c * 1e3:.1f} ms", flush=True)
    finally:
        server.terminate()
        server.wait()
        subprocess.run(["rm", "-rf", data])
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bins", required=True, help="comma-separated server binaries")
    ap.add_argument("--mib", type=int, default=64)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--work", default=os.path.join(tempfile.gettempdir(), "codemerge-first-merge"))
    a = ap.parse_args()
    files = checkpoints(a.work, a.mib, 4 + a.steps)
    print("| round | binary | push: wall / CPU | first merge: wall / CPU | of cat "
          "| repeat: wall / CPU | of cat | cat | load |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in range(a.rounds):
        for binary in a.bins.split(","):
            print(f"{binary}, round {r}:", file=sys.stderr)
            rows = run(binary, files, a.steps)
            med = lambda key, i: statistics.median(row[key][i] for row in rows)  # noqa: E731
            c = statistics.median(row["cat"] for row in rows)
            ms = lambda key: f"{med(key, 0) * 1e3:.0f} / {med(key, 1) * 1e3:.0f} ms"  # noqa: E731
            print(f"| {r} | {os.path.basename(binary)} | {ms('push')} | {ms('first')} "
                  f"| {c / med('first', 0):.2f} | {ms('repeat')} | {c / med('repeat', 0):.2f} "
                  f"| {c * 1e3:.1f} ms | {os.getloadavg()[0]:.1f} |", flush=True)


if __name__ == "__main__":
    main()
