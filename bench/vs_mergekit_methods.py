#!/usr/bin/env python3
"""codemerge's task-vector and geometric merges against mergekit's on the same inputs (issue 18).

    python3 bench/vs_mergekit_methods.py [--mb 50] [--weights 1,0.6,0.4] [--only WORD,...]
        [--bin target/release/codemerge] [--venv DIR] [--work DIR] [--keep]

The models, the server and mergekit's runs are bench/vs_mergekit.py's (same requirements,
same venv, same llama layout: a base and three F32 checkpoints base + delta_i with partly
shared signs and 2% exact zeros). Each case runs mergekit-yaml and the same merge through
POST .../merge, then compares every element of every tensor with codemerge's F32 tolerance,
|mergekit - codemerge| <= 1e-6 (largest input magnitude in the tensor + |codemerge|), and
reports the largest difference, time and peak memory of both.

Cases:
  - task_arithmetic, normalize false (mergekit's default; codemerge takes the explicit
    weights as sent) and lambda 1; and normalize true with lambda 0.7 (scale 0.7).
  - dare_linear and dare_ties at density 1: DARE draws nothing, so these are the
    deterministic structure of the DARE methods (mergekit's masks come from torch's RNG and
    cannot be reproduced; codemerge's from its pinned mask, so elementwise comparison at
    density < 1 is meaningless). dare_ties elects signs like TIES: an element whose elected
    sum is within rounding of 0 (|sum| <= 1e-6 sum |w_i delta_i|) may differ and is counted
    as explained, as in bench/vs_mergekit.py.
  - dare_linear at density 0.3 (rescale true): only statistics, which both must share: the
    share of elements whose merged delta is non-zero, and the L1 norm of the merged delta
    relative to the undropped one (mergekit's L1 rescaling keeps each input's norm).
  - breadcrumbs and breadcrumbs_ties at density 0.3, gamma 0.05: elementwise. An element where
    some input's |delta| equals the value at one of its two cuts (mergekit's sorted |delta| at
    the first or last kept position) may differ (the two break ties between equal magnitudes
    differently) and is counted as explained, as is an elected sum within rounding of 0 for
    breadcrumbs_ties.
  - della (normalize true, TIES's election) and della_linear at density 0.4, epsilon 0.1:
    statistics, as for DARE (both draw from their own generators).
  - the geometric merges: slerp (the base and checkpoint 1, t 0.3), nuslerp (checkpoints 1
    and 2 with their weights; and on deltas, mergekit's base_model, codemerge's use_base),
    multislerp (the three with their weights; and on deltas), karcher (the three, weighed
    equally as mergekit does: codemerge's explicit selection without weights is uniform),
    model_stock (the base and the three, plain mean: uniform weights; and filter_wise, a t per
    row of the last dimension), nuslerp with nuslerp_flatten false (per row, on the checkpoints
    and on deltas) and with nuslerp_row_wise too (per column along dim 0, both ways). Elementwise, at the
    F32 tolerance; where the two differ by more, each is compared with a float64 result of
    mergekit's definition computed here (numpy, per tensor), and an element where codemerge is
    within the tolerance of it and nearer than mergekit is counted as explained (mergekit
    sums norms and dot products over millions of elements in f32).
  - sce at select_topk 1 and 0.3 (mergekit's SCE; no weights: SCE weighs the inputs by their
    own squared deltas, so neither side gets any). Elementwise; an element may differ and is
    counted as explained when its variance across the inputs is within 4e-6 (relative) of the
    variance at the cut (torch computes the variance in f32 and ranks with topk, whose order
    among equal values is its own), or when the plain sum of its selected deltas is within
    rounding of 0 (the sign election).
Both tools start each run with the disk's queue empty (a sync before each): otherwise
codemerge's merge, written to a file as mergekit's is, met the write-back of mergekit's 673 MB
output from a second earlier. Each line gives both tools' wall and CPU seconds (the server's
CPU over the request), and the ratio of each: the CPU ratio moves less with the machine's load.
Exit status 1 when an element outside the tolerance is not explained, or the statistics
disagree by more than 1% (absolute) of the share or 2% of the norm.
"""
import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import vs_mergekit as vm  # noqa: E402  (the models, processes and file readers)


CASES = [
    # (tag, mergekit method, mergekit parameters, codemerge request)
    ("task_arithmetic", "task_arithmetic", {"normalize": False, "lambda": 1.0},
     {"method": "task_arithmetic"}),
    ("task_arithmetic normalize, lambda 0.7", "task_arithmetic", {"normalize": True, "lambda": 0.7},
     {"method": "task_arithmetic", "normalize": True, "scale": 0.7}),
    ("dare_linear density 1", "dare_linear", {"density": 1.0},
     {"method": "dare_linear", "density": 1.0}),
    ("dare_ties density 1", "dare_ties", {"density": 1.0},
     {"method": "dare_ties", "density": 1.0}),
    ("dare_linear density 0.3 (statistics)", "dare_linear", {"density": 0.3},
     {"method": "dare_linear", "density": 0.3, "seed": 1}),
    ("breadcrumbs density 0.3 gamma 0.05", "breadcrumbs", {"density": 0.3, "gamma": 0.05},
     {"method": "breadcrumbs", "density": 0.3, "gamma": 0.05}),
    ("breadcrumbs_ties density 0.3 gamma 0.05", "breadcrumbs_ties", {"density": 0.3, "gamma": 0.05},
     {"method": "breadcrumbs_ties", "density": 0.3, "gamma": 0.05}),
    ("della density 0.4 epsilon 0.1 (statistics)", "della", {"density": 0.4, "epsilon": 0.1},
     {"method": "della", "density": 0.4, "epsilon": 0.1, "seed": 1}),
    ("della_linear density 0.4 epsilon 0.1 (statistics)", "della_linear", {"density": 0.4, "epsilon": 0.1},
     {"method": "della_linear", "density": 0.4, "epsilon": 0.1, "seed": 1}),
    # The geometric merges: ("models" picks the checkpoints (1-based), "base" whether mergekit
    # gets base_model, "as_input" whether the base is also one of mergekit's models (slerp),
    # "weights" whether mergekit's models carry the weights).
    ("slerp t 0.3", "slerp", {"t": 0.3, "models": [1], "base": True, "as_input": True, "weights": False},
     {"method": "slerp", "t": 0.3, "seqs": [1], "weights": None}),
    ("nuslerp", "nuslerp", {"models": [1, 2], "base": False, "weights": True},
     {"method": "nuslerp", "seqs": [1, 2]}),
    ("nuslerp on deltas", "nuslerp", {"models": [1, 2], "base": True, "weights": True},
     {"method": "nuslerp", "use_base": True, "seqs": [1, 2]}),
    ("multislerp", "multislerp", {"models": [1, 2, 3], "base": False, "weights": True},
     {"method": "multislerp"}),
    ("multislerp on deltas", "multislerp", {"models": [1, 2, 3], "base": True, "weights": True},
     {"method": "multislerp", "use_base": True}),
    ("karcher", "karcher", {"models": [1, 2, 3], "base": False, "weights": False},
     {"method": "karcher", "weights": None}),
    ("model_stock", "model_stock", {"models": [1, 2, 3], "base": True, "weights": False},
     {"method": "model_stock", "weights": None}),
    ("nuslerp per row", "nuslerp", {"models": [1, 2], "base": False, "weights": True, "nuslerp_flatten": False},
     {"method": "nuslerp", "seqs": [1, 2], "nuslerp_flatten": False}),
    ("nuslerp per row on deltas", "nuslerp",
     {"models": [1, 2], "base": True, "weights": True, "nuslerp_flatten": False},
     {"method": "nuslerp", "use_base": True, "seqs": [1, 2], "nuslerp_flatten": False}),
    ("nuslerp per row, row_wise (per column)", "nuslerp",
     {"models": [1, 2], "base": False, "weights": True, "nuslerp_flatten": False, "nuslerp_row_wise": True},
     {"method": "nuslerp", "seqs": [1, 2], "nuslerp_flatten": False, "nuslerp_row_wise": True}),
    ("nuslerp per row, row_wise (per column) on deltas", "nuslerp",
     {"models": [1, 2], "base": True, "weights": True, "nuslerp_flatten": False, "nuslerp_row_wise": True},
     {"method": "nuslerp", "use_base": True, "seqs": [1, 2], "nuslerp_flatten": False,
      "nuslerp_row_wise": True}),
    ("model_stock filter_wise", "model_stock",
     {"models": [1, 2, 3], "base": True, "weights": False, "filter_wise": True},
     {"method": "model_stock", "filter_wise": True, "weights": None}),
    ("sce select_topk 1", "sce", {"select_topk": 1.0},
     {"method": "sce", "weights": None}),
    ("sce select_topk 0.3", "sce", {"select_topk": 0.3},
     {"method": "sce", "select_topk": 0.3, "weights": None}),
]

# Methods whose masks are random: compared by statistics only.
RANDOM = {"dare_linear", "dare_ties", "della", "della_linear"}
# Per-model parameters in mergekit's configuration.
PER_MODEL = {"density", "gamma", "epsilon"}
GEOMETRIC = {"slerp", "nuslerp", "multislerp", "karcher", "model_stock"}


def mergekit_config(dirs, method, params, weights):
    if method in GEOMETRIC:
        return geometric_config(dirs, method, params, weights)
    if method == "sce":
        return {"merge_method": "sce", "base_model": dirs[0],
                "models": [{"model": d} for d in dirs[1:]],
                "parameters": params, "dtype": "float32"}
    per_model = {k: v for k, v in params.items() if k in PER_MODEL}
    shared = {k: v for k, v in params.items() if k not in PER_MODEL}
    return {"merge_method": method, "base_model": dirs[0],
            "models": [{"model": d, "parameters": {"weight": w, **per_model}}
                       for d, w in zip(dirs[1:], weights)],
            "parameters": shared, "dtype": "float32"}


def cut_values(d, density, gamma):
    """mergekit's magnitude_outliers on one delta: the |delta| at the first and last kept
    positions of its ascending sort (where equal magnitudes straddling a cut make the two
    differ)."""
    n = d.size
    target, top = int(density * n), int(gamma * n)
    bot = max(0, n - target - top)
    if target == 0:
        return []
    a = np.sort(np.abs(d.astype(np.float32)).ravel())
    return [a[bot], a[bot + target - 1]]


def sce_cut_variance(b, xs, topk):
    """The per-element variance of the deltas across the inputs (float64 of the f32 deltas) and
    the variance at SCE's cut (None when everything, or nothing, is kept)."""
    ds = np.stack([(x - b).astype(np.float64) for x in xs])
    var = ds.var(axis=0)
    if topk >= 1:
        return var, None
    nz = var[var != 0]
    k = int(nz.size * topk)
    if k == 0:
        return var, None
    return var, float(np.partition(nz, nz.size - k)[nz.size - k])


def geometric_config(dirs, method, params, weights):
    picked = params["models"]
    models = [{"model": dirs[i], **({"parameters": {"weight": weights[i - 1]}} if params["weights"] else {})}
              for i in picked]
    if params.get("as_input"):
        models = [{"model": dirs[0]}] + models
    shared = {k: v for k, v in params.items() if k not in ("models", "base", "as_input", "weights")}
    # mergekit takes filter_wise as a parameter of the merge method.
    cfg = {"merge_method": method, "models": models, "dtype": "float32"}
    if shared:
        cfg["parameters"] = shared
    if params["base"]:
        cfg["base_model"] = dirs[0]
    return cfg


def model_stock_rows(w, b, xs, shape):
    """mergekit's filter-wise model_stock in float64: a t per row of the last dimension (a 1-D
    tensor is one row)."""
    n = shape[-1] if len(shape) > 1 else b.size
    rb = b.reshape(-1, n)
    rx = [x.reshape(-1, n) for x in xs]
    ds = [x - rb for x in rx]
    norms = [np.linalg.norm(d, axis=1) for d in ds]
    cos = [np.clip((ds[i] * ds[j]).sum(1) / np.maximum(norms[i] * norms[j], 1e-6), -1, 1)
           for i in range(len(ds)) for j in range(i + 1, len(ds))]
    c, k = np.mean(cos, axis=0), len(xs)
    den = 1 + (k - 1) * c
    t = np.where(np.abs(den) < 1e-6, 0.0, k * c / np.where(np.abs(den) < 1e-6, 1.0, den))[:, None]
    return (t * sum(wi * x for wi, x in zip(w, rx)) + (1 - t) * rb).ravel()


def nuslerp_rows(t, y0, y1, shape, row_wise=False):
    """mergekit's nuslerp with flatten false in float64: a slerp per row of the last dimension,
    or (row_wise) per column along dim 0: mergekit transposes dims 0 and -1, so each vector is
    the elements that share every index but the first (a 1-D tensor is one vector)."""
    if row_wise and len(shape) > 1:
        cols = lambda y: y.reshape(shape[0], -1).T  # noqa: E731
        out = nuslerp_rows(t, cols(y0).ravel(), cols(y1).ravel(), (y0.size // shape[0], shape[0]))
        return out.reshape(-1, shape[0]).T.ravel()
    n = shape[-1] if len(shape) > 1 else y0.size
    a, b = y0.reshape(-1, n), y1.reshape(-1, n)
    ua = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-7)
    ub = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-7)
    c = np.clip((ua * ub).sum(1, keepdims=True), -1, 1)
    lin = 1 - c * c <= 1e-16
    th = np.arccos(np.where(lin, 0.0, c))
    s = np.where(lin, 1.0, np.sin(th))
    out = np.where(lin, (1 - t) * a + t * b, (np.sin((1 - t) * th) * a + np.sin(t * th) * b) / s)
    return out.ravel()


def geometric_reference(method, params, cm_req, weights, b, xs, shape=None):
    """The float64 result of a geometric merge on one tensor, from mergekit's definition (b the
    base, xs the picked checkpoints, weights theirs, normalised to sum 1)."""
    w = np.asarray(weights, np.float64)
    w = w / w.sum()
    xs = [x.astype(np.float64) for x in xs]
    b = b.astype(np.float64)
    on_base = cm_req.get("use_base", False)
    if method == "slerp":
        t = params["t"]
        n0, n1 = np.linalg.norm(b), np.linalg.norm(xs[0])
        d = np.clip(np.dot(b / (n0 if n0 > 1e-8 else 1), xs[0] / (n1 if n1 > 1e-8 else 1)), -1, 1)
        if abs(d) > 0.9995:
            return (1 - t) * b + t * xs[0]
        th = np.arccos(d)
        return (np.sin((1 - t) * th) * b + np.sin(t * th) * xs[0]) / np.sin(th)
    if method == "model_stock" and params.get("filter_wise"):
        return model_stock_rows(w, b, xs, shape)
    if method == "model_stock":
        ds = [x - b for x in xs]
        cos = [np.clip(np.dot(ds[i], ds[j]) / max(np.linalg.norm(ds[i]) * np.linalg.norm(ds[j]), 1e-6), -1, 1)
               for i in range(len(ds)) for j in range(i + 1, len(ds))]
        c, k = np.mean(cos), len(xs)
        t = 0.0 if abs(1 + (k - 1) * c) < 1e-6 else k * c / (1 + (k - 1) * c)
        return t * sum(wi * x for wi, x in zip(w, xs)) + (1 - t) * b
    ys = [x - b for x in xs] if on_base else xs
    add = b if on_base else 0.0
    if method == "nuslerp" and params.get("nuslerp_flatten") is False:
        row_wise = params.get("nuslerp_row_wise", False)
        return add + nuslerp_rows(w[1] / w.sum(), ys[0], ys[1], shape, row_wise)
    if method == "nuslerp":
        t = w[1] / w.sum()
        u = [y / max(np.linalg.norm(y), 1e-7) for y in ys]
        c = np.clip(np.dot(u[0], u[1]), -1, 1)
        if 1 - c * c <= 1e-16:
            return add + (1 - t) * ys[0] + t * ys[1]
        th = np.arccos(c)
        return add + (np.sin((1 - t) * th) * ys[0] + np.sin(t * th) * ys[1]) / np.sin(th)
    if method == "multislerp":
        norms = [np.linalg.norm(y) for y in ys]
        u = [y / (n + 1e-8) for y, n in zip(ys, norms)]
        m = sum(wi * ui for wi, ui in zip(w, u))
        m = m / np.linalg.norm(m)
        tan = sum(wi * (ui - np.dot(ui, m) * m) for wi, ui in zip(w, u))
        tn = np.linalg.norm(tan) + 1e-8
        return add + float(np.dot(norms, w)) * (m * np.cos(tn) + tan * np.sin(tn) / tn)
    if method == "karcher":
        k = len(xs)
        norms = [np.linalg.norm(x) for x in xs]
        u = [x / n for x, n in zip(xs, norms)]
        mean = sum(u) / k
        mean = mean / np.linalg.norm(mean)
        for _ in range(10):
            tan = np.zeros_like(mean)
            for ui in u:
                d = np.clip(np.dot(mean, ui), -1, 1)
                th = np.arccos(d)
                if th >= 1e-5:
                    tan += th / np.sin(th) / k * (ui - d * mean)
            tn = np.linalg.norm(tan)
            if tn < 1e-5:
                break
            mean = np.cos(tn) * mean + np.sin(tn) * tan / tn
            mean = mean / np.linalg.norm(mean)
        return sum(norms) / k * mean
    raise ValueError(method)


def compare(tensors, base_f, ckpt_fs, weights, mk_idx, cm_idx, elected, crumbs=None, reference=None,
            sce=None):
    """Elementwise: counts, the largest |mk - cm|, and the differing elements explained (with
    `elected`) by an elected sum within rounding of 0, (with `crumbs`, (density, gamma)) by an
    input's |delta| at one of its breadcrumbs cuts, or (with `reference`, a function of the base
    and checkpoints' arrays of a tensor giving its float64 result) where codemerge is within the
    tolerance of that float64 result and nearer to it than mergekit (mergekit reduces norms and
    dot products in f32), or (with `sce`, its select_topk) by a variance at SCE's cut or a plain
    sum of the deltas within rounding of 0."""
    w = np.asarray(weights, np.float64)
    base_idx, ck_idx = vm.st_index(base_f), [vm.st_index(p) for p in ckpt_fs]
    c = dict(total=0, differ=0, near0=0, f32=0, cm_vs_f64=0.0, mk_vs_f64=0.0, max_abs=0.0, max_rel=0.0)
    for name, shape in tensors:
        b = vm.st_array(base_idx[name])
        xs = [vm.st_array(ix[name]) for ix in ck_idx]
        mk, cm = vm.st_array(mk_idx[name]), vm.st_array(cm_idx[name])
        max_in = max(float(np.abs(a).max()) for a in [b] + xs)
        cuts = [cut_values(x - b, *crumbs) for x in xs] if crumbs else None
        exact = reference(b, xs, shape) if reference is not None else None
        var, cut = sce_cut_variance(b, xs, sce) if sce is not None else (None, None)
        for s in range(0, b.size, vm.BLOCK):
            e = min(b.size, s + vm.BLOCK)
            a32, c32 = mk[s:e].astype(np.float64), cm[s:e].astype(np.float64)
            diff = np.abs(a32 - c32)
            tol = 1e-6 * (max_in + np.abs(c32))
            out = diff > tol
            if elected:
                wd = np.stack([wi * (x[s:e] - b[s:e]).astype(np.float64) for wi, x in zip(w, xs)])
                near0 = np.abs(wd.sum(0)) <= 1e-6 * np.abs(wd).sum(0)
                c["near0"] += int((out & near0).sum())
                out &= ~near0
            if sce is not None:
                at = np.zeros(e - s, bool) if cut is None else np.abs(var[s:e] - cut) <= 4e-6 * cut
                ds = np.stack([(x[s:e] - b[s:e]).astype(np.float64) for x in xs])
                if cut is not None:
                    ds = ds * (var[s:e] >= cut * (1 - 4e-6))
                at |= np.abs(ds.sum(0)) <= 1e-6 * np.abs(ds).sum(0)
                c["at_cut"] = c.get("at_cut", 0) + int((out & at).sum())
                out &= ~at
            if cuts:
                at = np.zeros(e - s, bool)
                for x, cv in zip(xs, cuts):
                    mag = np.abs(x[s:e] - b[s:e])
                    for v in cv:
                        at |= mag == v
                c["at_cut"] = c.get("at_cut", 0) + int((out & at).sum())
                out &= ~at
            if exact is not None:
                ex = exact[s:e]
                cm_err = np.abs(c32 - ex)
                c["cm_vs_f64"] = max(c["cm_vs_f64"], float((cm_err / (max_in + np.abs(ex))).max()))
                mk_err = np.abs(a32 - ex)
                c["mk_vs_f64"] = max(c["mk_vs_f64"], float((mk_err / (max_in + np.abs(ex))).max()))
                f32 = out & (cm_err <= 1e-6 * (max_in + np.abs(ex))) & (mk_err > cm_err)
                c["f32"] += int(f32.sum())
                out &= ~f32
            c["total"] += e - s
            c["differ"] += int(out.sum())
            c["max_abs"] = max(c["max_abs"], float(diff.max()))
            c["max_rel"] = max(c["max_rel"], float((diff / (max_in + np.abs(c32))).max()))
    return c


def dare_statistics(tensors, base_f, ckpt_fs, weights, out_idx):
    """(share of elements with a non-zero merged delta, L1 of the merged delta over the L1 of
    the undropped linear combination)."""
    w = np.asarray(weights, np.float64)
    base_idx, ck_idx = vm.st_index(base_f), [vm.st_index(p) for p in ckpt_fs]
    changed = total = 0
    l1_out = l1_full = 0.0
    for name, _ in tensors:
        b = vm.st_array(base_idx[name])
        xs = [vm.st_array(ix[name]) for ix in ck_idx]
        o = vm.st_array(out_idx[name])
        for s in range(0, b.size, vm.BLOCK):
            e = min(b.size, s + vm.BLOCK)
            d_out = o[s:e].astype(np.float64) - b[s:e]
            full = sum(wi * (x[s:e] - b[s:e]).astype(np.float64) for wi, x in zip(w, xs))
            changed += int((o[s:e] != b[s:e]).sum())
            total += e - s
            l1_out += float(np.abs(d_out).sum())
            l1_full += float(np.abs(full).sum())
    return changed / total, l1_out / l1_full


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mb", type=float, default=50.0, help="size of each checkpoint in MB (10^6 bytes)")
    ap.add_argument("--weights", default="1,0.6,0.4", help="the three checkpoints' weights, in order")
    ap.add_argument("--bin", default=os.path.join(vm.ROOT, "target", "release", "codemerge"))
    ap.add_argument("--venv", default=os.path.expanduser("~/.cache/codemerge/venv-mergekit"))
    ap.add_argument("--work", default=None, help="scratch directory (default: a temp dir under /tmp)")
    ap.add_argument("--keep", action="store_true", help="keep the scratch directory")
    ap.add_argument("--seed", type=int, default=4)
    ap.add_argument("--only", default=None, help="run only the cases whose tag contains one of these words")
    args = ap.parse_args()
    only = args.only.split(",") if args.only else None
    weights = [float(x) for x in args.weights.split(",")]
    if len(weights) != 3:
        raise SystemExit("--weights takes three numbers")

    exe, mk_version, torch_version = vm.ensure_venv(args.venv)
    work = args.work or tempfile.mkdtemp(prefix="codemerge-mergekit-methods-")
    os.makedirs(work, exist_ok=True)
    srv, ok, rows = None, True, []
    try:
        hidden, inter, layers, vocab = vm.llama_dims(args.mb)
        tensors = vm.llama_tensors(hidden, inter, layers, vocab)
        params = sum(math.prod(s) for _, s in tensors)
        dirs = [os.path.join(work, n) for n in ("base", "ckpt1", "ckpt2", "ckpt3")]
        vm.write_models(dirs, tensors, vm.llama_config(hidden, inter, layers, vocab), args.seed)
        files = [os.path.join(d, "model.safetensors") for d in dirs]
        size = os.path.getsize(files[0])

        srv, url = vm.start_server(args.bin, os.path.join(work, "data"))
        vm.curl("-X", "PUT", f"{url}/v1/codebooks/mk", "-H", "content-type: application/json",
                "-d", json.dumps({"fingerprint_dim": 4}))
        vm.curl("-X", "PUT", f"{url}/v1/codebooks/mk/base", "--data-binary", f"@{files[0]}", "-o", "/dev/null")
        for i, f in enumerate(files[1:]):
            vm.curl("-X", "POST", f"{url}/v1/codebooks/mk/entries",
                    "-F", f"fingerprint={json.dumps([float(i + 1), 1.0, 0.5, 0.25])}", "-F", f"checkpoint=@{f}")

        only = set(args.only.split(",")) if args.only else None
        for n, (tag, method, mk_params, cm_req) in enumerate(CASES):
            if only and not any(word in tag for word in only):
                continue
            cfg_path = os.path.join(work, f"mergekit-{n}.yml")
            with open(cfg_path, "w") as f:
                json.dump(mergekit_config(dirs, method, mk_params, weights), f, indent=1)
            mk_out = os.path.join(work, f"mergekit-{n}")
            print(f"# {tag}: mergekit ...", flush=True)
            os.sync()
            t_mk, rss_mk, cpu_mk = vm.run_mergekit(exe, args.venv, cfg_path, mk_out, os.path.join(work, f"mergekit-{n}.log"), work)
            mk_idx = {}
            for fn in sorted(os.listdir(mk_out)):
                if fn.endswith(".safetensors"):
                    mk_idx.update(vm.st_index(os.path.join(mk_out, fn)))
            body = {"strategy": "explicit", "seqs": [1, 2, 3], "weights": weights, **cm_req}
            if "seqs" in cm_req and body.get("weights") is not None:
                body["weights"] = [weights[s - 1] for s in cm_req["seqs"]]
            body = {k: v for k, v in body.items() if v is not None}
            cm_out = os.path.join(work, f"codemerge-{n}.safetensors")
            print(f"# {tag}: codemerge ...", flush=True)
            os.sync()
            t_cm, rss_cm, cpu_cm = vm.peak_rss_during(srv.pid, lambda: vm.curl(
                "-X", "POST", f"{url}/v1/codebooks/mk/merge", "-H", "content-type: application/json",
                "-d", json.dumps(body), "-o", cm_out))
            cm_idx = vm.st_index(cm_out)
            if method in RANDOM and cm_req.get("density", 1.0) < 1.0:
                mk_stats = dare_statistics(tensors, files[0], files[1:], weights, mk_idx)
                cm_stats = dare_statistics(tensors, files[0], files[1:], weights, cm_idx)
                passed = abs(mk_stats[0] - cm_stats[0]) <= 0.01 and abs(mk_stats[1] / cm_stats[1] - 1) <= 0.02
                result = (f"changed share mergekit {mk_stats[0]:.4f} codemerge {cm_stats[0]:.4f}; "
                          f"L1 of merged delta / undropped mergekit {mk_stats[1]:.4f} codemerge {cm_stats[1]:.4f}")
            else:
                elected = method in ("dare_ties", "breadcrumbs_ties")
                crumbs = (mk_params["density"], mk_params["gamma"]) if "gamma" in mk_params else None
                reference = None
                if method in GEOMETRIC:
                    picked = mk_params["models"]
                    pw = [weights[i - 1] for i in picked] if mk_params["weights"] else [1.0] * len(picked)
                    reference = (lambda b, xs, shape, m=method, p=mk_params, r=cm_req, pw=pw, picked=picked:
                                 geometric_reference(m, p, r, pw, b, [xs[i - 1] for i in picked], shape))
                sce = mk_params["select_topk"] if method == "sce" else None
                c = compare(tensors, files[0], files[1:], weights, mk_idx, cm_idx, elected, crumbs, reference,
                            sce)
                passed = c["differ"] == 0
                at_cut = c.get("at_cut", 0)
                result = (f"max |mk-cm| {c['max_abs']:.3g} (relative to max|input| + |cm|: {c['max_rel']:.3g}); "
                          f"{c['total'] - c['differ'] - c['near0'] - at_cut - c['f32']}/{c['total']} within, {c['near0']} at an "
                          f"elected sum within rounding of 0, {at_cut} at a cut tie, {c['f32']} where codemerge is within "
                          f"the tolerance of the float64 result and nearer to it than mergekit, {c['differ']} unexplained")
                if reference is not None:
                    result += (f"; largest |x - float64| / (max|input| + |float64|): codemerge {c['cm_vs_f64']:.3g}, "
                               f"mergekit {c['mk_vs_f64']:.3g}")
            ok &= passed
            rows.append((tag, t_mk, t_cm, cpu_mk, cpu_cm, rss_mk, rss_cm, result, passed))
            shutil.rmtree(mk_out, ignore_errors=True)
            os.remove(cm_out)
        print()
        print(f"# codemerge vs mergekit {mk_version} (torch {torch_version}): base + 3 checkpoints of "
              f"{size / 1e6:.0f} MB F32 ({params / 1e6:.1f}M params), weights {args.weights}, {os.cpu_count()} cores")
        for tag, t_mk, t_cm, cpu_mk, cpu_cm, rss_mk, rss_cm, result, passed in rows:
            print(f"{tag}: mergekit {t_mk:.2f} s ({cpu_mk:.1f} s CPU) {rss_mk / 2**20:.0f} MiB, codemerge "
                  f"{t_cm:.2f} s ({cpu_cm:.2f} s CPU) {rss_cm / 2**20:.0f} MiB ({t_mk / t_cm:.1f}x, CPU "
                  f"{cpu_mk / max(cpu_cm, 1e-9):.1f}x): {result}: {'PASS' if passed else 'FAIL'}")
    finally:
        if srv is not None:
            srv.terminate()
            srv.wait()
        if args.keep:
            print(f"# kept {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)
    return 0 if ok else 1


if __name__ == "__main__":
    t0 = time.perf_counter()
    code = main()
    print(f"# {time.perf_counter() - t0:.0f} s in all")
    sys.exit(code)
