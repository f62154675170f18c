#!/usr/bin/env python3
"""The merge cache's admission: wall and server CPU seconds of merges of the newest K.

Usage: python bench/merge_cache_admission.py BIN [--mib 64] [--cache-bytes N]

Starts BIN on a fresh data directory, pushes 6 F32 checkpoints of `--mib` MiB (four tensors of
random normal values, every chunk new) into one codebook, then asks `GET .../merged?k=5` three
times and `?k=4` three times, reading each answer to its end. Prints (k, wall s, server CPU s)
for each, the CPU from /proc/PID/stat before and after, and then the rate of `cat` of all the
stored chunk files to /dev/null (best of 3, from the page cache) beside the first merges' rate
of input (K x MiB over the wall time): `cat` is the floor the merge ratios are taken against.
`--cache-bytes` sets CODEMERGE_MERGE_CACHE_BYTES (0: no merge cache). Needs numpy, requests and safetensors (the
test venv). Nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import tempfile
import time

import numpy as np
import requests
from safetensors.numpy import save


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cpu_seconds(pid: int) -> float:
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def start_server(binary: str, data: str, env: dict) -> tuple[subprocess.Popen, int]:
    """A server of `binary` on `data` and a free loopback port, once it answers /healthz."""
    port = free_port()
    server = subprocess.Popen(
        [binary, "serve", "--listen", f"127.0.0.1:{port}", "--data-dir", data],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    for _ in range(100):
        try:
            requests.get(f"http://127.0.0.1:{port}/healthz")
            break
        except requests.ConnectionError:
            time.sleep(0.1)
    return server, port


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("bin")
    ap.add_argument("--mib", type=int, default=64)
    ap.add_argument("--cache-bytes", type=int)
    a = ap.parse_args()
    env = dict(os.environ)
    if a.cache_bytes is not None:
        env["CODEMERGE_MERGE_CACHE_BYTES"] = str(a.cache_bytes)
    data = tempfile.mkdtemp()
    server, port = start_server(a.bin, data, env)
    url = f"http://127.0.0.1:{port}/v1/codebooks/b"
    try:
        requests.put(url, json={"fingerprint_dim": 8}).raise_for_status()
        rng = np.random.default_rng(0)
        n = a.mib * 2**20 // 16
        for _ in range(6):
            ckpt = save({f"t{j}": rng.standard_normal(n).astype(np.float32) for j in range(4)})
            fp = json.dumps(rng.standard_normal(8).tolist())
            r = requests.post(f"{url}/entries", files={"checkpoint": ("c.safetensors", ckpt)},
                              data={"fingerprint": fp})
            r.raise_for_status()
        time.sleep(3)  # the uploads' read-back checks end
        out = []
        for k in (5, 5, 5, 4, 4, 4):
            c0, t0 = cpu_seconds(server.pid), time.time()
            r = requests.get(f"{url}/merged?k={k}", stream=True)
            r.raise_for_status()
            for _ in r.iter_content(1 << 20):
                pass
            out.append((k, round(time.time() - t0, 3), round(cpu_seconds(server.pid) - c0, 3)))
        print(os.path.basename(a.bin), f"{a.mib} MiB", "cache", a.cache_bytes, out)
        files = [os.path.join(d, f) for d, _, fs in os.walk(os.path.join(data, "chunks")) for f in fs]
        size = sum(os.path.getsize(f) for f in files)
        cat = []
        for _ in range(3):
            t0 = time.time()
            subprocess.run(["cat", *files], stdout=subprocess.DEVNULL, check=True)
            cat.append(time.time() - t0)
        cat_rate = size / min(cat) / 2**20
        first = [k * a.mib / w for k, w, _ in (out[0], out[3])]
        print(f"  cat {cat_rate:.0f} MiB/s of {size / 2**20:.0f} MiB; first merges "
              + ", ".join(f"{r:.0f} MiB/s ({r / cat_rate:.2f} of cat)" for r in first))
    finally:
        server.kill()
        server.wait()
        shutil.rmtree(data, ignore_errors=True)


if __name__ == "__main__":
    main()
