#!/usr/bin/env python3
"""Leverage benchmark: one adaptation step (insert + top-K query) of codemerge's incremental
engine against a from-scratch float64 numpy recompute on the same fingerprints in the same run,
and against one pass over Z (the floor), printed as ratios (targets: docs/PERFORMANCE.md).

    python3 bench/leverage.py [--sizes 1000,10000,100000] [--steps 30]

Builds `bench/leverage.rs` (the `bench_leverage` example) in release mode (CARGO_TARGET_DIR is
honoured), writes random fingerprints (d' = 1024, N(0, 1/d')) to a temporary file, runs the
engine for both normalizations, then times numpy on exactly those rows: A = Z^T Z / c +
lambda I, Cholesky, s_i = |L^-1 z_i|^2, top K. numpy may use every core; the engine uses one.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

D = 1024
K = 5
LAMBDA = 1e-3


def numpy_step(z32, c):
    """The released code's practice: everything from scratch, in float64."""
    z = z32.astype(np.float64)
    a = z.T @ z / c
    a[np.diag_indices_from(a)] += LAMBDA
    l = np.linalg.cholesky(a)
    y = np.linalg.solve(l, z.T) if z.shape[0] < 2048 else _trsm(l, z.T)
    s = np.einsum("ij,ij->j", y, y)
    top = np.argsort(-s, kind="stable")[:K]
    return s, top


def _trsm(l, b):
    try:
        from scipy.linalg import solve_triangular

        return solve_triangular(l, b, lower=True, check_finite=False)
    except ImportError:
        return np.linalg.solve(l, b)


def blas_info():
    try:
        from threadpoolctl import threadpool_info

        return [
            {k: i.get(k) for k in ("internal_api", "version", "num_threads", "architecture")}
            for i in threadpool_info()
        ]
    except ImportError:
        return "threadpoolctl not installed"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1000,10000,100000")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--numpy-repeats", type=int, default=2)
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    subprocess.run(
        ["cargo", "build", "--release", "--quiet", "--example", "bench_leverage"],
        cwd=root,
        check=True,
    )
    target = os.environ.get("CARGO_TARGET_DIR", os.path.join(root, "target"))
    binary = os.path.join(target, "release", "examples", "bench_leverage")

    print(f"# machine: {os.cpu_count()} cores; numpy {np.__version__}; BLAS: {blas_info()}")
    print(
        "# OPENBLAS_CORETYPE=%s OPENBLAS_L2_SIZE=%s"
        % (os.environ.get("OPENBLAS_CORETYPE"), os.environ.get("OPENBLAS_L2_SIZE"))
    )
    rng = np.random.default_rng(20240611)
    rows = []
    for n in sizes:
        total = n + args.steps
        z = (rng.standard_normal((total, D), dtype=np.float32) / np.float32(np.sqrt(D))).astype(
            np.float32
        )
        with tempfile.NamedTemporaryFile(suffix=".f32", delete=False) as f:
            path = f.name
            z.astype("<f4").tofile(f)
        try:
            for norm in ("top_k", "rows"):
                out = subprocess.run(
                    [binary, path, str(D), str(n), str(args.steps), norm, str(K)],
                    check=True,
                    capture_output=True,
                    text=True,
                ).stdout
                r = json.loads(out)
                c = float(n + args.steps) if norm == "rows" else float(K)
                best = float("inf")
                for _ in range(args.numpy_repeats):
                    t = time.perf_counter()
                    numpy_step(z, c)
                    best = min(best, time.perf_counter() - t)
                r["numpy_s"] = best
                rows.append(r)
                print(json.dumps(r), file=sys.stderr)
        finally:
            os.unlink(path)

    print()
    print(
        "| n | normalization | numpy recompute / step (median) | numpy / step (amortised) "
        "| step (median) / one pass over Z | step (amortised) / pass | candidates rescored |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            "| {n} | {normalization} | {a:.0f}x | {b:.0f}x | {c:.2f} | {e:.2f} | {cand:.0f} |".format(
                n=r["n"],
                normalization=r["normalization"],
                a=r["numpy_s"] / r["median_step_s"],
                b=r["numpy_s"] / r["amortised_step_s"],
                c=r["median_step_s"] / r["floor_s"],
                e=r["amortised_step_s"] / r["floor_s"],
                cand=r["median_candidates"] if r["normalization"] == "rows" else 0,
            )
        )
    print()
    print("| n | one pass over Z | step median | step mean | rebuild | P refresh | numpy |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            "| {n} {normalization} | {f:.2f} ms | {m:.2f} ms | {mean:.2f} ms | {rb:.2f} s | "
            "{rf:.2f} s | {np_:.3f} s |".format(
                n=r["n"],
                normalization=r["normalization"],
                f=1e3 * r["floor_s"],
                m=1e3 * r["median_step_s"],
                mean=1e3 * r["mean_step_s"],
                rb=r["rebuild_s"],
                rf=r["refresh_s"],
                np_=r["numpy_s"],
            )
        )


if __name__ == "__main__":
    main()
