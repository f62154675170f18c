#!/usr/bin/env python3
"""`POST .../select` with one replica and with three on one PostgreSQL and one bucket (issue 13).

    python3 bench/replicas.py [--entries 500] [--seconds 5] [--clients 6] [--bin target/release/codemerge]
                              [--pg-bin DIR] [--s3s-fs target/test-servers/bin/s3s-fs]

Builds nothing: run `cargo build --release` and `scripts/test.sh` (which installs s3s-fs) first;
needs requests and numpy (`target/test-venv/bin/python bench/replicas.py`) and PostgreSQL's
server binaries, started as in `bench/metadata.py`.

One codebook of `--entries` entries (a 4 KiB checkpoint, a 16-dim fingerprint each) on a fresh
PostgreSQL cluster and an s3s-fs bucket on loopback. `--clients` client processes, each with
its own connection, send `POST /v1/codebooks/b/select {"k": 5}` for `--seconds`, spreading
their requests round robin over the servers of the set measured. Sets, in one run and in turns
(these machines are shared and noisy: compare the ratios):
  alone : one server on the database with its chunks in files (it holds the database alone,
          so a read makes no query of it): the reference;
  one   : one replica on the bucket (each read checks the codebook's version: one query);
  three : three replicas on the same database and bucket.
"""
import argparse
import glob
import multiprocessing
import os
import sys
import tempfile
import time

import numpy as np
import requests

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from metadata import DIM, checkpoint, start_pg, start_server  # noqa: E402
from object_store import BUCKET, S3Server  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TARGET = os.environ.get("CARGO_TARGET_DIR", os.path.join(ROOT, "target"))


def fill(url, n):
    s = requests.Session()
    r = s.put(f"{url}/v1/codebooks/b", json={"fingerprint_dim": DIM, "lambda": 0.5})
    assert r.status_code == 201, r.text
    fps = np.random.default_rng(7).standard_normal((n, DIM)).tolist()
    for i in range(n):
        files = {"fingerprint": (None, str(fps[i])), "checkpoint": ("c", checkpoint(i))}
        r = s.post(f"{url}/v1/codebooks/b/entries", files=files)
        assert r.status_code == 201, r.text


def client(urls, seconds, start, out):
    s = requests.Session()
    done, i = 0, 0
    while time.time() < start:
        time.sleep(0.001)
    end = start + seconds
    while time.time() < end:
        r = s.post(f"{urls[i % len(urls)]}/v1/codebooks/b/select", json={"k": 5})
        assert r.status_code == 200, r.text
        done, i = done + 1, i + 1
    out.put(done)


def measure(urls, clients, seconds):
    """Selections per second from `clients` processes spread over `urls`."""
    out = multiprocessing.Queue()
    start = time.time() + 0.5
    procs = [multiprocessing.Process(target=client, args=(urls[c % len(urls):] + urls[:c % len(urls)],
                                                          seconds, start, out))
             for c in range(clients)]
    for p in procs:
        p.start()
    total = sum(out.get() for _ in procs)
    for p in procs:
        p.join()
    return total / seconds


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--entries", type=int, default=500)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--clients", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--bin", default=os.path.join(TARGET, "release", "codemerge"))
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin"))
    ap.add_argument("--pg-bin", default=found[-1] if found else None)
    ap.add_argument("--s3s-fs", default=os.path.join(TARGET, "test-servers", "bin", "s3s-fs"))
    args = ap.parse_args()
    if not args.pg_bin:
        raise SystemExit("no PostgreSQL server binaries: give --pg-bin")
    procs = []
    with tempfile.TemporaryDirectory() as work:
        pg, _, pg_url = start_pg(args.pg_bin, work)
        alone_pg, _, alone_url = start_pg(args.pg_bin, os.path.join(work, "alone"))
        s3 = S3Server(args.s3s_fs, os.path.join(work, "s3"))
        try:
            shared = ["--metadata", pg_url, "--chunks", f"s3://{BUCKET}/run"]
            replicas = [start_server(args.bin, os.path.join(work, f"r{i}"), shared, s3.env()) for i in range(3)]
            alone = start_server(args.bin, os.path.join(work, "files"), ["--metadata", alone_url])
            procs = [p for p, _ in replicas] + [alone[0], s3.proc, pg, alone_pg]
            fill(replicas[0][1], args.entries)
            fill(alone[1], args.entries)
            sets = {"alone": [alone[1]], "one": [replicas[0][1]], "three": [u for _, u in replicas]}
            got = {name: [] for name in sets}
            for _ in range(args.rounds):
                for name, urls in sets.items():
                    got[name].append(measure(urls, args.clients, args.seconds))
        finally:
            for p in procs:
                p.terminate()
                p.wait()
    med = {name: float(np.median(v)) for name, v in got.items()}
    print(f"# select k=5 on {args.entries} entries, {args.clients} client processes, "
          f"{args.rounds} x {args.seconds:g} s per set, {os.cpu_count()} cores")
    print(f"# {' '.join([os.path.relpath(sys.executable, ROOT)] + sys.argv)}")
    print(f"{'set':8} {'select /s (median)':>20} {'vs alone':>9} {'vs one':>7}   rounds")
    for name in sets:
        rounds = " ".join(f"{x:.0f}" for x in got[name])
        print(f"{name:8} {med[name]:20.0f} {med[name] / med['alone']:9.2f} {med[name] / med['one']:7.2f}   {rounds}")


if __name__ == "__main__":
    main()
