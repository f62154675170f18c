#!/usr/bin/env python3
"""The metadata in PostgreSQL vs the embedded index (issue 13), as ratios measured in one run.

    python3 bench/metadata.py [--n 300] [--bin target/release/codemerge] [--pg-bin DIR]

Builds nothing: run `cargo build --release` first. Needs requests and numpy (the venv that
`scripts/test.sh` builds: `target/test-venv/bin/python bench/metadata.py`) and PostgreSQL's
server binaries (`--pg-bin`, default the newest /usr/lib/postgresql/*/bin); run as root it
starts the cluster as the `postgres` user, as the tests do. Both servers keep their chunks in
files, so only the metadata differs.

Two codemerge servers run side by side, one on its embedded index (sled), one with
`--metadata` on a fresh PostgreSQL cluster on loopback (fsync on, the defaults), and take
turns on every measure (these machines are shared and noisy: compare the ratios):
  upload : N small uploads (a 4 KiB checkpoint, a 16-dim fingerprint), one after the other,
           each one commit: uploads per second.
  select : N `POST .../select {"k": 5}` on the same codebook: reads never touch the database,
           so this should be the same on both.
  delete : N/2 entry deletes, each one commit.
"""
import argparse
import glob
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
import requests

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TARGET = os.environ.get("CARGO_TARGET_DIR", os.path.join(ROOT, "target"))
DIM = 16


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def as_postgres(cmd):
    return ["runuser", "-u", "postgres", "--"] + cmd if os.geteuid() == 0 else cmd


def start_pg(pg_bin, work):
    data = os.path.join(work, "pg")
    os.makedirs(data)
    if os.geteuid() == 0:
        os.chmod(work, 0o755)
        subprocess.run(["chown", "postgres:", data], check=True)
    subprocess.run(as_postgres([f"{pg_bin}/initdb", "--auth=trust", "--username=codemerge", "-D", data]),
                   check=True, stdout=subprocess.DEVNULL)
    port = free_port()
    proc = subprocess.Popen(as_postgres([f"{pg_bin}/postgres", "-D", data, "-p", str(port),
                                         "-c", "listen_addresses=127.0.0.1",
                                         "-c", f"unix_socket_directories={data}"]),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    for _ in range(600):
        if subprocess.run([f"{pg_bin}/pg_isready", "-h", "127.0.0.1", "-p", str(port)],
                          stdout=subprocess.DEVNULL).returncode == 0:
            return proc, data, f"postgres://codemerge@127.0.0.1:{port}/postgres"
        time.sleep(0.05)
    raise SystemExit("postgres did not start")


def start_server(binary, data_dir, extra=(), env=None):
    """`codemerge serve` on a free loopback port, with `env` added to the environment."""
    p = subprocess.Popen([binary, "serve", "--listen", "127.0.0.1:0", "--data-dir", data_dir, *extra],
                         stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
                         env={**os.environ, **(env or {})})
    for line in p.stderr:
        if "listen=" in line:
            addr = line.split("listen=")[1].split()[0]
            threading.Thread(target=lambda: [None for _ in p.stderr], daemon=True).start()
            return p, f"http://{addr}"
    raise SystemExit("server did not start")


def checkpoint(i):
    """A 4 KiB safetensors file of its own content."""
    data = np.full(1024, float(i), np.float32).tobytes()
    header = b'{"w":{"dtype":"F32","shape":[1024],"data_offsets":[0,4096]}}'
    header += b" " * ((8 - len(header) % 8) % 8)
    return len(header).to_bytes(8, "little") + header + data


class Client:
    """One server's codebook and the three operations measured on it."""

    def __init__(self, url, n, rng):
        self.url, self.s = url, requests.Session()
        r = self.s.put(f"{url}/v1/codebooks/b", json={"fingerprint_dim": DIM, "lambda": 0.5})
        assert r.status_code == 201, r.text
        self.fps = rng.standard_normal((n, DIM)).tolist()

    def upload(self, i):
        files = {"fingerprint": (None, str(self.fps[i])), "checkpoint": ("c", checkpoint(i))}
        r = self.s.post(f"{self.url}/v1/codebooks/b/entries", files=files)
        assert r.status_code == 201, r.text

    def select(self, _):
        assert self.s.post(f"{self.url}/v1/codebooks/b/select", json={"k": 5}).status_code == 200

    def delete(self, i):
        assert self.s.delete(f"{self.url}/v1/codebooks/b/entries/{2 * i + 1}").status_code == 204


def measure(clients, op, n, slices=3):
    """Operations per second of `op` on each client, the clients taking turns slice by slice."""
    spent = {name: 0.0 for name in clients}
    per = n // slices
    for k in range(slices):
        for name, c in clients.items():
            t = time.perf_counter()
            for i in range(k * per, (k + 1) * per):
                getattr(c, op)(i)
            spent[name] += time.perf_counter() - t
    return {name: per * slices / spent[name] for name in clients}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=300)
    ap.add_argument("--bin", default=os.path.join(TARGET, "release", "codemerge"))
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin"))
    ap.add_argument("--pg-bin", default=found[-1] if found else None)
    args = ap.parse_args()
    if not args.pg_bin:
        raise SystemExit("no PostgreSQL server binaries: give --pg-bin")
    with tempfile.TemporaryDirectory() as work:
        pg, _, pg_url = start_pg(args.pg_bin, work)
        procs = []
        try:
            embedded = start_server(args.bin, os.path.join(work, "embedded"))
            on_pg = start_server(args.bin, os.path.join(work, "on-pg"), ["--metadata", pg_url])
            procs = [embedded[0], on_pg[0]]
            rng = np.random.default_rng(7)
            clients = {"embedded": Client(embedded[1], args.n, rng),
                       "postgres": Client(on_pg[1], args.n, rng)}
            results = {op: measure(clients, op, n)
                       for op, n in [("upload", args.n), ("select", args.n), ("delete", args.n // 2)]}
        finally:
            for p in procs:
                p.terminate()
                p.wait()
            pg.terminate()
            pg.wait()
    print(f"# metadata in PostgreSQL vs the embedded index, n = {args.n}, 2 cores")
    print(f"# {' '.join([os.path.relpath(sys.executable, ROOT)] + sys.argv)}")
    print(f"{'measure':10} {'embedded /s':>12} {'postgres /s':>12} {'ratio':>7}")
    for k in ["upload", "select", "delete"]:
        e, p = results[k]["embedded"], results[k]["postgres"]
        print(f"{k:10} {e:12.1f} {p:12.1f} {p / e:7.2f}")


if __name__ == "__main__":
    main()
