#!/usr/bin/env python3
"""Chunks on an S3 server vs chunks in local files (issue 13), as ratios measured in one run.

    python3 bench/object_store.py [--mib 64] [--k 5] [--bin target/release/codemerge]
                                  [--s3s-fs target/test-servers/bin/s3s-fs] [--work DIR] [--keep]

Builds nothing: run `cargo build --release` and `scripts/test.sh` (which installs s3s-fs under
target/test-servers) first; `target` is $CARGO_TARGET_DIR when set. Needs numpy, requests and
curl >= 7.75 (for --aws-sigv4); the venv `scripts/test.sh` builds has the Python packages:
`target/test-venv/bin/python bench/object_store.py`. Uses 4 x K x MiB of disk at most (1.3 GiB
by default: the checkpoints, the files server's chunks, the bucket's objects and the S3
server's chunk cache) under a temporary directory, removed at the end unless --keep (or --work).

Two codemerge servers run side by side, both with `--merge-cache-bytes 0` so that every merge
computes: one with its chunks in its data directory (the default), one with
`--chunks s3://bench/run` on an s3s-fs server on loopback (objects as files under its root,
the same disk). What it measures (these machines are shared and noisy: compare the ratios, not
the absolute rates; every pair is measured interleaved, the two servers taking turns):
  upload     : K fresh checkpoints POSTed to each server (multipart, streamed by curl), three
               rounds of new content each (no chunk is ever already stored); median of rounds.
  warm merge : a K-way `sign_consistent` merge (`{"k": K}`, the codebook's defaults) streamed
               to /dev/null, the S3 server's chunk cache holding the K entries it was just sent:
               the issue's target is >= 0.8 of the files server's rate. Median of five.
  cold merge : the S3 server restarted on the same data directory (its chunk cache is emptied
               at start), its first merge; next to it the files server's first merge after a
               restart (which hashes every chunk once, as the cold one does).
  cold GET   : the S3 server restarted once more, a GET of each of the K entries' checkpoints
               to /dev/null: the object store's read rate through codemerge (a download asks for
               4 chunks ahead of the one it sends). Then s3s-fs's own read rate: GETs of the bucket's objects
               straight from it (curl, signed), one and eight at a time, and `cat` of their
               files (warm in the page cache: dropping it needs root), its disk's floor.
CPU seconds (user + system, from /proc/PID/stat) of the codemerge server and of s3s-fs are
given for each measure, to say where the time goes.
"""
import argparse
import json
import os
import shlex
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
import requests

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BUCKET, PREFIX = "bench", "run"
ACCESS_KEY, SECRET_KEY = "codemerge-bench-key", "codemerge-bench-secret"
CODEBOOK = {"fingerprint_dim": 4}
MIB = 1 << 20
TARGET = os.environ.get("CARGO_TARGET_DIR", os.path.join(ROOT, "target"))


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class S3Server:
    """s3s-fs on a loopback port over `root`, with one bucket (a directory of its root)."""

    def __init__(self, binary, root):
        self.binary, self.root, self.port = binary, root, free_port()
        os.makedirs(os.path.join(root, BUCKET), exist_ok=True)
        self.proc = subprocess.Popen(
            [binary, "--host", "127.0.0.1", "--port", str(self.port),
             "--access-key", ACCESS_KEY, "--secret-key", SECRET_KEY, root],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 20
        while True:
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=1).close()
                return
            except OSError:
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    raise SystemExit(f"s3s-fs did not listen on {self.port}")
                time.sleep(0.02)

    def env(self):
        return {"AWS_ENDPOINT_URL": f"http://127.0.0.1:{self.port}", "AWS_ACCESS_KEY_ID": ACCESS_KEY,
                "AWS_SECRET_ACCESS_KEY": SECRET_KEY, "AWS_REGION": "us-east-1", "AWS_ALLOW_HTTP": "true"}

    def object_files(self):
        """The files of the chunk objects (s3s-fs keeps its bookkeeping beside them, as dot files)."""
        top = os.path.join(self.root, BUCKET, PREFIX, "chunks")
        return [os.path.join(dp, f) for dp, _, fs in os.walk(top) for f in fs if not f.startswith(".")]

    def get_objects(self, objects, work, parallel):
        """GETs `objects` (their files under the root) straight from s3s-fs, `parallel` at a
        time: one curl, its connections kept, signing as S3 clients do."""
        cfg = os.path.join(work, "curl.cfg")
        with open(cfg, "w") as f:
            for o in objects:
                key = os.path.relpath(o, os.path.join(self.root, BUCKET))
                f.write(f'url = "http://127.0.0.1:{self.port}/{BUCKET}/{key}"\noutput = "/dev/null"\n')
        many = ["-Z", "--parallel-max", str(parallel)] if parallel > 1 else []
        subprocess.run(["curl", "-sf", "-K", cfg, *many, "--aws-sigv4", "aws:amz:us-east-1:s3",
                        "--user", f"{ACCESS_KEY}:{SECRET_KEY}", "-H", "x-amz-content-sha256: UNSIGNED-PAYLOAD"],
                       check=True, stderr=subprocess.DEVNULL)

    def stop(self):
        stop(self.proc)


class Server:
    """A codemerge server on `data_dir`, chunks in its files or (given `s3`) in the bucket."""

    def __init__(self, binary, data_dir, s3=None):
        args = [binary, "serve", "--listen", "127.0.0.1:0", "--data-dir", data_dir, "--merge-cache-bytes", "0"]
        env = dict(os.environ)
        if s3 is not None:
            args += ["--chunks", f"s3://{BUCKET}/{PREFIX}"]
            env.update(s3.env())
        self.proc = subprocess.Popen(args, env=env, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
        for line in self.proc.stderr:
            if "listen=" in line:
                self.url = "http://" + line.split("listen=")[1].split()[0]
                threading.Thread(target=lambda: [None for _ in self.proc.stderr], daemon=True).start()
                return
        raise SystemExit("codemerge did not start")

    def stop(self):
        stop(self.proc)


def stop(proc):
    proc.terminate()
    proc.wait()


def cpu_seconds(pid):
    """User + system CPU time of process `pid` so far (all its threads)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Sample:
    """One measure: wall seconds, and the CPU seconds each watched process spent in it."""

    def __init__(self, wall, cpu):
        self.wall, self.cpu = wall, cpu

    @staticmethod
    def of(fn, procs):
        before = [cpu_seconds(p.pid) for p in procs]
        t = time.perf_counter()
        fn()
        wall = time.perf_counter() - t
        return Sample(wall, [cpu_seconds(p.pid) - b for p, b in zip(procs, before)])

    @staticmethod
    def total(samples):
        return Sample(sum(s.wall for s in samples), [sum(c) for c in zip(*(s.cpu for s in samples))])


def median_sample(samples):
    """The sample of median wall time (its CPU times with it)."""
    return sorted(samples, key=lambda s: s.wall)[len(samples) // 2]


def write_checkpoint(path, mib, seed, tensors=8):
    """`tensors` F32 tensors adding up to `mib` MiB of random normals, as safetensors."""
    per = int(mib * MIB) // 4 // tensors
    header = {f"layer{i}.weight": {"dtype": "F32", "shape": [per], "data_offsets": [i * per * 4, (i + 1) * per * 4]}
              for i in range(tensors)}
    h = json.dumps(header).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    rng = np.random.default_rng(seed)
    with open(path, "wb") as f:
        f.write(len(h).to_bytes(8, "little"))
        f.write(h)
        for _ in range(tensors):
            f.write(rng.standard_normal(per, dtype=np.float32).tobytes())
    return os.path.getsize(path)


def curl(*args):
    """curl streams files and responses (requests would hold them in memory); the bytes it downloaded."""
    out = subprocess.run(["curl", "-sf", "-o", "/dev/null", "-w", "%{size_download}", *args],
                         check=True, capture_output=True, text=True).stdout
    return int(out)


def upload(url, codebook, i, path):
    curl("-X", "POST", f"{url}/v1/codebooks/{codebook}/entries",
         "-F", f"fingerprint={json.dumps([float(i + 1), 1.0, 0.5, 0.25])}", "-F", f"checkpoint=@{path}")


def merge(url, k, least):
    got = curl("-X", "POST", f"{url}/v1/codebooks/bench/merge", "-H", "content-type: application/json",
               "-d", json.dumps({"k": k}))
    assert got >= least, f"a merge of {got} bytes"


def measure_uploads(args, work, servers, procs, rounds=3):
    """Per server, the samples of `rounds` rounds of K uploads of fresh checkpoints; the last
    round's entries stay (codebook `bench`, seqs 1..K), the earlier rounds' are deleted. Also
    the bytes of one round and the scratch directory's MiB at its fullest."""
    paths = [os.path.join(work, f"ckpt{i}.safetensors") for i in range(args.k)]
    samples = {name: [] for name in servers}
    for r in range(rounds):
        for i, p in enumerate(paths):
            write_checkpoint(p, args.mib, seed=r * args.k + i)
        codebook = "bench" if r == rounds - 1 else f"round{r}"
        for s in servers.values():
            requests.put(f"{s.url}/v1/codebooks/{codebook}", json=CODEBOOK).raise_for_status()
        spent = {name: [] for name in servers}
        for i, p in enumerate(paths):
            for name, s in servers.items():  # the two servers take turns, so noise falls on both
                spent[name].append(Sample.of(lambda: upload(s.url, codebook, i, p), procs[name]))
        for name in servers:
            samples[name].append(Sample.total(spent[name]))
        if codebook != "bench":
            for s in servers.values():
                requests.delete(f"{s.url}/v1/codebooks/{codebook}").raise_for_status()
    size = sum(os.path.getsize(p) for p in paths)
    disk = subprocess.run(["du", "-sm", work], capture_output=True, text=True).stdout.split()[0]  # the peak
    for p in paths:
        os.remove(p)
    return samples, size, disk


def measure_warm_merges(args, servers, procs, least, n=5):
    for s in servers.values():
        merge(s.url, args.k, least)  # the first merge after the uploads: connections, page cache
    samples = {name: [] for name in servers}
    for _ in range(n):
        for name, s in servers.items():
            samples[name].append(Sample.of(lambda: merge(s.url, args.k, least), procs[name]))
    return samples


def measure_cold(args, work, servers, procs, s3, least, size):
    """The S3 server's first merge after a restart (its chunk cache emptied), the files
    server's as the reference (its page cache is still warm, but it hashes every chunk once
    again, as the cold one does); then, after one more restart, a GET of each checkpoint."""
    def restart(name):
        servers[name].stop()
        servers[name] = Server(args.bin, os.path.join(work, f"data-{name}"), s3 if name == "s3" else None)
        procs[name][0] = servers[name].proc

    cold = {}
    for name in ("s3", "files"):
        restart(name)
        cold[name] = Sample.of(lambda: merge(servers[name].url, args.k, least), procs[name])
    restart("s3")
    return cold, Sample.of(lambda: get_checkpoints(servers["s3"].url, args.k, size), procs["s3"])


def get_checkpoints(url, k, size):
    got = sum(curl(f"{url}/v1/codebooks/bench/entries/{seq}/checkpoint") for seq in range(1, k + 1))
    assert got == size, f"downloaded {got} of {size} bytes"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mib", type=float, default=64, help="size of each checkpoint, MiB (F32)")
    ap.add_argument("--k", type=int, default=5, help="checkpoints per round, and inputs of each merge")
    ap.add_argument("--bin", default=os.path.join(TARGET, "release", "codemerge"))
    ap.add_argument("--s3s-fs", default=os.path.join(TARGET, "test-servers", "bin", "s3s-fs"))
    ap.add_argument("--work", default=None, help="scratch directory (default: a temp dir under /tmp)")
    ap.add_argument("--keep", action="store_true", help="keep the scratch directory")
    args = ap.parse_args()
    for b in (args.bin, args.s3s_fs):
        if not os.path.exists(b):
            raise SystemExit(f"{b} is missing: build it first (see this file's docstring)")
    work = args.work or tempfile.mkdtemp(prefix="codemerge-s3bench-")
    os.makedirs(work, exist_ok=True)
    s3, servers = None, {}
    try:
        s3 = S3Server(args.s3s_fs, os.path.join(work, "s3"))
        servers["files"] = Server(args.bin, os.path.join(work, "data-files"))
        servers["s3"] = Server(args.bin, os.path.join(work, "data-s3"), s3)
        procs = {"files": [servers["files"].proc], "s3": [servers["s3"].proc, s3.proc]}
        ups, size, disk = measure_uploads(args, work, servers, procs)
        least = size // args.k // 2
        warm = measure_warm_merges(args, servers, procs, least)
        cold, cold_get = measure_cold(args, work, servers, procs, s3, least, size)
        objects = s3.object_files()
        stored = sum(os.path.getsize(f) for f in objects)
        direct = {n: Sample.of(lambda: s3.get_objects(objects, work, n), [s3.proc]) for n in (1, 8)}
        cat = median_sample([Sample.of(lambda: subprocess.run(["cat", *objects], stdout=subprocess.DEVNULL, check=True),
                                       []) for _ in range(3)])

        report(args, size, stored, disk, ups, warm, cold, cold_get, direct, cat)
    finally:
        for p in [*servers.values(), s3]:
            if p is not None and p.proc.poll() is None:
                p.stop()
        if args.keep:
            print(f"kept {work}")
        elif not args.work:
            shutil.rmtree(work, ignore_errors=True)


def report(args, size, stored, disk, ups, warm, cold, cold_get, direct, cat):
    """The table: MiB/s of each measure and, where a row compares, its ratio of rates."""
    mib, objects = size / MIB, stored / MIB  # the K checkpoints (a round, a merge's inputs, the GETs); the objects
    rate = {}

    def row(what, sample, of=mib, vs=None, cpu=True):
        rate[what] = of / sample.wall
        ratio = "" if vs is None else f"{rate[what] / rate[vs]:7.2f}"
        cpus = "  ".join(f"{c:6.2f}" for c in sample.cpu) if cpu else ""
        print(f"{what:<50} {sample.wall:8.3f} {rate[what]:8.1f} {ratio:>7}   {cpus}")
        return what

    print(f"# codemerge chunks on S3 (s3s-fs, loopback) vs local files: K={args.k} x {args.mib:g} MiB F32, "
          f"{os.cpu_count()} cores, peak scratch {disk} MiB")
    print(f"# {shlex.join([sys.executable] + sys.argv)}")
    print(f"{'measure':<50} {'seconds':>8} {'MiB/s':>8} {'ratio':>7}   CPU s: codemerge, s3s-fs")
    ref = row("upload K, files (median of 3 rounds)", median_sample(ups["files"]))
    row("upload K, s3; ratio s3/files", median_sample(ups["s3"]), vs=ref)
    ref = row("merge, files (median of 5)", median_sample(warm["files"]))
    row("merge, s3 warm cache; ratio s3/files", median_sample(warm["s3"]), vs=ref)
    ref = row("first merge after a restart, files", cold["files"])
    merge = row("cold merge, s3 (cache emptied); ratio s3/files", cold["s3"], vs=ref)
    row("GET of the K checkpoints via codemerge, cold", cold_get)
    print(f"{'  ratio cold merge / cold GET via codemerge':<50} {'':>8} {'':>8} "
          f"{rate[merge] / rate['GET of the K checkpoints via codemerge, cold']:7.2f}")
    for n, sample in direct.items():
        row(f"GET of the objects from s3s-fs, {n} at a time", sample, of=objects)
        print(f"{f'  ratio cold merge / {n} at a time':<50} {'':>8} {'':>8} "
              f"{rate[merge] / rate[f'GET of the objects from s3s-fs, {n} at a time']:7.2f}")
    row(f"cat of the {objects:.0f} MiB of objects (page cache warm)", cat, of=objects, cpu=False)
    for what, samples in (("upload rounds", ups), ("merges", warm)):
        for name in ("files", "s3"):
            print(f"{what} {name}: {' '.join(f'{s.wall:.3f}' for s in samples[name])}")
    print("ratios are of rates (MiB/s); target: warm merges s3/files >= 0.8")


if __name__ == "__main__":
    sys.exit(main())
