#!/usr/bin/env python3
"""Merge and upload benchmarks (issue 4), as ratios against references measured in the same run.

    python3 bench/merge.py [--gib 1.0] [--k 5] [--bin target/release/codemerge] [--only upload]

Builds nothing: run `cargo build --release` first. Needs numpy and safetensors
(`pip install -r tests/requirements.txt`, or the venv `scripts/test.sh` builds:
`target/test-venv/bin/python bench/merge.py`). Uses ~(2K+1) x GiB of disk under --work.

What it measures, on one machine in one run (these machines are shared and noisy: compare the
ratios, not the absolute times):
  upload  : POST of a GiB checkpoint (multipart, streamed) vs `cp` of the same file + fsync.
  merge   : a K-way sign_consistent merge streamed to /dev/null vs `cat` of the same K stored
            chunk sets to /dev/null (the floor: the bytes the merge must read), and vs numpy
            doing the same merge from the same files (memory-mapped) in f32. The headline is
            the server as it starts by default; then, with a merge cache large enough for the
            output, a merge that also writes it to the cache, and a repeat answered from it.
  memory  : the server's peak resident memory while merging (sampled from /proc).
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

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def start_server(binary, data_dir, merge_cache_bytes=None):
    cache = [] if merge_cache_bytes is None else ["--merge-cache-bytes", str(merge_cache_bytes)]
    p = subprocess.Popen([binary, "serve", "--listen", "127.0.0.1:0", "--data-dir", data_dir] + cache,
                         stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    for line in p.stderr:
        if "listen=" in line:
            addr = line.split("listen=")[1].split()[0]
            threading.Thread(target=lambda: [None for _ in p.stderr], daemon=True).start()
            return p, f"http://{addr}"
    raise SystemExit("server did not start")


def write_checkpoint(path, gib, seed, tensors=8):
    """`tensors` F32 tensors adding up to `gib` GiB, written with the safetensors format by hand
    (the Python package would need the whole dict in memory at once)."""
    n_total = int(gib * (1 << 30)) // 4
    per = n_total // tensors
    header = {f"layer{i}.weight": {"dtype": "F32", "shape": [per], "data_offsets": [i * per * 4, (i + 1) * per * 4]}
              for i in range(tensors)}
    h = json.dumps(header).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    rng = np.random.default_rng(seed)
    with open(path, "wb") as f:
        f.write(len(h).to_bytes(8, "little"))
        f.write(h)
        for _ in range(tensors):
            left = per
            while left:
                m = min(left, 1 << 24)
                f.write(rng.standard_normal(m, dtype=np.float32).tobytes())
                left -= m
    return os.path.getsize(path)


def timed(fn):
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def best_of(n, fn):
    return min(timed(fn) for _ in range(n))


def peak_rss_during(pid, fn):
    peak = [0]
    stop = threading.Event()

    def sample():
        while not stop.is_set():
            try:
                with open(f"/proc/{pid}/status") as f:
                    for line in f:
                        if line.startswith("VmRSS:"):
                            peak[0] = max(peak[0], int(line.split()[1]) * 1024)
            except OSError:
                pass
            time.sleep(0.02)

    th = threading.Thread(target=sample)
    th.start()
    try:
        dt = timed(fn)
    finally:
        stop.set()
        th.join()
    return dt, peak[0]


def numpy_sign_consistent(paths, weights):
    from safetensors.numpy import safe_open  # noqa: F401  (numpy backend)
    from safetensors import safe_open as so
    files = [so(p, "np") for p in paths]
    names = list(files[0].keys())
    w = np.asarray(weights, np.float32)
    for name in names:
        xs = np.stack([f.get_tensor(name) for f in files])
        pos = (xs > 0).sum(0)
        neg = (xs < 0).sum(0)
        maj = np.where(pos >= neg, 1.0, -1.0).astype(np.float32)  # ties approximated: a reference for speed only
        keep = np.sign(xs) == maj
        _ = (w[:, None] * xs * keep).sum(0)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--gib", type=float, default=1.0)
    ap.add_argument("--k", type=int, default=5)
    ap.add_argument("--bin", default=os.path.join(ROOT, "target", "release", "codemerge"))
    ap.add_argument("--work", default=None, help="scratch directory (default: a temp dir under /tmp)")
    ap.add_argument("--only", choices=["upload"], default=None,
                    help="measure only the uploads (and their cp + fsync reference), not the merges")
    args = ap.parse_args()
    work = args.work or tempfile.mkdtemp(prefix="codemerge-bench-")
    os.makedirs(work, exist_ok=True)
    data = os.path.join(work, "data")
    try:
        paths = []
        for i in range(args.k):
            p = os.path.join(work, f"ckpt{i}.safetensors")
            write_checkpoint(p, args.gib, seed=i)
            paths.append(p)
        size = os.path.getsize(paths[0])
        srv, url = start_server(args.bin, data)
        s = requests.Session()
        s.put(f"{url}/v1/codebooks/bench", json={"fingerprint_dim": 4}).raise_for_status()

        # Upload vs cp + fsync, on the same disk, same file (in the page cache for both).
        def cp_fsync():
            dst = os.path.join(work, "copy.safetensors")
            shutil.copyfile(paths[0], dst)
            fd = os.open(dst, os.O_RDONLY)
            os.fsync(fd)
            os.close(fd)
            os.remove(dst)

        t_cp = best_of(2, cp_fsync)
        rss_upload = 0
        t_up = []
        for i, p in enumerate(paths):
            # curl streams the file (Python's requests would read it whole into memory first).
            def up():
                subprocess.run(["curl", "-sf", "-o", "/dev/null", "-X", "POST", f"{url}/v1/codebooks/bench/entries",
                                "-F", f"fingerprint={json.dumps([float(i + 1), 1.0, 0.5, 0.25])}",
                                "-F", f"checkpoint=@{p}"], check=True)
            dt, rss = peak_rss_during(srv.pid, up)
            t_up.append(dt)
            rss_upload = max(rss_upload, rss)

        if args.only == "upload":
            srv.terminate()
            srv.wait()
            up_best = min(t_up)
            print(f"# codemerge upload benchmark: K={args.k}, {args.gib} GiB F32 each, {os.cpu_count()} cores")
            print(f"{'measure':<44} {'seconds':>8} {'GiB/s':>7} {'ratio':>7}")
            print(f"{'cp + fsync of one checkpoint (reference)':<44} {t_cp:8.2f} {size / (1 << 30) / t_cp:7.2f} {1.0:7.2f}")
            print(f"{'upload of one checkpoint (best of K)':<44} {up_best:8.2f} {size / (1 << 30) / up_best:7.2f} {t_cp / up_best:7.2f}")
            print(f"upload times: {' '.join(f'{t:.2f}' for t in t_up)}")
            print(f"server peak RSS: upload {rss_upload / (1 << 20):.0f} MiB")
            print("ratio: upload = cp_time/upload_time (target >= 0.5)")
            return

        # The stored chunks of the K entries, as the merge reads them.
        chunks_dir = os.path.join(data, "chunks")
        chunk_files = [os.path.join(dp, f) for dp, _, fs in os.walk(chunks_dir) if not dp.endswith("tmp") for f in fs]
        def cat():
            subprocess.run(["cat"] + chunk_files, stdout=subprocess.DEVNULL, check=True)
        t_cat = best_of(3, cat)
        stored = sum(os.path.getsize(f) for f in chunk_files)

        req = {"strategy": "explicit", "seqs": list(range(1, args.k + 1)), "weights": [1.0] * args.k,
               "method": "sign_consistent"}
        def merge(cache_bust):
            # Weights differ per run so that every run computes (the merge cache keys on them).
            body = dict(req, weights=[1.0 + cache_bust * 1e-9] + [1.0] * (args.k - 1))
            out = subprocess.run(["curl", "-sf", "-o", "/dev/null", "-w", "%{size_download}", "-X", "POST",
                                  f"{url}/v1/codebooks/bench/merge", "-d", json.dumps(body)],
                                 check=True, capture_output=True, text=True).stdout
            assert int(out) > size // 2
        # The server as it starts by default: its merge cache (1 GiB) keeps outputs of at most a
        # quarter of its size, so this output is streamed and not also written to the cache.
        merge(0)  # warm: the chunks' first hash check (see --verify-window-seconds) and the page cache
        t_merges = []
        rss_merge = 0
        for i in range(1, 6):
            dt, rss = peak_rss_during(srv.pid, lambda i=i: merge(i))
            t_merges.append(dt)
            rss_merge = max(rss_merge, rss)
        t_merge = min(t_merges)
        srv.terminate()
        srv.wait()
        # The same data with a merge cache large enough for the output: a first merge also
        # writes it to the cache, a repeat is answered from there.
        srv, url = start_server(args.bin, data, merge_cache_bytes=64 << 30)
        merge(10)  # warm (the restarted server hashes the chunks once more)
        t_fill = timed(lambda: merge(11))
        t_cached = best_of(3, lambda: merge(11))
        srv.terminate()
        srv.wait()
        t_np = best_of(1, lambda: numpy_sign_consistent(paths, [1.0 / args.k] * args.k))

        gib_in = args.k * size / (1 << 30)
        print(f"# codemerge merge/upload benchmark: K={args.k}, {args.gib} GiB F32 each, {os.cpu_count()} cores")
        print(f"{'measure':<44} {'seconds':>8} {'GiB/s':>7} {'ratio':>7}")
        print(f"{'cp + fsync of one checkpoint (reference)':<44} {t_cp:8.2f} {size / (1 << 30) / t_cp:7.2f} {1.0:7.2f}")
        up_best = min(t_up)
        print(f"{'upload of one checkpoint (best of K)':<44} {up_best:8.2f} {size / (1 << 30) / up_best:7.2f} {t_cp / up_best:7.2f}")
        print(f"{'cat of the K stored chunk sets (floor)':<44} {t_cat:8.2f} {stored / (1 << 30) / t_cat:7.2f} {1.0:7.2f}")
        print(f"{'merge, K inputs -> 1 output streamed (best)':<44} {t_merge:8.2f} {gib_in / t_merge:7.2f} {t_cat / t_merge:7.2f}")
        med = sorted(t_merges)[len(t_merges) // 2]
        print(f"{'  the same, median of 5':<44} {med:8.2f} {gib_in / med:7.2f} {t_cat / med:7.2f}")
        print(f"{'merge also writing the output to the cache':<44} {t_fill:8.2f} {gib_in / t_fill:7.2f} {t_cat / t_fill:7.2f}")
        print(f"{'the same merge again (from the cache)':<44} {t_cached:8.2f} {gib_in / t_cached:7.2f} {t_cat / t_cached:7.2f}")
        print(f"{'numpy merge of the same files (f32)':<44} {t_np:8.2f} {gib_in / t_np:7.2f} {t_np / t_merge:7.2f}x slower")
        print(f"merge times: {' '.join(f'{x:.2f}' for x in t_merges)}")
        print(f"server peak RSS: upload {rss_upload / (1 << 20):.0f} MiB, merge {rss_merge / (1 << 20):.0f} MiB")
        print("ratios: upload = cp_time/upload_time (target >= 0.5); merge = cat_time/merge_time (target >= 0.5)")
    finally:
        if not args.work:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
