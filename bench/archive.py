#!/usr/bin/env python3
"""Codebook archives at scale (`GET`/`PUT /v1/codebooks/{name}/archive`).

Two jobs:

- `make N OUT`: writes a synthetic archive of N entries in the load driver's shape
  (`bench/load.rs`: d' = 1024, `normalization: rows`, capacity N, a 16-float F32 checkpoint per
  entry, fingerprints drawn from N(0, 1/d')), with Python's own tarfile. Importing it is how a
  100,000-entry codebook is made in minutes instead of the hours an API fill takes.
- `rate BIN`: the archive's transfer rates against references in the same run on the same
  bytes: a codebook of `--entries` (8) checkpoints of `--mib` (64) MiB is exported
  (`GET .../archive` by curl to /dev/null, against `cat` of the stored chunk files) and imported into a
  second server (`PUT .../archive`, against `dd conv=fsync` of the archive file), best of
  `--repeat` (3). Prints ratios; nothing is asserted.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
import urllib.request

import numpy as np

DIM = 1024


def _add(t: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size = len(data)
    info.mode = 0o644
    t.addfile(info, io.BytesIO(data))


def _checkpoint(values: np.ndarray) -> bytes:
    header = json.dumps({"w": {"dtype": "F32", "shape": [len(values)], "data_offsets": [0, 4 * len(values)]}}).encode()
    header += b" " * (-len(header) % 8)
    return len(header).to_bytes(8, "little") + header + values.astype("<f4").tobytes()


def make(n: int, out: str) -> None:
    config = {
        "preset": None, "fingerprint_dim": DIM, "feature_dim": None, "projection": "srht",
        "projection_version": 1, "seed": 0, "lambda": 0.001, "normalization": "rows",
        "center": False, "top_k": 5, "weights": "leverage", "method": "sign_consistent",
        "renormalize": None, "density": 1.0, "scale": 1.0, "capacity": n,
        "eviction": "lowest_leverage",
    }
    created = "2026-12-18T00:00:00.000Z"
    descriptor = {"format": "codemerge-archive", "version": 1, "config": config,
                  "created_at": created, "next_seq": n + 1, "base": False, "entries": n}
    rng = np.random.default_rng(0)
    t0 = time.time()
    with tarfile.open(out, "w", format=tarfile.USTAR_FORMAT) as t:
        _add(t, "codebook.json", json.dumps(descriptor).encode())
        for seq in range(1, n + 1):
            entry = {"seq": seq, "created_at": created, "metadata": {}, "pinned": False}
            _add(t, f"entries/{seq}/entry.json", json.dumps(entry).encode())
            z = rng.standard_normal(DIM) / np.sqrt(DIM)
            _add(t, f"entries/{seq}/fingerprint.f32", z.astype("<f4").tobytes())
            _add(t, f"entries/{seq}/checkpoint.safetensors", _checkpoint(np.arange(16) + 16.0 * seq))
    print(f"wrote {out}: {n} entries, {os.path.getsize(out) / 2**20:.0f} MiB in {time.time() - t0:.0f} s")


class Server:
    """`BIN serve` on a free loopback port with a data directory of its own."""

    def __init__(self, binary: str, data_dir: str) -> None:
        self.proc = subprocess.Popen(
            [binary, "serve", "--listen", "127.0.0.1:0", "--data-dir", data_dir],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
            env={**os.environ, "CODEMERGE_LOG": "warn,codemerge=info,codemerge::http=warn"},
        )
        for line in self.proc.stderr:
            if "listen=" in line:
                self.url = "http://" + line.split("listen=")[1].split()[0]
                break
        # The rest of the log is drained so that the server never blocks on a full pipe.
        threading.Thread(target=lambda: [None for _ in self.proc.stderr], daemon=True).start()
        self.data_dir = data_dir

    def call(self, method: str, path: str, data=None, length: int | None = None) -> tuple[int, bytes]:
        req = urllib.request.Request(self.url + path, data=data, method=method)
        if length is not None:
            req.add_header("Content-Length", str(length))
        try:
            with urllib.request.urlopen(req, timeout=3600) as r:
                return r.status, r.read()
        except urllib.error.HTTPError as e:
            return e.code, e.read()

    def stop(self) -> None:
        self.proc.kill()
        self.proc.wait()


def _best(f, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return min(times)


def _fill(s: Server, entries: int, mib: int) -> None:
    assert s.call("PUT", "/v1/codebooks/a", json.dumps({"fingerprint_dim": 16}).encode())[0] == 201
    rng = np.random.default_rng(1)
    for i in range(entries):
        ck = _checkpoint(rng.standard_normal(mib * 2**18).astype(np.float32))
        boundary = "b0undary"
        parts = [("fingerprint", json.dumps(rng.standard_normal(16).tolist()).encode()), ("checkpoint", ck)]
        body = b"".join(
            f"--{boundary}\r\nContent-Disposition: form-data; name=\"{n}\"\r\n\r\n".encode() + d + b"\r\n"
            for n, d in parts
        ) + f"--{boundary}--\r\n".encode()
        req = urllib.request.Request(s.url + "/v1/codebooks/a/entries", data=body, method="POST")
        req.add_header("Content-Type", f"multipart/form-data; boundary={boundary}")
        with urllib.request.urlopen(req) as r:
            assert r.status == 201


def _stream_to(s: Server, path: str, out) -> int:
    n = 0
    with urllib.request.urlopen(s.url + path) as r:
        while chunk := r.read(1 << 20):
            out.write(chunk)
            n += len(chunk)
    return n


def rate(binary: str, entries: int, mib: int, repeat: int) -> None:
    tmp = tempfile.mkdtemp(prefix="archive-bench-")
    try:
        a = Server(binary, os.path.join(tmp, "a"))
        _fill(a, entries, mib)
        tar_path = os.path.join(tmp, "a.tar")
        with open(tar_path, "wb") as f:
            size = _stream_to(a, "/v1/codebooks/a/archive", f)
        chunk_dir = os.path.join(tmp, "a", "chunks")
        chunk_files = [os.path.join(d, f) for d, _, fs in os.walk(chunk_dir) for f in fs]
        devnull = open(os.devnull, "wb")
        curl = ["curl", "-sf", "-o", "/dev/null", a.url + "/v1/codebooks/a/archive"]
        export = _best(lambda: subprocess.run(curl, check=True), repeat)
        cat = _best(lambda: subprocess.run(["cat", *chunk_files], stdout=devnull, check=True), repeat)
        b = Server(binary, os.path.join(tmp, "b"))
        names = iter(range(repeat))

        def put() -> None:
            with open(tar_path, "rb") as f:
                status, body = b.call("PUT", f"/v1/codebooks/c{next(names)}/archive", f, size)
            assert status == 201, body

        imp = _best(put, repeat)
        dd = _best(lambda: subprocess.run(
            ["dd", f"if={tar_path}", f"of={os.path.join(tmp, 'dd.out')}", "bs=4M", "conv=fsync"],
            capture_output=True, check=True), repeat)
        gib = size / 2**30
        print(f"archive of {entries} x {mib} MiB = {size / 2**20:.0f} MiB, best of {repeat}")
        print(f"export  {gib / export:6.2f} GiB/s   cat of its chunk files {gib / cat:6.2f} GiB/s   ratio {cat / export:.2f}")
        print(f"import  {gib / imp:6.2f} GiB/s   dd conv=fsync of the file {gib / dd:6.2f} GiB/s   ratio {dd / imp:.2f}")
        a.stop()
        b.stop()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="job", required=True)
    m = sub.add_parser("make")
    m.add_argument("n", type=int)
    m.add_argument("out")
    r = sub.add_parser("rate")
    r.add_argument("bin")
    r.add_argument("--entries", type=int, default=8)
    r.add_argument("--mib", type=int, default=64)
    r.add_argument("--repeat", type=int, default=3)
    a = p.parse_args()
    if a.job == "make":
        make(a.n, a.out)
    else:
        rate(a.bin, a.entries, a.mib, a.repeat)
    return 0


if __name__ == "__main__":
    sys.exit(main())
