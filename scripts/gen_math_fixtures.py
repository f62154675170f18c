#!/usr/bin/env python3
"""Float64 reference fixtures for codemerge's `src/math` (spec section 3), computed with numpy only.

Regenerate (deterministic, numpy's PCG64 with fixed seeds):

    python3 scripts/gen_math_fixtures.py

writes tests/fixtures/math/leverage.json and tests/fixtures/math/merge.json, checked by
tests/math_fixtures.rs. The formulas here are written straight from the spec, on purpose
unlike the Rust code: A^{-1} via np.linalg.solve (and cross-checked with np.linalg.inv),
exact rational arithmetic (fractions) for the badly scaled leverage cases, sign counting with
np.sign, trimming with a stable argsort (lexsort on (index, -|delta|)).

Input values: F32 as the shortest repr of each float32 (the consumer parses the JSON number as
f64 and casts it to f32, which this script checks gives back the same float32; the reference is
computed on the exact float32 values), F64 as decimals, F16 / BF16 as their exact float64 value.
"""
import json
import os
from fractions import Fraction

import numpy as np

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "fixtures", "math")


def f32_values(x):
    """Round to float32; returns the exact float32 values as float64 (the reference uses these)."""
    return np.asarray(x, dtype=np.float32).astype(np.float64)


def json_f32(x):
    """float32 values for the JSON: each float32's shortest repr, which the consumer parses as
    f64 and casts to f32; checked here to give back exactly the same float32."""
    out = []
    for v in np.asarray(x, dtype=np.float32).ravel():
        s = float(str(v))
        assert np.float32(s) == v
        out.append(s)
    return out


def json_values(dtype, x):
    return json_f32(x) if dtype == "F32" else np.asarray(x, dtype=np.float64).ravel().tolist()


def bf16_round(x):
    """float64 -> bfloat16 values (as float64), via float32 bits with round-to-nearest-even.

    (Going through float32 first is a double rounding, but the inputs here have at most 4
    significant decimal digits, far from any bf16 halfway point, and the result is exactly a
    bf16 value either way; the Rust side just stores it.)"""
    b = np.asarray(x, dtype=np.float32).view(np.uint32).astype(np.uint64)
    r = ((b + 0x7FFF + ((b >> 16) & 1)) >> 16) << 16
    return r.astype(np.uint32).view(np.float32).astype(np.float64)


def cast(dtype, x):
    x = np.asarray(x, dtype=np.float64)
    if dtype == "F64":
        return x
    if dtype == "F32":
        return f32_values(x)
    if dtype == "F16":
        return x.astype(np.float16).astype(np.float64)
    if dtype == "BF16":
        return bf16_round(x)
    raise ValueError(dtype)


# ---------------------------------------------------------------- leverage (spec 3.2)

def leverage_reference(z, lam, normalization, center, top_k):
    Z = np.array(z, dtype=np.float64)
    n = Z.shape[0]
    if center:
        Z = Z - Z.mean(axis=0, keepdims=True)
    c = float(n) if normalization == "rows" else float(top_k)
    A = Z.T @ Z / c + lam * np.eye(Z.shape[1])
    X = np.linalg.solve(A, Z.T)  # A^{-1} z_i as columns
    s = np.sum(Z.T * X, axis=0)
    s_inv = np.einsum("ij,jk,ik->i", Z, np.linalg.inv(A), Z)
    # The case is only a fair 1e-9 test if float64 numpy agrees with itself to well below it.
    assert np.allclose(s, s_inv, rtol=1e-11, atol=0), (np.max(np.abs(s / s_inv - 1)))
    return s


def leverage_exact_rational(z, lam, normalization, center, top_k):
    """The same formula in exact rational arithmetic (stdlib fractions), for the badly scaled
    cases where float64 numpy cannot itself reach 1e-9 (A's condition number is ~1e8)."""
    Z = [[Fraction(float(x)) for x in row] for row in np.asarray(z)]
    n, d = len(Z), len(Z[0])
    if center:
        mu = [sum(Z[i][j] for i in range(n)) / n for j in range(d)]
        Z = [[Z[i][j] - mu[j] for j in range(d)] for i in range(n)]
    c = Fraction(n) if normalization == "rows" else Fraction(top_k)
    lamf = Fraction(lam)
    # Augmented [A | Z^T], Gauss-Jordan elimination (A is SPD, so no pivoting is needed).
    M = [[sum(Z[r][i] * Z[r][j] for r in range(n)) / c + (lamf if i == j else 0) for j in range(d)]
         + [Z[r][i] for r in range(n)] for i in range(d)]
    for col in range(d):
        p = M[col][col]
        M[col] = [x / p for x in M[col]]
        for r in range(d):
            if r != col and M[r][col] != 0:
                f = M[r][col]
                M[r] = [a - f * b for a, b in zip(M[r], M[col])]
    # Column d + i of M is now A^{-1} z_i.
    return np.array([float(sum(Z[i][j] * M[j][d + i] for j in range(d))) for i in range(n)])


def leverage_cases(rng):
    cases = []
    shapes = [(5, 3), (3, 8), (12, 5), (6, 16), (30, 8), (8, 30), (1, 4), (20, 20), (40, 12)]
    for i, (n, d) in enumerate(shapes):
        for normalization, center, lam, top_k in [
            ("rows", False, 1e-3, 5),
            ("top_k", False, 0.5, 3),
            ("rows", True, 1e-2, 5),
            ("top_k", True, 1e-3, 7),
        ]:
            if center and n == 1:
                continue
            z = f32_values(rng.normal(size=(n, d)) + (0.5 if i % 2 else 0.0))
            z = z.reshape(n, d)
            s = leverage_reference(z, lam, normalization, center, top_k)
            cases.append(dict(name=f"random n={n} d={d} {normalization} center={center} lambda={lam}",
                              n=n, d=d, lam=lam, normalization=normalization, center=center,
                              top_k=top_k, z=json_f32(z), scores=s.tolist()))
    # Badly scaled: columns spanning 4 decades and two rows 30x larger than the rest, in
    # both the primal (n > d) and dual (n < d) shapes.
    for n, d in [(24, 6), (6, 24)]:
        z = rng.normal(size=(n, d)) * np.logspace(-2, 2, d)[None, :]
        z[: 2] *= 30.0
        z = f32_values(z).reshape(n, d)
        for normalization, center, lam in [("rows", False, 1e-3), ("top_k", True, 1e-2)]:
            s = leverage_exact_rational(z, lam, normalization, center, 5)
            # numpy's own float64 answer is only a sanity check here.
            Zc = z - z.mean(axis=0) if center else z
            c = n if normalization == "rows" else 5
            s_np = np.sum(Zc.T * np.linalg.solve(Zc.T @ Zc / c + lam * np.eye(d), Zc.T), axis=0)
            assert np.allclose(s, s_np, rtol=1e-5, atol=0)
            cases.append(dict(name=f"badly scaled n={n} d={d} {normalization} center={center}",
                              n=n, d=d, lam=lam, normalization=normalization, center=center,
                              top_k=5, z=json_f32(z), scores=s.tolist()))
    return cases


# ---------------------------------------------------------------- merges (spec 3.4)

def sign_consistent_reference(X, w, renormalize):
    sg = np.sign(X)  # -0.0 -> 0
    counts = {s: (sg == s).sum(axis=0) for s in (1.0, -1.0, 0.0)}
    best = np.maximum(np.maximum(counts[1.0], counts[-1.0]), counts[0.0])
    # For each checkpoint, is its sign one of the largest counts? The first such one decides.
    is_tied = np.stack([np.choose((sg[i] + 1).astype(int), [counts[-1.0], counts[0.0], counts[1.0]]) == best
                        for i in range(X.shape[0])])
    first = np.argmax(is_tied, axis=0)
    majority = sg[first, np.arange(X.shape[1])]
    keep = sg == majority
    merged = np.sum(w[:, None] * X * keep, axis=0)
    if renormalize:
        kw = np.sum(w[:, None] * keep, axis=0)
        merged = np.divide(merged, kw, out=np.zeros_like(merged), where=kw != 0)
    return merged


def linear_reference(X, w):
    return np.sum(w[:, None] * X, axis=0)


def ties_deltas(dtype, X, B):
    if dtype == "F64":
        return X - B[None, :]
    # F32: float32 subtraction (torch/mergekit); F16/BF16 values are float32-exact.
    return (X.astype(np.float32) - B.astype(np.float32)[None, :]).astype(np.float64)


def ties_reference(dtype, X, B, w, density, scale, renormalize):
    D = ties_deltas(dtype, X, B)
    K, N = D.shape
    keep_n = int(np.floor(density * N))
    trimmed = np.zeros_like(D, dtype=bool)
    for i in range(K):
        order = np.lexsort((np.arange(N), -np.abs(D[i])))  # largest |delta| first, lower index first
        trimmed[i, order[:keep_n]] = True
    Dt = np.where(trimmed, D, 0.0)
    elected = np.where(np.sum(w[:, None] * Dt, axis=0) >= 0, 1.0, -1.0)
    match = trimmed & (np.sign(D) == elected[None, :])
    mixed = np.sum(w[:, None] * D * match, axis=0)
    kw = np.sum(w[:, None] * match, axis=0)
    if renormalize:
        mixed = np.divide(mixed, kw, out=mixed.copy(), where=kw != 0)
    return np.where(match.any(axis=0), B + scale * mixed, B)


def bits_equal_all(X):
    b = X.view(np.uint64)
    return np.all(b == b[0:1], axis=0)


def merge_cases(rng):
    cases = []
    methods = [
        dict(method="sign_consistent", renormalize=False),
        dict(method="sign_consistent", renormalize=True),
        dict(method="linear"),
        dict(method="ties", density=1.0, scale=1.0, renormalize=True),
        dict(method="ties", density=0.7, scale=1.0, renormalize=True),
        dict(method="ties", density=0.3, scale=0.85, renormalize=False),
        dict(method="ties", density=0.7, scale=0.5, renormalize=False),
        dict(method="ties", density=0.3, scale=1.0, renormalize=True),
    ]
    for dtype in ["F32", "F64", "F16", "BF16"]:
        for style in ["integer", "continuous"]:
            for m in methods:
                K = int(rng.integers(2, 6))
                N = 40 if style == "integer" else 32
                if style == "integer":
                    # Small integers: many sign-count ties, equal |delta| at the trim cut, and with
                    # dyadic weights elected sums that are exactly zero (which elect +).
                    X = rng.integers(-2, 3, size=(K, N)).astype(np.float64)
                    B = rng.integers(-1, 2, size=N).astype(np.float64)
                    w = rng.integers(1, 5, size=K).astype(np.float64)
                    w = w / 2.0 ** np.ceil(np.log2(w.sum()))  # dyadic, sum <= 1
                else:
                    B = np.round(rng.normal(size=N), 3)
                    X = np.round(B[None, :] + rng.normal(size=(K, N)) * 0.1, 4)
                    w = rng.random(K) + 0.05
                    w = w / w.sum()
                X = cast(dtype, X).reshape(K, N)
                B = cast(dtype, B)
                # Bit-identical columns, one of them -0.0 everywhere.
                for j in rng.choice(N, size=4, replace=False):
                    X[:, j] = X[0, j]
                X[:, 1] = -0.0
                if m["method"] == "sign_consistent":
                    exact = sign_consistent_reference(X, w, m["renormalize"])
                elif m["method"] == "linear":
                    exact = linear_reference(X, w)
                else:
                    exact = ties_reference(dtype, X, B, w, m["density"], m["scale"], m["renormalize"])
                if m["method"] != "ties":
                    same = bits_equal_all(X)
                    exact = np.where(same, X[0], exact)
                case = dict(name=f"{dtype} {style} {m}", dtype=dtype, **m, weights=w.tolist(),
                            inputs=[json_values(dtype, row) for row in X],
                            exact=exact.tolist())
                if m["method"] == "ties":
                    case["base"] = json_values(dtype, B)
                cases.append(case)
    return cases


def main():
    rng = np.random.default_rng(20240611)
    os.makedirs(OUT, exist_ok=True)
    for name, cases in [("leverage.json", leverage_cases(rng)), ("merge.json", merge_cases(rng))]:
        path = os.path.join(OUT, name)
        with open(path, "w") as f:
            json.dump(dict(generator="scripts/gen_math_fixtures.py", numpy=np.__version__,
                           cases=cases), f, separators=(",", ":"))
        print(f"{path}: {len(cases)} cases, {os.path.getsize(path)} bytes")


if __name__ == "__main__":
    main()
