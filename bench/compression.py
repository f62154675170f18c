#!/usr/bin/env python3
"""Compression of adaptation trajectories (issue 14): stored bytes against logical, and what it
costs uploads, merges and downloads, as ratios measured in one run.

    python3 bench/compression.py --bin target/release/codemerge [--mib 16] [--steps 40]
        [--rels 1e-7,1e-5,1e-3] [--dtypes F32,BF16] [--speed-mib 64] [--torch]

Needs numpy, requests and zstandard (`pip install numpy requests zstandard`); `--torch` also
needs torch (the venv `scripts/venv.sh` builds for the client's torch tests). Builds nothing.

What it measures:
  ratio : a base and `--steps` checkpoints, each weight moved by `rel` of itself per step
          (multiplicative Gaussian noise, a random walk), pushed as full checkpoints into a
          codebook with that base; stored bytes (`stats`) over logical bytes. Beside it, on
          the same bytes cut into the same 4 MiB chunks: plain zstd, byte planes + zstd with no
          reference, XOR against the previous checkpoint + zstd (the BitX recipe), and
          codemerge's own transform against the previous checkpoint with no depth limit.
  torch : the same for a small CNN's SGD trajectory (real gradients on random data).
  speed : at `--speed-mib`, a server storing compressed chunks against one started with
          `--compress none`: upload of each step (against `dd bs=4M conv=fsync` of the file),
          a merge of the newest 5 (`GET .../merged?k=5` with the merge cache off, against `cat`
          of their files) and a download of the newest entry, five times each (the first and
          the median), and the server's peak RSS (VmHWM) over all of it.
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
import requests
import zstandard

CHUNK = 4 << 20


def start_server(binary, data_dir, extra=()):
    p = subprocess.Popen([binary, "serve", "--listen", "127.0.0.1:0", "--data-dir", data_dir, *extra],
                         stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    for line in p.stderr:
        if "listen=" in line:
            addr = line.split("listen=")[1].split()[0]
            threading.Thread(target=lambda: [None for _ in p.stderr], daemon=True).start()
            return p, f"http://{addr}"
    raise SystemExit("server did not start")


def safetensors_bytes(tensors):
    """{name: (dtype, array)} -> file bytes, tensors in the given order."""
    header, off, data = {}, 0, []
    for name, (dtype, arr) in tensors.items():
        b = arr.tobytes()
        header[name] = {"dtype": dtype, "shape": list(arr.shape), "data_offsets": [off, off + len(b)]}
        off += len(b)
        data.append(b)
    h = json.dumps(header).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    return len(h).to_bytes(8, "little") + h + b"".join(data)


def to_bf16(x):
    u = x.astype(np.float32).view(np.uint32).astype(np.uint64)
    rounded = (u + 0x7FFF + ((u >> 16) & 1)) >> 16
    return rounded.astype(np.uint16)


def trajectory(mib, steps, rel, dtype, seed=0):
    """Yields (step, {name: (dtype, array)}) for step 0 (the base) .. steps."""
    rng = np.random.default_rng(seed)
    n = (mib << 20) // (4 if dtype == "F32" else 2)
    shapes = [n // 2, n // 4, n // 4]
    ws = [(rng.standard_normal(s) * 0.02).astype(np.float32) for s in shapes]
    for step in range(steps + 1):
        if step:
            ws = [(w * (1 + rel * rng.standard_normal(w.size))).astype(np.float32) for w in ws]
        conv = (lambda w: w) if dtype == "F32" else to_bf16
        yield step, {f"layer{i}.weight": (dtype, conv(w)) for i, w in enumerate(ws)}


def chunks_of(tensors):
    """The 4 MiB chunks the server cuts, with each tensor's element width."""
    for _, (_, arr) in tensors.items():
        b = arr.tobytes()
        for i in range(0, len(b), CHUNK):
            yield b[i:i + CHUNK], arr.itemsize


def planes(b, w):
    a = np.frombuffer(b, np.uint8)
    n = len(a) // w
    return a[:n * w].reshape(n, w).T.tobytes() + a[n * w:].tobytes()


def sub_zigzag(b, r, w):
    t = {2: (np.uint16, np.int16), 4: (np.uint32, np.int32)}[w]
    x, y = np.frombuffer(b, t[0]), np.frombuffer(r, t[0])
    d = (x - y).view(t[1])
    bits = 8 * w
    return ((d.astype(t[1]) << 1) ^ (d >> (bits - 1))).view(t[0]).tobytes()


def reference_sizes(files):
    """Sizes under the reference compressors, summed over the chunks of every checkpoint."""
    z1, z3 = zstandard.ZstdCompressor(level=1), zstandard.ZstdCompressor(level=3)
    out = {"zstd-3": 0, "planes+zstd-1": 0, "xor-prev+zstd-3": 0, "sub-prev+planes+zstd-1": 0}
    prev = None
    for tensors in files:
        cur = list(chunks_of(tensors))
        for i, (c, w) in enumerate(cur):
            out["zstd-3"] += len(z3.compress(c))
            out["planes+zstd-1"] += len(z1.compress(planes(c, w)))
            if prev is None:
                out["xor-prev+zstd-3"] += len(z3.compress(c))
                out["sub-prev+planes+zstd-1"] += len(z1.compress(planes(c, w)))
                continue
            p = prev[i][0]
            x = (np.frombuffer(c, np.uint8) ^ np.frombuffer(p, np.uint8)).tobytes()
            out["xor-prev+zstd-3"] += len(z3.compress(x))
            out["sub-prev+planes+zstd-1"] += len(z1.compress(planes(sub_zigzag(c, p, w), w)))
        prev = cur
    return out


def push_trajectory(binary, work, files, extra=()):
    """Pushes files[0] as the base and the rest as entries; returns (stats, upload seconds)."""
    d = tempfile.mkdtemp(dir=work)
    p, url = start_server(binary, d, extra)
    try:
        cfg = {"fingerprint_dim": 2, "capacity": len(files) + 1}
        requests.put(f"{url}/v1/codebooks/t", json=cfg).raise_for_status()
        requests.put(f"{url}/v1/codebooks/t/base", data=files[0]).raise_for_status()
        times = []
        for i, f in enumerate(files[1:]):
            t = time.perf_counter()
            r = requests.post(f"{url}/v1/codebooks/t/entries",
                              files={"fingerprint": (None, json.dumps([float(i), 1.0])),
                                     "checkpoint": ("c.safetensors", f)})
            times.append(time.perf_counter() - t)
            r.raise_for_status()
        stats = requests.get(f"{url}/v1/codebooks/t").json()["stats"]
        return stats, times, (p, url, d)
    except BaseException:
        p.kill()
        raise


def ratio_rows(args, work):
    rows = []
    for dtype in args.dtypes.split(","):
        for rel in [float(r) for r in args.rels.split(",")]:
            tensors = [t for _, t in trajectory(args.mib, args.steps, rel, dtype)]
            files = [safetensors_bytes(t) for t in tensors]
            stats, _, (p, _, d) = push_trajectory(args.bin, work, files, ("--compress", "zstd"))
            p.kill()
            p.wait()
            shutil.rmtree(d, ignore_errors=True)
            logical = stats["logical_bytes"]
            refs = reference_sizes(tensors)
            row = {"dtype": dtype, "rel": rel, "codemerge": stats["stored_bytes"] / logical}
            row.update({k: v / logical for k, v in refs.items()})
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


def torch_rows(args, work):
    import torch
    torch.manual_seed(0)
    net = torch.nn.Sequential(
        torch.nn.Conv2d(3, 64, 3, padding=1), torch.nn.BatchNorm2d(64), torch.nn.ReLU(),
        torch.nn.Conv2d(64, 128, 3, padding=1), torch.nn.BatchNorm2d(128), torch.nn.ReLU(),
        torch.nn.AdaptiveAvgPool2d(4), torch.nn.Flatten(), torch.nn.Linear(2048, 1000))
    opt = torch.optim.SGD(net.parameters(), lr=1e-3, momentum=0.9)
    snap = lambda: {k: ("F32", v.detach().numpy().astype(np.float32).copy())
                    for k, v in net.state_dict().items() if v.dtype == torch.float32}
    tensors = [snap()]
    for _ in range(args.steps):
        x, y = torch.randn(16, 3, 16, 16), torch.randint(0, 1000, (16,))
        opt.zero_grad()
        torch.nn.functional.cross_entropy(net(x), y).backward()
        opt.step()
        tensors.append(snap())
    files = [safetensors_bytes(t) for t in tensors]
    stats, _, (p, _, d) = push_trajectory(args.bin, work, files, ("--compress", "zstd"))
    p.kill()
    p.wait()
    shutil.rmtree(d, ignore_errors=True)
    logical = stats["logical_bytes"]
    row = {"dtype": "torch SGD (lr 1e-3, momentum 0.9)", "rel": None,
           "codemerge": stats["stored_bytes"] / logical}
    row.update({k: v / logical for k, v in reference_sizes(tensors).items()})
    print(json.dumps(row), flush=True)
    return [row]


def dd_seconds(path, dest_dir):
    t = time.perf_counter()
    subprocess.run(["dd", f"if={path}", f"of={os.path.join(dest_dir, 'dd.out')}", "bs=4M", "conv=fsync"],
                   check=True, capture_output=True)
    s = time.perf_counter() - t
    os.remove(os.path.join(dest_dir, "dd.out"))
    return s


def speed_rows(args, work):
    files = [safetensors_bytes(t) for _, t in trajectory(args.speed_mib, 10, 1e-5, "F32")]
    paths = []
    for i, f in enumerate(files):
        paths.append(os.path.join(work, f"s{i}.safetensors"))
        with open(paths[-1], "wb") as out:
            out.write(f)
    rows = []
    # No merge cache: every merge below is computed, not a repeat answered from the cache.
    nocache = ("--merge-cache-bytes", "0")
    for label, extra in [("zstd", ("--compress", "zstd", *nocache)), ("none", ("--compress", "none", *nocache))]:
        stats, ups, (p, url, d) = push_trajectory(args.bin, work, files, extra)
        try:
            dd = np.median([dd_seconds(paths[-1], d) for _ in range(3)])
            merges, cats, downs = [], [], []
            for _ in range(5):
                t = time.perf_counter()
                r = requests.get(f"{url}/v1/codebooks/t/merged?k=5", stream=True)
                for _ in r.iter_content(1 << 20):
                    pass
                merges.append(time.perf_counter() - t)
                t = time.perf_counter()
                subprocess.run(["cat", *paths[-5:]], stdout=subprocess.DEVNULL, check=True)
                cats.append(time.perf_counter() - t)
                t = time.perf_counter()
                r = requests.get(f"{url}/v1/codebooks/t/entries/10/checkpoint", stream=True)
                n = sum(len(b) for b in r.iter_content(1 << 20))
                downs.append(time.perf_counter() - t)
            with open(f"/proc/{p.pid}/status") as st:
                hwm = next(int(l.split()[1]) for l in st if l.startswith("VmHWM:"))
            row = {"compress": label, "stored/logical": stats["stored_bytes"] / stats["logical_bytes"],
                   "upload_p50_ms": 1e3 * float(np.median(ups)), "upload/dd": dd / float(np.median(ups)),
                   "merge5_first_ms": 1e3 * merges[0],
                   "merge5_p50_ms": 1e3 * float(np.median(merges)),
                   "merge5/cat": float(np.median(cats)) / float(np.median(merges)),
                   "download_first_MBps": n / downs[0] / 1e6,
                   "download_MBps": n / float(np.median(downs)) / 1e6,
                   "server_peak_rss_MiB": hwm / 1024}
            rows.append(row)
            print(json.dumps(row), flush=True)
        finally:
            p.kill()
            p.wait()
            shutil.rmtree(d, ignore_errors=True)
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", required=True)
    ap.add_argument("--mib", type=int, default=16)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--rels", default="1e-7,1e-5,1e-3")
    ap.add_argument("--dtypes", default="F32,BF16")
    ap.add_argument("--speed-mib", type=int, default=64)
    ap.add_argument("--torch", action="store_true")
    ap.add_argument("--only", choices=["ratio", "torch", "speed"])
    ap.add_argument("--work", default=None)
    args = ap.parse_args()
    work = tempfile.mkdtemp(dir=args.work)
    try:
        out = {}
        if args.only in (None, "ratio"):
            out["ratio"] = ratio_rows(args, work)
        if args.torch or args.only == "torch":
            out["torch"] = torch_rows(args, work)
        if args.only in (None, "speed"):
            out["speed"] = speed_rows(args, work)
        json.dump(out, sys.stdout, indent=1)
        print()
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
