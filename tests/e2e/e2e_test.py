#!/usr/bin/env python3
"""End-to-end test of codemerge from Python, against the real binary over HTTP.

Checkpoints are written with the Python `safetensors` package (numpy arrays; BF16 bits built
by hand with round-to-nearest-even, no torch), uploaded to a freshly started server, merged by
the server, read back with the same package and compared with references computed here, in
numpy float64, directly from the rules (written out above the reference functions below, not
taken from the Rust code): leverage scores, selection order and weights, sign_consistent (with
the tie rule), linear and ties (trimming, elected sign, renormalisation, scale). It also checks
byte-for-byte round trips of stored checkpoints, a set of bad inputs (each answered with its
documented 4xx, nothing stored) and a restart on the same data directory.

Usage (from the repository root, after `cargo build`; `scripts/test.sh` runs it in its venv):

    python3 tests/e2e/e2e_test.py [PATH_TO_CODEMERGE_BINARY] [-v]

The binary defaults to $CODEMERGE_BIN, else target/debug/codemerge under the repository root.
Needs numpy, safetensors and requests (tests/requirements.txt). The last line printed
is `N passed, M failed`; the exit status is non-zero if any check failed.
"""

from __future__ import annotations

import fnmatch
import json
import math
import os
import re
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from fractions import Fraction

import numpy as np
import requests
import safetensors
import safetensors.numpy as stnp

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
VERBOSE = False

# ----------------------------------------------------------------------------------------------
# Check bookkeeping


class Checks:
    def __init__(self):
        self.passed = 0
        self.failed = 0
        self.failures: list[str] = []
        self.section = ""
        self.section_counts: dict[str, list[int]] = {}

    def start(self, section: str):
        self.section = section
        self.section_counts.setdefault(section, [0, 0])
        print(f"== {section}", flush=True)

    def check(self, name: str, ok: bool, detail: str = "") -> bool:
        counts = self.section_counts.setdefault(self.section, [0, 0])
        if ok:
            self.passed += 1
            counts[0] += 1
            if VERBOSE:
                print(f"  ok   {name}")
        else:
            self.failed += 1
            counts[1] += 1
            msg = f"[{self.section}] {name}" + (f": {detail}" if detail else "")
            self.failures.append(msg)
            print(f"  FAIL {name}" + (f": {detail}" if detail else ""), flush=True)
        return bool(ok)


C = Checks()


# ----------------------------------------------------------------------------------------------
# Server process


class Server:
    def __init__(self, binary: str, data_dir: str):
        self.log: list[str] = []
        env = dict(os.environ, CODEMERGE_LOG="info")
        self.proc = subprocess.Popen(
            [binary, "serve", "--listen", "127.0.0.1:0", "--data-dir", data_dir],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            env=env,
        )
        self._addr: str | None = None
        self._ready = threading.Event()
        threading.Thread(target=self._read_stderr, daemon=True).start()
        if not self._ready.wait(30) or self._addr is None:
            self.kill()
            raise RuntimeError("codemerge did not report listen=ADDR within 30 s; log:\n" + "\n".join(self.log[-20:]))
        self.base = f"http://{self._addr}"

    def _read_stderr(self):
        ansi = re.compile(r"\x1b\[[0-9;]*m")
        for raw in self.proc.stderr:
            line = ansi.sub("", raw.decode("utf-8", "replace").rstrip("\n"))
            self.log.append(line)
            if self._addr is None:
                m = re.search(r"listen=(\S+)", line)
                if m:
                    self._addr = m.group(1)
                    self._ready.set()
        self._ready.set()

    def url(self, path: str) -> str:
        return self.base + path

    def stop(self) -> int | None:
        """SIGTERM and wait for a graceful exit (SIGKILL after 15 s)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.kill()
        return self.proc.returncode

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                pass


# ----------------------------------------------------------------------------------------------
# Dtypes: BF16 by hand, ulps, decoding to float64


class Raw:
    """A tensor of a dtype numpy does not have, held as its bit patterns."""

    st_dtype = ""  # safetensors header name
    pkg_dtype = ""  # name the safetensors package takes in TensorSpec
    bits_dtype = np.uint8

    def __init__(self, bits: np.ndarray):
        assert bits.dtype == self.bits_dtype
        self.bits = np.asarray(bits, order="C")

    @property
    def shape(self):
        return self.bits.shape


class BF16(Raw):
    st_dtype, pkg_dtype, bits_dtype = "BF16", "bfloat16", np.uint16


class F8E4M3(Raw):
    st_dtype, pkg_dtype, bits_dtype = "F8_E4M3", "float8_e4m3fn", np.uint8


RAW_BITS = {"BF16": np.uint16, "F8_E4M3": np.uint8, "F8_E5M2": np.uint8}


def f32_to_bf16_bits(x) -> np.ndarray:
    """float32 -> bfloat16 bits, round to nearest, ties to even (inputs are finite)."""
    u = np.ascontiguousarray(np.asarray(x, dtype=np.float32)).view(np.uint32).astype(np.uint64)
    bias = ((u >> 16) & 1) + 0x7FFF
    return ((u + bias) >> 16).astype(np.uint16)


def bf16_bits_to_f32(bits: np.ndarray) -> np.ndarray:
    return (bits.astype(np.uint32) << 16).view(np.float32)


FLOAT_DTYPES = ("F64", "F32", "F16", "BF16")
# mantissa bits and smallest subnormal exponent of each narrow dtype (for 1-ulp tolerances)
ULP_PARAMS = {"F16": (10, -24), "BF16": (7, -133)}


def ulp(dtype: str, x: np.ndarray) -> np.ndarray:
    mant, min_exp = ULP_PARAMS[dtype]
    ax = np.abs(x)
    with np.errstate(divide="ignore"):
        e = np.floor(np.log2(np.where(ax > 0, ax, 1.0)))
    e = np.where(ax > 0, e, min_exp + mant)
    return np.exp2(np.maximum(e - mant, min_exp))


def save_st(tensors: dict) -> bytes:
    """Serialises with the safetensors package: numpy arrays through safetensors.numpy.save;
    when a BF16/F8 tensor is present, through safetensors.serialize (what safetensors.numpy.save
    calls), the data being the bit patterns. safetensors >= 0.8 takes TensorSpec; older releases
    take {"dtype", "shape", "data"} dicts."""
    if not any(isinstance(v, Raw) for v in tensors.values()):
        return stnp.save({k: np.asarray(v, order="C") for k, v in tensors.items()})
    keep = []
    specs = {}
    for k, v in tensors.items():
        if isinstance(v, Raw):
            arr, dtname = v.bits, v.pkg_dtype
        else:
            arr = np.asarray(v, order="C")  # (ascontiguousarray would make a 0-d array 1-d)
            dtname = arr.dtype.name
        keep.append(arr)
        if hasattr(safetensors, "TensorSpec"):
            specs[k] = safetensors.TensorSpec(dtype=dtname, shape=arr.shape, data_ptr=arr.ctypes.data, data_len=arr.nbytes)
        else:
            specs[k] = {"dtype": dtname, "shape": arr.shape, "data": arr.tobytes()}
    return bytes(safetensors.serialize(specs, metadata=None))


def load_st(data: bytes) -> dict:
    """name -> (dtype string, numpy array); BF16 and F8 as their bits. Uses safetensors.deserialize,
    which is exactly what safetensors.numpy.load calls (that function itself has no BF16 or F8)."""
    out = {}
    for name, v in safetensors.deserialize(data):
        dt = v["dtype"]
        if dt in RAW_BITS:
            arr = np.frombuffer(bytes(v["data"]), dtype=RAW_BITS[dt]).reshape(v["shape"])
        else:
            arr = np.frombuffer(bytes(v["data"]), dtype=stnp._getdtype(dt)).reshape(v["shape"])
        out[name] = (dt, arr)
    return out


def header_of(data: bytes) -> dict:
    (n,) = struct.unpack("<Q", data[:8])
    return json.loads(data[8 : 8 + n].decode("utf-8"))


def to_f64(dtype: str, arr: np.ndarray) -> np.ndarray:
    if dtype == "BF16":
        return bf16_bits_to_f32(arr).astype(np.float64)
    return arr.astype(np.float64)


def to_working(dtype: str, arr: np.ndarray) -> np.ndarray:
    """The dtype's working precision for the ties difference: f64 for F64, else f32."""
    if dtype == "F64":
        return arr.astype(np.float64)
    if dtype == "BF16":
        return bf16_bits_to_f32(arr)
    return arr.astype(np.float32)


def raw_bits(dtype: str, arr: np.ndarray) -> np.ndarray:
    view = {"F64": np.uint64, "F32": np.uint32, "F16": np.uint16, "BF16": np.uint16}[dtype]
    return np.ascontiguousarray(arr).view(view)


# ----------------------------------------------------------------------------------------------
# References, in float64, from the rules codemerge implements (the CodeMerge paper's leverage
# scores and sign-consistent merge, mergekit's TIES semantics; api/openapi.yaml names them):
# - leverage: rows z_i of Z (centred first with `center`), A = Z^T Z / c + lambda I with c = n
#   (`rows`) or the codebook's top_k (`top_k`), s_i = z_i^T A^-1 z_i, to a relative 1e-6.
# - sign_consistent: per element, the majority sign (+, - or 0) of the K values (a tie goes to
#   the first checkpoint in selection order whose sign is among the tied ones); merged = sum of
#   w_i x value over the values of that sign; `renormalize` divides by those w_i.
# - ties, with delta_i = value_i - base: keep each checkpoint's floor(density x numel) largest
#   |delta_i| of the tensor (equal magnitudes at the cut: the lower flat index); elected sign =
#   sign of sum_i w_i delta_i (0 counts as +); mixed = sum of w_i delta_i of that sign;
#   `renormalize` divides by those w_i (1 if none); merged = base + scale x mixed.
# - linear: sum_i w_i value_i.
# Tolerance, every method: F32/F64 |merged - exact| <= 1e-6 (largest input magnitude in the
# tensor + |exact|); F16/BF16 one unit in the last place of the output dtype. With
# sign_consistent and linear, an element whose K inputs are bit-identical comes out as that
# value, exactly.


def leverage_ref(Z: np.ndarray, lam: float, c: float, center: bool) -> np.ndarray:
    Z = Z.astype(np.float64)
    if center:
        Z = Z - Z.mean(axis=0, keepdims=True)
    A = Z.T @ Z / c + lam * np.eye(Z.shape[1])
    X = np.linalg.solve(A, Z.T)  # A^{-1} z_i as columns
    s = np.einsum("ij,ji->i", Z, X)
    for j in range(len(Z)):  # identical rows have exactly equal scores
        for i in range(j):
            if np.array_equal(Z[i], Z[j]):
                s[j] = s[i]
                break
    return s


def select_leverage_ref(seqs: list[int], scores: np.ndarray, k: int, weights: str):
    """k highest scores, highest first, equal scores: larger seq first."""
    order = sorted(range(len(seqs)), key=lambda i: (-scores[i], -seqs[i]))[: min(k, len(seqs))]
    sel = [seqs[i] for i in order]
    s = np.array([scores[i] for i in order])
    w = s / s.sum() if weights == "leverage" else np.full(len(sel), 1.0 / len(sel))
    return sel, w


def sign_consistent_ref(X: np.ndarray, w: np.ndarray, renormalize: bool) -> np.ndarray:
    """X: K x numel float64 (stored input values), w: K weights."""
    S = np.sign(X)  # -0.0 -> 0
    K, m = X.shape
    counts = np.stack([(S == 1).sum(0), (S == -1).sum(0), (S == 0).sum(0)])  # +, -, 0
    signs = np.array([1.0, -1.0, 0.0])
    best = counts.max(0)
    tied = counts == best  # 3 x m: which signs tie for the largest count
    maj = np.empty(m)
    for j in range(m):
        if tied[:, j].sum() == 1:
            maj[j] = signs[np.argmax(tied[:, j])]
        else:
            for i in range(K):  # first checkpoint, in selection order, whose sign is tied
                if tied[list(signs).index(S[i, j]), j]:
                    maj[j] = S[i, j]
                    break
    keep = S == maj[None, :]
    out = (w[:, None] * keep * X).sum(0)
    if renormalize:
        kw = (w[:, None] * keep).sum(0)
        out = np.where(kw != 0, out / np.where(kw != 0, kw, 1.0), 0.0)
    return out


def trim_mask(delta: np.ndarray, density: float) -> np.ndarray:
    """Keep floor(density*numel) largest |delta|, equal magnitudes at the cut to the lower flat
    index (stable argsort of -|delta|)."""
    m = delta.size
    keep_n = math.floor(density * m)
    mask = np.zeros(m, dtype=bool)
    if keep_n >= m:
        mask[:] = True
    elif keep_n > 0:
        order = np.argsort(-np.abs(delta), kind="stable")
        mask[order[:keep_n]] = True
    return mask


def ties_deltas(dtype: str, inputs: list[np.ndarray], base: np.ndarray) -> np.ndarray:
    """K x m: the deltas, taken in the dtype's working precision (f32 for F32/F16/BF16), promoted."""
    b = to_working(dtype, base).reshape(-1)
    return np.stack([(to_working(dtype, x).reshape(-1) - b).astype(np.float64) for x in inputs])


def ties_ref(dtype: str, inputs: list[np.ndarray], base: np.ndarray, w: np.ndarray, density: float, scale: float,
             renormalize: bool, exact_weights: bool, keep=None):
    """Returns (reference for the elected sign as computed exactly, alternative reference where the
    elected sign is within rounding of 0 or None, the mask of those ambiguous elements).
    `keep` (K x m) replaces the per-tensor trim (for trim "model")."""
    D = ties_deltas(dtype, inputs, base)
    if keep is None:
        keep = np.stack([trim_mask(d, density) for d in D])
    T = np.where(keep, D, 0.0)
    K, m = T.shape
    wd = w[:, None] * T
    total = wd.sum(0)
    mag = np.abs(wd).sum(0)
    # Exact sign of sum_i w_i delta_i with exact rational arithmetic on the f64 values.
    fw = [Fraction(float(x)) for x in w]
    exact_sign = np.empty(m)
    ambiguous = np.zeros(m, dtype=bool)
    for j in range(m):
        if mag[j] == 0:
            exact_sign[j] = 1.0
            continue
        if abs(total[j]) > 1e-9 * mag[j]:
            exact_sign[j] = 1.0 if total[j] > 0 else -1.0
            continue
        ex = sum((fw[i] * Fraction(float(T[i, j])) for i in range(K)), Fraction(0))
        exact_sign[j] = 1.0 if ex >= 0 else -1.0
        products_exact = all(Fraction(float(w[i] * T[i, j])) == fw[i] * Fraction(float(T[i, j])) for i in range(K))
        # Within rounding of 0: another summation order or precision may elect the other sign
        # (the elected-sign step of ties); only strict when every product is exact (dyadic weights, small
        # integers), where any f64 summation order gives the exact sum.
        if ex != 0 or not (exact_weights and products_exact):
            ambiguous[j] = True

    def finish(elected):
        match = (np.sign(T) == elected[None, :]) & (T != 0)
        mixed = (w[:, None] * T * match).sum(0)
        if renormalize:
            kw = (w[:, None] * match).sum(0)
            mixed = mixed / np.where(kw != 0, kw, 1.0)
        return to_f64(dtype, base).reshape(-1) + scale * mixed

    ref = finish(exact_sign)
    alt = finish(np.where(ambiguous, -exact_sign, exact_sign)) if ambiguous.any() else None
    return ref, alt, ambiguous


def compare_float(dtype: str, got: np.ndarray, ref: np.ndarray, maxin: float) -> np.ndarray:
    """Per-element pass mask under the merge tolerance (the same for every method)."""
    g = to_f64(dtype, got).reshape(-1)
    if dtype in ("F32", "F64"):
        return np.abs(g - ref) <= 1e-6 * (maxin + np.abs(ref))
    return np.abs(g - ref) <= ulp(dtype, ref)


# ----------------------------------------------------------------------------------------------
# The data set

N_ENTRIES = 12
DIM = 8
LAMBDA = 1e-2
TOP_K = 5
NAME = "e2e"  # leverage weights, rows, no centering; has a base
NAME2 = "e2e-topk"  # same fingerprints, normalization top_k, center true, top_k 4; no base
TOP_K2 = 4


def make_data(rng: np.random.Generator):
    fps = rng.standard_normal((N_ENTRIES, DIM)).astype(np.float32)
    fps[3] *= 3.0  # a spread of scores
    fps[8] *= 0.2
    fps[10] = fps[3]  # equal scores: the larger seq (11) is selected first

    def bf16(x):
        return BF16(f32_to_bf16_bits(np.asarray(x, dtype=np.float32)))

    frozen = {
        "f32.frozen": rng.standard_normal((16, 4)).astype(np.float32),
        "f64.frozen": rng.standard_normal(10),
        "bf16.frozen": bf16(rng.standard_normal(24)),
        "f16.frozen": rng.standard_normal(12).astype(np.float16),
    }
    shared_half = rng.standard_normal(20).astype(np.float32)
    shared_half[[0, 7]] = -0.0  # bit-identical -0.0 must come out as -0.0

    def cut_tensor(i):
        """Against a base of ones: 5 large deltas, then two deltas that are equal in f32 (-1.0) but
        not exactly (1.5*2^-30 - 1 and 2^-30 - 1), then small ones. With density 0.6 (keep 6) the
        cut falls between the two: deltas taken in f32, as mergekit does, tie and the lower index
        (5) is kept; deltas taken exactly would keep index 6."""
        if i < 0:
            return np.ones(10, dtype=np.float32)
        big = (5 + rng.random(5) * 4) * rng.choice([-1, 1], 5)
        small = 1 + (rng.random(3) - 0.5) * 0.2
        return np.concatenate([1 + big, [1.5 * 2.0**-30, 2.0**-30], small]).astype(np.float32)

    def checkpoint(i):
        t = {}
        t["f32.w"] = rng.standard_normal((7, 13)).astype(np.float32)
        t["f32.w"].reshape(-1)[rng.choice(91, 15, replace=False)] = 0.0
        ints = rng.integers(-2, 3, size=60).astype(np.float32)
        t["f32.ints"] = np.where((ints == 0) & (rng.random(60) < 0.4), np.float32(-0.0), ints)  # -0.0 has sign 0
        t["f32.cut"] = cut_tensor(i)
        t["f32.empty"] = np.zeros((0, 3), dtype=np.float32)
        t["f8.scale"] = F8E4M3(rng.integers(0, 0x7F, size=4).astype(np.uint8))
        mixed = np.concatenate([shared_half, rng.standard_normal(20).astype(np.float32)])
        t["f32.mixed"] = mixed  # first half bit-identical across entries, second half not
        t["f32.scalar"] = np.array(rng.standard_normal(), dtype=np.float32)  # shape ()
        # Over 65,536 elements: ties trimming places its band from a sample (smaller tensors are
        # held whole), here and in the trim=model group.
        t["f32.big"] = (rng.standard_normal(150_000) * np.where(rng.random(150_000) < 0.02, 0, 1)).astype(np.float32)
        t["f16.w"] = (rng.standard_normal((5, 9)) * 3).astype(np.float16)
        t["f16.ints"] = rng.integers(-1, 2, size=40).astype(np.float16)
        t["bf16.w"] = bf16(rng.standard_normal(33) * 100)
        t["bf16.ints"] = bf16(rng.integers(-2, 3, size=30))
        t["f64.w"] = rng.standard_normal((4, 4, 3))
        t["f64.ints"] = rng.integers(-1, 2, size=25).astype(np.float64)
        t["i64.steps"] = np.array([i, 100 + i, -i * 7], dtype=np.int64)
        t["bool.mask"] = rng.random(10) < 0.5
        t["u8.code"] = rng.integers(0, 255, size=6).astype(np.uint8)
        for k, v in frozen.items():
            t[k] = v
        return dict(sorted(t.items()))

    ckpts = [checkpoint(i) for i in range(N_ENTRIES)]
    # The base: same schema. Frozen F32/F64/BF16 tensors equal the base (delta 0 everywhere);
    # the frozen F16 tensor differs from it.
    base = checkpoint(-1)
    base["f16.frozen"] = rng.standard_normal(12).astype(np.float16)
    base["f32.ints"] = rng.integers(-1, 2, size=60).astype(np.float32)
    return fps, ckpts, base


def as_stored(t) -> tuple[str, np.ndarray]:
    """(safetensors dtype, the numpy array as it is stored)."""
    if isinstance(t, Raw):
        return t.st_dtype, t.bits
    name = {np.float64: "F64", np.float32: "F32", np.float16: "F16", np.int64: "I64", np.bool_: "BOOL",
            np.uint8: "U8"}[t.dtype.type]
    return name, np.asarray(t)


# ----------------------------------------------------------------------------------------------
# HTTP helpers


def session() -> requests.Session:
    s = requests.Session()
    s.trust_env = False  # no proxies for loopback
    return s


def fp_json(z: np.ndarray) -> str:
    return json.dumps([float(x) for x in z.astype(np.float32)])


def upload(http, srv, name, fp_part, ckpt: bytes, metadata=None, binary_fp=False):
    files = []
    if binary_fp:
        files.append(("fingerprint", ("fp.bin", fp_part, "application/octet-stream")))
    else:
        files.append(("fingerprint", (None, fp_part)))
    files.append(("checkpoint", ("ckpt.safetensors", ckpt, "application/octet-stream")))
    if metadata is not None:
        files.append(("metadata", (None, json.dumps(metadata))))
    return http.post(srv.url(f"/v1/codebooks/{name}/entries"), files=files, timeout=30)


def parse_floats_header(v: str) -> list[float]:
    return [float(x) for x in v.split(",") if x != ""]


def chunk_files(data_dir: str) -> list[str]:
    """Every chunk file of the store (data/chunks/*/*, not the tmp directory)."""
    root = os.path.join(data_dir, "chunks")
    out = []
    for d in sorted(os.listdir(root)) if os.path.isdir(root) else []:
        if d == "tmp" or not os.path.isdir(os.path.join(root, d)):
            continue
        out.extend(os.path.join(d, f) for f in os.listdir(os.path.join(root, d)))
    return sorted(out)


def is_error_body(r) -> tuple[bool, str]:
    try:
        body = r.json()
    except ValueError:
        return False, f"not JSON: {r.content[:200]!r}"
    err = body.get("error") if isinstance(body, dict) else None
    ok = (isinstance(err, dict) and isinstance(err.get("code"), str) and re.fullmatch(r"[a-z][a-z0-9_]*", err["code"]) is not None
          and isinstance(err.get("message"), str) and len(err["message"]) > 0)
    return ok, json.dumps(body)[:300]


# ----------------------------------------------------------------------------------------------
# The test


class Ctx:
    pass


def section_setup(ctx, http, srv):
    C.start("1. codebooks, entries and base")
    cfg = {"fingerprint_dim": DIM, "lambda": LAMBDA, "normalization": "rows", "center": False, "top_k": TOP_K,
           "weights": "leverage", "method": "sign_consistent"}
    r = http.put(srv.url(f"/v1/codebooks/{NAME}"), json=cfg, timeout=30)
    C.check("create codebook -> 201", r.status_code == 201, f"{r.status_code} {r.text[:200]}")
    r = http.put(srv.url(f"/v1/codebooks/{NAME}"), json=cfg, timeout=30)
    C.check("same config again -> 200", r.status_code == 200, f"{r.status_code} {r.text[:200]}")
    r = http.put(srv.url(f"/v1/codebooks/{NAME}"), json=dict(cfg, top_k=TOP_K + 1), timeout=30)
    C.check("different config -> 409", r.status_code == 409, f"{r.status_code} {r.text[:200]}")
    cfg2 = {"fingerprint_dim": DIM, "lambda": LAMBDA, "normalization": "top_k", "center": True, "top_k": TOP_K2,
            "weights": "uniform"}
    r = http.put(srv.url(f"/v1/codebooks/{NAME2}"), json=cfg2, timeout=30)
    C.check("create second codebook (top_k, center) -> 201", r.status_code == 201, f"{r.status_code} {r.text[:200]}")
    r = http.put(srv.url("/v1/codebooks/e2e-empty"), json={"fingerprint_dim": DIM}, timeout=30)
    C.check("create empty codebook -> 201", r.status_code == 201, f"{r.status_code} {r.text[:200]}")

    # our BF16 writer rounds to nearest, ties to even
    probe = np.array([1.00390625, 1.01171875, -1.0048828125, 3.0e38, 1e-40], dtype=np.float32)
    C.check("local f32 -> bf16 rounding is round-to-nearest-even",
            f32_to_bf16_bits(probe).tolist() == [0x3F80, 0x3F82, 0xBF81, 0x7F62, 0x0001],
            str([hex(x) for x in f32_to_bf16_bits(probe).tolist()]))
    ctx.files = [save_st(t) for t in ctx.ckpts]
    # sanity of our own writer: what the package reads back is what we built
    back = load_st(ctx.files[0])
    same = all(np.array_equal(back[k][1], as_stored(v)[1]) and back[k][0] == as_stored(v)[0] for k, v in ctx.ckpts[0].items())
    C.check("local safetensors round trip (incl. BF16 bits)", same and set(back) == set(ctx.ckpts[0]))

    ctx.seqs = []
    for i, (z, f) in enumerate(zip(ctx.fps, ctx.files)):
        binary = i % 2 == 1  # half the fingerprints as little-endian f32 bytes
        part = z.astype("<f4").tobytes() if binary else fp_json(z)
        r = upload(http, srv, NAME, part, f, metadata={"i": i, "note": "e2e"}, binary_fp=binary)
        ok = r.status_code == 201
        body = r.json() if ok else {}
        C.check(f"upload entry {i} -> 201 seq {i + 1}", ok and body.get("seq") == i + 1 and body.get("metadata") == {"i": i, "note": "e2e"},
                f"{r.status_code} {r.text[:300]}")
        ctx.seqs.append(body.get("seq", i + 1))
        r2 = upload(http, srv, NAME2, fp_json(z), f)
        if r2.status_code != 201:
            C.check(f"upload entry {i} to {NAME2}", False, f"{r2.status_code} {r2.text[:300]}")
    ctx.base_file = save_st(ctx.base)
    r = http.put(srv.url(f"/v1/codebooks/{NAME}/base"), data=ctx.base_file, timeout=30)
    C.check("PUT base -> 201", r.status_code == 201, f"{r.status_code} {r.text[:200]}")
    r = http.get(srv.url(f"/v1/codebooks/{NAME}/base"), timeout=30)
    C.check("GET base is byte-identical", r.status_code == 200 and r.content == ctx.base_file, f"{r.status_code} len {len(r.content)}")
    r = http.get(srv.url(f"/v1/codebooks/{NAME}"), timeout=30)
    st = r.json().get("stats", {}) if r.ok else {}
    C.check("stats.entries == 12", st.get("entries") == N_ENTRIES, json.dumps(r.json() if r.ok else r.text)[:300])
    for i in (0, 1):
        r = http.get(srv.url(f"/v1/codebooks/{NAME}/entries/{i + 1}/fingerprint"), timeout=30)
        got = np.array(r.json().get("fingerprint", []), dtype=np.float64) if r.ok else np.array([])
        C.check(f"fingerprint {i + 1} stored as the f32 values sent ({'binary' if i else 'JSON'})",
                got.shape == (DIM,) and np.array_equal(got.astype(np.float32), ctx.fps[i]), f"{got} vs {ctx.fps[i]}")


def section_leverage(ctx, http, srv):
    C.start("2. leverage scores against numpy float64")
    Z = ctx.fps.astype(np.float64)  # the f32-rounded fingerprints, exactly
    n = len(Z)
    cases = [
        (NAME, "", "rows", False, n, TOP_K, "leverage"),
        (NAME, "?center=true", "rows", True, n, TOP_K, "leverage"),
        (NAME, "?normalization=top_k", "top_k", False, TOP_K, TOP_K, "leverage"),
        (NAME, "?normalization=top_k&center=true&k=3", "top_k", True, TOP_K, 3, "leverage"),
        (NAME, "?lambda=0.5&k=7", "rows", False, n, 7, "leverage"),
        (NAME2, "", "top_k", True, TOP_K2, TOP_K2, "uniform"),
        (NAME2, "?k=2", "top_k", True, TOP_K2, 2, "uniform"),
        (NAME2, "?normalization=rows&center=false", "rows", False, n, TOP_K2, "uniform"),
    ]
    ctx.ref_scores = None
    for name, q, norm, center, c, k, wkind in cases:
        lam = 0.5 if "lambda=0.5" in q else LAMBDA
        label = f"{name}{q or ' (codebook config)'}"
        r = http.get(srv.url(f"/v1/codebooks/{name}/leverage{q}"), timeout=30)
        if not C.check(f"{label}: 200", r.status_code == 200, f"{r.status_code} {r.text[:200]}"):
            continue
        body = r.json()
        ref = leverage_ref(Z, lam, c, center)
        seqs = [e["seq"] for e in body["scores"]]
        got = np.array([e["score"] for e in body["scores"]])
        C.check(f"{label}: n, lambda, normalization, center echoed",
                body.get("n") == n and abs(body.get("lambda", -1) - lam) <= 1e-15 and body.get("normalization") == norm
                and body.get("center") == center, json.dumps({k2: body.get(k2) for k2 in ("n", "lambda", "normalization", "center")}))
        C.check(f"{label}: scores in seq order", seqs == list(range(1, n + 1)), str(seqs))
        rel = np.max(np.abs(got - ref) / np.abs(ref)) if got.shape == ref.shape else np.inf
        C.check(f"{label}: scores within 1e-6 relative of float64 (max rel {rel:.2e})", rel <= 1e-6,
                f"got {got.tolist()} ref {ref.tolist()}")
        sel, w = select_leverage_ref(list(range(1, n + 1)), ref, k, wkind)
        top = body.get("top_k", [])
        C.check(f"{label}: top_k order", [e["seq"] for e in top] == sel, f"{[e['seq'] for e in top]} vs {sel}")
        gw = np.array([e["weight"] for e in top])
        C.check(f"{label}: top_k weights ({wkind})", gw.shape == w.shape and np.allclose(gw, w, rtol=1e-6, atol=0),
                f"{gw.tolist()} vs {w.tolist()}")
        gs = np.array([e["score"] for e in top])
        C.check(f"{label}: top_k scores equal the listed scores", gs.shape == (len(sel),) and
                np.array_equal(gs, np.array([got[s - 1] for s in sel])), f"{gs}")
        if name == NAME and q == "":
            ctx.ref_scores = ref
    # Identical fingerprints (seq 4 and 11) have equal scores; with lambda 0.5 both are in the
    # top 7 and the larger seq must come first, in /leverage and /select alike.
    ref = leverage_ref(Z, 0.5, n, False)
    sel, w = select_leverage_ref(list(range(1, n + 1)), ref, 7, "leverage")
    r = http.post(srv.url(f"/v1/codebooks/{NAME}/select"), json={"strategy": "leverage", "k": 7, "lambda": 0.5}, timeout=30)
    got = r.json().get("selected", []) if r.ok else []
    C.check("select k=7 lambda=0.5: seq 11 and 4 both selected, 11 (larger seq) first",
            4 in sel and 11 in sel and [e["seq"] for e in got] == sel, f"{[e['seq'] for e in got]} vs {sel}")
    gw = np.array([e["weight"] for e in got])
    C.check("select k=7 lambda=0.5: leverage weights", gw.shape == w.shape and np.allclose(gw, w, rtol=1e-6, atol=0), f"{gw} vs {w}")
    # select endpoint agrees with the same rule
    r = http.post(srv.url(f"/v1/codebooks/{NAME}/select"), json={"strategy": "leverage", "k": 4, "weights": "uniform"}, timeout=30)
    sel, _ = select_leverage_ref(list(range(1, n + 1)), ctx.ref_scores, 4, "uniform")
    got = r.json().get("selected", []) if r.ok else []
    C.check("select leverage k=4 uniform: order and weights 1/4", [e["seq"] for e in got] == sel and
            all(abs(e["weight"] - 0.25) < 1e-15 for e in got), r.text[:300])


def merge_cases():
    methods = [
        ("sign_consistent", {"method": "sign_consistent", "renormalize": False}),
        ("sign_consistent+renorm", {"method": "sign_consistent", "renormalize": True}),
        ("linear", {"method": "linear"}),
        ("ties d=1", {"method": "ties", "density": 1.0}),
        ("ties d=1 s=0.85 norenorm", {"method": "ties", "density": 1.0, "scale": 0.85, "renormalize": False}),
        ("ties d=0.6 s=0.85", {"method": "ties", "density": 0.6, "scale": 0.85, "renormalize": True}),
        ("ties d=0.6 s=0.85 norenorm", {"method": "ties", "density": 0.6, "scale": 0.85, "renormalize": False}),
        # One cut over the model (the F32/F16/BF16 tensors: F64 has another key width).
        ("ties d=0.3 trim=model", {"method": "ties", "density": 0.3, "trim": "model",
                                   "tensors": ["f32.*", "f16.*", "bf16.*"]}),
        ("ties d=0.6 s=0.85 trim=model", {"method": "ties", "density": 0.6, "scale": 0.85, "trim": "model",
                                          "tensors": ["f32.*", "f16.*", "bf16.*"]}),
    ]
    selections = [
        ("leverage k=5", {"strategy": "leverage", "k": 5}),
        # dyadic weights: every product with a small-integer delta is exact, so the elected-sign
        # rule "an exact 0 counts as +" is checked strictly; K = 6 gives 2-2-2 sign ties.
        ("explicit", {"strategy": "explicit", "seqs": [7, 2, 11, 4, 9, 1], "weights": [1, 1, 2, 4, 4, 4]}),
    ]
    for sname, sel in selections:
        for mname, m in methods:
            yield f"{sname} / {mname}", dict(sel, **m)


def check_merge(ctx, http, srv, label, req, r=None):
    if r is None:
        r = http.post(srv.url(f"/v1/codebooks/{NAME}/merge"), json=req, timeout=60)
    if not C.check(f"{label}: 200", r.status_code == 200, f"{r.status_code} {r.text[:300]}"):
        return None
    data = r.content
    C.check(f"{label}: Content-Length == body length", r.headers.get("Content-Length") == str(len(data)),
            f"{r.headers.get('Content-Length')} vs {len(data)}")
    try:
        out = load_st(data)
        meta = header_of(data).get("__metadata__", {}) or {}
    except Exception as e:  # noqa: BLE001
        C.check(f"{label}: valid safetensors", False, repr(e))
        return None

    # selection: the reference rule, the headers, the metadata and /select agree
    if req["strategy"] == "explicit":
        sel = list(req["seqs"])
        w = np.array(req["weights"], dtype=np.float64)
        w = w / w.sum()
    else:
        sel, w = select_leverage_ref(ctx.seqs, ctx.ref_scores, req["k"], "leverage")
    hsel = [int(x) for x in r.headers.get("X-Codemerge-Selected", "").split(",") if x]
    hw = parse_floats_header(r.headers.get("X-Codemerge-Weights", ""))
    C.check(f"{label}: X-Codemerge-Selected is the reference selection", hsel == sel, f"{hsel} vs {sel}")
    C.check(f"{label}: X-Codemerge-Weights match the reference weights", len(hw) == len(w) and np.allclose(hw, w, rtol=1e-9, atol=0),
            f"{hw} vs {w.tolist()}")
    try:
        msel = json.loads(meta.get("codemerge.selected", "null"))
        mw = json.loads(meta.get("codemerge.weights", "null"))
        copied = json.loads(meta.get("codemerge.copied", "null"))
    except ValueError as e:
        C.check(f"{label}: metadata is JSON", False, f"{e}: {meta}")
        return None
    C.check(f"{label}: codemerge.selected == header", msel == hsel, f"{msel} vs {hsel}")
    C.check(f"{label}: codemerge.weights == header", isinstance(mw, list) and [float(x) for x in mw] == hw, f"{mw} vs {hw}")
    C.check(f"{label}: codemerge.method", meta.get("codemerge.method") == req.get("method", "sign_consistent"), str(meta))
    selbody = {k: v for k, v in req.items() if k in ("strategy", "k", "seed", "seqs", "weights")}
    rs = http.post(srv.url(f"/v1/codebooks/{NAME}/select"), json=selbody, timeout=30)
    ssel = rs.json().get("selected", []) if rs.ok else []
    C.check(f"{label}: /select gives the same seqs and weights",
            [e["seq"] for e in ssel] == hsel and [float(e["weight"]) for e in ssel] == hw, rs.text[:300])

    idx = [ctx.seqs.index(s) for s in sel]
    inputs = [ctx.ckpts[i] for i in idx]
    wanted = {n for n in inputs[0] if not req.get("tensors") or any(fnmatch.fnmatchcase(n, g) for g in req["tensors"])}
    expected_copied = sorted(k for k, v in inputs[0].items() if k in wanted and as_stored(v)[0] not in FLOAT_DTYPES)
    C.check(f"{label}: codemerge.copied lists the non-float tensors", isinstance(copied, list) and sorted(copied) == expected_copied,
            f"{copied} vs {expected_copied}")
    C.check(f"{label}: every tensor asked for is in the output", set(out) == wanted, f"{sorted(out)}")

    method = req.get("method", "sign_consistent")
    model_keep = {}
    if method == "ties" and req.get("trim") == "model":
        # One cut per checkpoint over all its merged float tensors, flat in the output's order
        # (equal magnitudes at the cut go to the lower flat index across tensors too).
        hdr = {k: v for k, v in header_of(data).items() if k != "__metadata__"}
        order = [n for n in sorted(hdr, key=lambda n: hdr[n]["data_offsets"][0]) if hdr[n]["dtype"] in FLOAT_DTYPES]
        per = {n: ties_deltas(as_stored(inputs[0][n])[0], [as_stored(c[n])[1] for c in inputs],
                              as_stored(ctx.base[n])[1]) for n in order}
        flat = np.concatenate([per[n] for n in order], axis=1)
        keep = np.stack([trim_mask(d, req.get("density", 1.0)) for d in flat])
        at = 0
        for n in order:
            model_keep[n] = keep[:, at:at + per[n].shape[1]]
            at += per[n].shape[1]
    for tname, tval in inputs[0].items():
        if tname not in out:
            continue
        dtype, _ = as_stored(tval)
        gdt, garr = out[tname]
        if not C.check(f"{label}: {tname} dtype/shape", gdt == dtype and tuple(garr.shape) == tuple(np.shape(as_stored(tval)[1])),
                       f"{gdt} {garr.shape}"):
            continue
        if dtype not in FLOAT_DTYPES:
            C.check(f"{label}: {tname} copied from the first selected (seq {sel[0]})",
                    garr.tobytes() == as_stored(tval)[1].tobytes(), f"{garr} vs {as_stored(tval)[1]}")
            continue
        stored = [as_stored(c[tname])[1] for c in inputs]
        X = np.stack([to_f64(dtype, a).reshape(-1) for a in stored])
        bits = np.stack([raw_bits(dtype, a).reshape(-1) for a in stored])
        identical = (bits == bits[0:1]).all(0)
        alt = None
        amb = np.zeros(X.shape[1], dtype=bool)
        if method == "sign_consistent":
            ref = sign_consistent_ref(X, w, req.get("renormalize", False))
            maxin = np.abs(X).max(initial=0.0)
        elif method == "linear":
            ref = (w[:, None] * X).sum(0)
            maxin = np.abs(X).max(initial=0.0)
        else:
            base_arr = as_stored(ctx.base[tname])[1]
            ref, alt, amb = ties_ref(dtype, stored, base_arr, w, req.get("density", 1.0), req.get("scale", 1.0),
                                     req.get("renormalize", True), exact_weights=req["strategy"] == "explicit",
                                     keep=model_keep.get(tname))
            maxin = max(np.abs(X).max(initial=0.0), np.abs(to_f64(dtype, base_arr)).max(initial=0.0))
        ok = compare_float(dtype, garr, ref, maxin)
        if alt is not None:
            ok = ok | (amb & compare_float(dtype, garr, alt, maxin))
        g = to_f64(dtype, garr).reshape(-1)
        bad = np.flatnonzero(~ok)
        detail = ""
        if bad.size:
            j = bad[0]
            detail = (f"{bad.size}/{ok.size} elements off, first at {j}: got {g[j]!r} want {ref[j]!r}; inputs {X[:, j].tolist()}"
                      + (f" base {to_f64(dtype, as_stored(ctx.base[tname])[1]).reshape(-1)[j]!r}" if method == "ties" else ""))
        note = f" ({int(amb.sum())} elected-sign elements within rounding of 0)" if amb.any() else ""
        C.check(f"{label}: {tname} ({dtype}) within tolerance{note}", bad.size == 0, detail)
        if method in ("sign_consistent", "linear") and identical.any():
            gb = raw_bits(dtype, garr).reshape(-1)
            nb = int((gb[identical] != bits[0][identical]).sum())
            C.check(f"{label}: {tname} bit-identical inputs come out exactly ({int(identical.sum())} elements)", nb == 0,
                    f"{nb} differ")
        if method == "ties":
            base_bits = raw_bits(dtype, as_stored(ctx.base[tname])[1]).reshape(-1)
            if identical.all() and (bits[0] == base_bits).all():
                C.check(f"{label}: {tname} frozen (= base) comes out bit-identical",
                        np.array_equal(raw_bits(dtype, garr).reshape(-1), base_bits))
    return data


def section_merges(ctx, http, srv):
    C.start("3. merges against the rules in numpy")
    ctx.merged = {}
    for label, req in merge_cases():
        ctx.merged[label] = (req, check_merge(ctx, http, srv, label, req))
    # The GET form gives the same bytes as the POST form.
    req, posted = ctx.merged["explicit / ties d=0.6 s=0.85 norenorm"]
    r = http.get(srv.url(f"/v1/codebooks/{NAME}/merged"), params={
        "strategy": "explicit", "seqs": ",".join(map(str, req["seqs"])), "weights": ",".join(map(str, req["weights"])),
        "method": "ties", "density": "0.6", "scale": "0.85", "renormalize": "false"}, timeout=60)
    C.check("GET /merged == POST /merge bytes", r.status_code == 200 and posted is not None and r.content == posted,
            f"{r.status_code} {len(r.content)}")
    # Codebook defaults: no method -> sign_consistent, leverage top_k 5.
    r = http.post(srv.url(f"/v1/codebooks/{NAME}/merge"), json={}, timeout=60)
    C.check("empty merge request == leverage k=5 sign_consistent", r.status_code == 200 and
            r.content == ctx.merged["leverage k=5 / sign_consistent"][1], f"{r.status_code}")
    # Restricting the output with globs.
    r = http.post(srv.url(f"/v1/codebooks/{NAME}/merge"), json={"tensors": ["bf16.*", "i64.*"], "method": "linear"}, timeout=60)
    names = sorted(load_st(r.content)) if r.ok else []
    C.check("tensors globs restrict the output", names == ["bf16.frozen", "bf16.ints", "bf16.w", "i64.steps"], f"{r.status_code} {names}")
    if r.ok:
        full = load_st(ctx.merged["leverage k=5 / linear"][1])
        part = load_st(r.content)
        C.check("restricted output equals the full merge's tensors", all(np.array_equal(part[k][1], full[k][1]) for k in names))


def section_roundtrip(ctx, http, srv):
    C.start("4. stored checkpoints come back byte for byte")
    for i, f in enumerate(ctx.files):
        r = http.get(srv.url(f"/v1/codebooks/{NAME}/entries/{i + 1}/checkpoint"), timeout=30)
        C.check(f"entry {i + 1} checkpoint byte-identical", r.status_code == 200 and r.content == f,
                f"{r.status_code} len {len(r.content)} vs {len(f)}")


def section_bad_inputs(ctx, http, srv):
    C.start("5. bad inputs: 4xx, JSON error, nothing changes")

    def snapshot():
        cb = http.get(srv.url(f"/v1/codebooks/{NAME}"), timeout=30).json()
        lev = http.get(srv.url(f"/v1/codebooks/{NAME}/leverage"), timeout=30).json()
        base = http.get(srv.url(f"/v1/codebooks/{NAME}/base"), timeout=30).content
        ent = http.get(srv.url(f"/v1/codebooks/{NAME}/entries?limit=1000"), timeout=30).json()
        return cb, lev, base, ent, chunk_files(ctx.data_dir)

    before = snapshot()
    good = ctx.files[0]
    t_nan = dict(ctx.ckpts[0])
    t_nan["f32.w"] = t_nan["f32.w"].copy()
    t_nan["f32.w"][2, 3] = np.nan
    t_inf = dict(ctx.ckpts[0])
    t_inf["f16.w"] = t_inf["f16.w"].copy()
    t_inf["f16.w"][1, 1] = np.inf
    t_bnan = dict(ctx.ckpts[0])
    bb = t_bnan["bf16.w"].bits.copy()
    bb[5] = 0x7FC0
    t_bnan["bf16.w"] = BF16(bb)
    t_schema = dict(ctx.ckpts[0])
    t_schema["f64.w"] = t_schema["f64.w"].astype(np.float32)
    z = fp_json(ctx.fps[0])
    fp_nan = ctx.fps[0].astype("<f4").copy()
    fp_nan[3] = np.nan  # JSON has no NaN: sent as little-endian f32 bytes
    cases = [
        ("truncated checkpoint", lambda: upload(http, srv, NAME, z, good[:-7])),
        ("truncated header", lambda: upload(http, srv, NAME, z, good[:20])),
        ("trailing bytes", lambda: upload(http, srv, NAME, z, good + b"\0\0\0\0")),
        ("NaN in an F32 tensor", lambda: upload(http, srv, NAME, z, save_st(t_nan))),
        ("Inf in an F16 tensor", lambda: upload(http, srv, NAME, z, save_st(t_inf))),
        ("NaN in a BF16 tensor", lambda: upload(http, srv, NAME, z, save_st(t_bnan))),
        ("schema mismatch (F64 -> F32)", lambda: upload(http, srv, NAME, z, save_st(t_schema))),
        ("fingerprint of length 7", lambda: upload(http, srv, NAME, fp_json(ctx.fps[0][:7]), good)),
        ("fingerprint of length 9 (binary)", lambda: upload(http, srv, NAME, np.zeros(9, "<f4").tobytes(), good, binary_fp=True)),
        ("NaN in a fingerprint (binary)", lambda: upload(http, srv, NAME, fp_nan.tobytes(), good, binary_fp=True)),
        ("truncated base", lambda: http.put(srv.url(f"/v1/codebooks/{NAME}/base"), data=ctx.base_file[:-3], timeout=30)),
        ("unknown strategy", lambda: http.post(srv.url(f"/v1/codebooks/{NAME}/merge"), json={"strategy": "best"}, timeout=30)),
        ("unknown strategy (GET)", lambda: http.get(srv.url(f"/v1/codebooks/{NAME}/merged?strategy=best"), timeout=30)),
        ("unknown strategy (select)", lambda: http.post(srv.url(f"/v1/codebooks/{NAME}/select"), json={"strategy": "best"}, timeout=30)),
        ("unknown method", lambda: http.post(srv.url(f"/v1/codebooks/{NAME}/merge"), json={"method": "dare"}, timeout=30)),
        ("unknown trim", lambda: http.post(srv.url(f"/v1/codebooks/{NAME}/merge"),
                                           json={"method": "ties", "density": 0.5, "trim": "layer"}, timeout=30)),
        ("trim model over F64 and F32 tensors", lambda: http.post(srv.url(f"/v1/codebooks/{NAME}/merge"),
                                                                 json={"method": "ties", "density": 0.5, "trim": "model"}, timeout=30)),
        ("density 1.5", lambda: http.post(srv.url(f"/v1/codebooks/{NAME}/merge"), json={"method": "ties", "density": 1.5}, timeout=30)),
        ("density 0", lambda: http.post(srv.url(f"/v1/codebooks/{NAME}/merge"), json={"method": "ties", "density": 0}, timeout=30)),
        ("k = 0", lambda: http.post(srv.url(f"/v1/codebooks/{NAME}/merge"), json={"k": 0}, timeout=30)),
        ("lambda = 0", lambda: http.get(srv.url(f"/v1/codebooks/{NAME}/leverage?lambda=0"), timeout=30)),
        ("explicit unknown seq", lambda: http.post(srv.url(f"/v1/codebooks/{NAME}/merge"), json={"strategy": "explicit", "seqs": [99]}, timeout=30)),
        ("ties without a base", lambda: http.post(srv.url(f"/v1/codebooks/{NAME2}/merge"), json={"method": "ties"}, timeout=30)),
        ("merge on an empty codebook", lambda: http.post(srv.url("/v1/codebooks/e2e-empty/merge"), json={}, timeout=30)),
        ("unknown codebook", lambda: http.post(srv.url("/v1/codebooks/nope/merge"), json={}, timeout=30)),
    ]
    for label, call in cases:
        r = call()
        ok_body, body = is_error_body(r)
        C.check(f"{label}: 4xx with a JSON error body", 400 <= r.status_code < 500 and ok_body, f"{r.status_code} {body}")
    after = snapshot()
    C.check("codebook stats unchanged", after[0] == before[0], f"{before[0]} -> {after[0]}")
    C.check("leverage scores unchanged", after[1] == before[1])
    C.check("base unchanged", after[2] == before[2])
    C.check("entry list unchanged", after[3] == before[3])
    C.check(f"chunk files on disk unchanged ({len(before[4])} files)", len(before[4]) > 0 and after[4] == before[4],
            f"added {sorted(set(after[4]) - set(before[4]))[:5]}, removed {sorted(set(before[4]) - set(after[4]))[:5]}")


def section_restart(ctx, http, srv_box, binary, data_dir):
    C.start("6. restart on the same data directory")
    srv = srv_box[0]
    lev_q = ["", "?center=true&normalization=top_k"]
    before = [http.get(srv.url(f"/v1/codebooks/{NAME}/leverage{q}"), timeout=30).json() for q in lev_q]
    before2 = http.get(srv.url(f"/v1/codebooks/{NAME2}/leverage"), timeout=30).json()
    req, merged = ctx.merged["leverage k=5 / ties d=0.6 s=0.85"]
    rc = srv.stop()
    C.check("SIGTERM: clean exit", rc == 0, f"exit status {rc}")
    srv = Server(binary, data_dir)
    srv_box[0] = srv
    after = [http.get(srv.url(f"/v1/codebooks/{NAME}/leverage{q}"), timeout=30).json() for q in lev_q]
    for q, b, a in zip(lev_q, before, after):
        C.check(f"leverage{q or ' (codebook config)'} identical after restart", a == b, f"{b} -> {a}")
    after2 = http.get(srv.url(f"/v1/codebooks/{NAME2}/leverage"), timeout=30).json()
    C.check(f"{NAME2} leverage identical after restart", after2 == before2)
    r = http.post(srv.url(f"/v1/codebooks/{NAME}/merge"), json=req, timeout=60)
    C.check("ties merge byte-identical after restart", r.status_code == 200 and merged is not None and r.content == merged,
            f"{r.status_code} {len(r.content)}")
    r = http.get(srv.url(f"/v1/codebooks/{NAME}/entries/5/checkpoint"), timeout=30)
    C.check("a checkpoint byte-identical after restart", r.status_code == 200 and r.content == ctx.files[4])


def main(argv: list[str]) -> int:
    global VERBOSE
    args = [a for a in argv[1:] if a not in ("-v", "--verbose")]
    VERBOSE = len(args) != len(argv) - 1
    binary = args[0] if args else os.environ.get("CODEMERGE_BIN", os.path.join(REPO_ROOT, "target", "debug", "codemerge"))
    if not os.path.isabs(binary) and not os.path.exists(binary):
        binary = os.path.join(REPO_ROOT, binary)
    t0 = time.monotonic()
    print(f"codemerge binary: {binary}")
    if not os.access(binary, os.X_OK):
        print(f"the binary {binary} is missing or not executable (build with cargo build, or pass its path)")
        print("0 passed, 1 failed")
        return 1

    # SIGTERM (e.g. a CI timeout) unwinds through the finally below, which stops the server.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    rng = np.random.default_rng(20240611)
    ctx = Ctx()
    ctx.fps, ctx.ckpts, ctx.base = make_data(rng)
    tmp = tempfile.mkdtemp(prefix="codemerge-e2e-")
    data_dir = ctx.data_dir = os.path.join(tmp, "data")
    srv_box = [None]
    http = session()
    try:
        srv_box[0] = Server(binary, data_dir)
        print(f"server at {srv_box[0].base}, data in {data_dir}")
        for sec in (section_setup, section_leverage, section_merges, section_roundtrip, section_bad_inputs):
            try:
                sec(ctx, http, srv_box[0])
            except Exception:  # noqa: BLE001 - a crash in a section is a failure, not the end
                C.check(f"{sec.__name__} ran to the end", False, traceback.format_exc())
        try:
            section_restart(ctx, http, srv_box, binary, data_dir)
        except Exception:  # noqa: BLE001
            C.check("section_restart ran to the end", False, traceback.format_exc())
    except Exception:  # noqa: BLE001
        C.check("server start", False, traceback.format_exc())
    finally:
        if srv_box[0] is not None:
            srv_box[0].kill()
        shutil.rmtree(tmp, ignore_errors=True)

    print()
    print(f"summary ({time.monotonic() - t0:.1f} s):")
    for sec, (p, f) in C.section_counts.items():
        print(f"  {sec}: {p} passed, {f} failed")
    if C.failures:
        print("failures:")
        for f in C.failures:
            print("  - " + f[:2000])
    print(f"{C.passed} passed, {C.failed} failed")
    return 1 if C.failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
