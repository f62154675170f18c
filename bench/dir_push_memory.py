#!/usr/bin/env python3
"""The server's peak resident memory while a checkpoint directory is pushed, against a push of
one file of the same size in the same run:

    python3 bench/dir_push_memory.py BIN [--gib 1] [--shards 4] [--side-mib 64]

BIN is the codemerge binary (server and CLI; a release build). A fresh server gets `codemerge
push` of one safetensors file of `--gib` GiB of F32 tensors, then (the codebook deleted and made
again, so the disk holds one copy) of a `save_pretrained`-like directory of the same size: that
many shards, their index, a config and a tokenizer.json of `--side-mib` MiB. For each push: the
seconds and the server's peak RSS (VmHWM after resetting it through /proc/PID/clear_refs, which
needs root; else sampled every 20 ms). Nothing is asserted; the numbers go to
docs/PERFORMANCE.md. Uses about 2.2x `--gib` of disk at its peak, in a temporary folder.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from vs_mergekit import peak_rss_during, start_server  # noqa: E402


def write_safetensors(path: str, tensors: dict, rng) -> None:
    """F32 tensors of the given element counts, random, written by hand (no whole dict in memory)."""
    header, at = {"__metadata__": {"format": "pt"}}, 0
    for name, n in tensors.items():
        header[name] = {"dtype": "F32", "shape": [n], "data_offsets": [at, at + 4 * n]}
        at += 4 * n
    h = json.dumps(header).encode()
    h += b" " * (-len(h) % 8)
    with open(path, "wb") as f:
        f.write(len(h).to_bytes(8, "little") + h)
        for n in tensors.values():
            for start in range(0, n, 1 << 24):
                f.write(rng.standard_normal(min(1 << 24, n - start), dtype=np.float32).tobytes())


def write_dir(d: str, names_sizes: dict, shards: int, side_mib: int, rng) -> None:
    os.makedirs(d)
    names = list(names_sizes)
    per = -(-len(names) // shards)
    weight_map = {}
    for i in range(shards):
        part = {n: names_sizes[n] for n in names[i * per : (i + 1) * per]}
        file = f"model-{i + 1:05d}-of-{shards:05d}.safetensors"
        write_safetensors(os.path.join(d, file), part, rng)
        weight_map.update({n: file for n in part})
    total = 4 * sum(names_sizes.values())
    with open(os.path.join(d, "model.safetensors.index.json"), "w") as f:
        json.dump({"metadata": {"total_size": total}, "weight_map": weight_map}, f)
    with open(os.path.join(d, "config.json"), "w") as f:
        json.dump({"model_type": "bench"}, f)
    with open(os.path.join(d, "tokenizer.json"), "wb") as f:
        f.write(rng.integers(0, 256, side_mib << 20, dtype=np.uint8).tobytes())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("binary")
    ap.add_argument("--gib", type=float, default=1.0)
    ap.add_argument("--shards", type=int, default=4)
    ap.add_argument("--side-mib", type=int, default=64)
    a = ap.parse_args()
    tensors = 16
    per = int(a.gib * (1 << 30)) // 4 // tensors
    names_sizes = {f"layers.{i}.weight": per for i in range(tensors)}
    rng = np.random.default_rng(0)
    work = tempfile.mkdtemp(prefix="cm-dir-rss-")
    proc, url = start_server(a.binary, os.path.join(work, "data"))
    env = dict(os.environ, CODEMERGE_URL=url, NO_PROXY="*")
    env.pop("CODEMERGE_TOKEN", None)

    def cli(*args):
        subprocess.run([a.binary, *args], env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    try:
        results = []
        for label in ("one file", f"a directory: {a.shards} shards, index, config, {a.side_mib} MiB tokenizer"):
            cli("create", "bench", "--fingerprint-dim", "3")
            if label == "one file":
                path = os.path.join(work, "model.safetensors")
                write_safetensors(path, names_sizes, rng)
            else:
                path = os.path.join(work, "model-dir")
                write_dir(path, names_sizes, a.shards, a.side_mib, rng)
            size = sum(os.path.getsize(os.path.join(r, f)) for r, _, fs in os.walk(path) for f in fs) if os.path.isdir(path) else os.path.getsize(path)
            secs, peak, cpu = peak_rss_during(proc.pid, lambda: cli("push", "bench", path, "--fingerprint", "1,0,0"))
            results.append((label, size, secs, peak))
            print(f"{label}: {size / (1 << 20):.0f} MiB pushed in {secs:.2f} s ({size / secs / (1 << 30):.2f} GiB/s), server peak RSS {peak / (1 << 20):.0f} MiB, server CPU {cpu:.1f} s", flush=True)
            cli("rm", "bench", "--yes")
            shutil.rmtree(path) if os.path.isdir(path) else os.remove(path)
            time.sleep(1)
    finally:
        proc.terminate()
        proc.wait()
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
