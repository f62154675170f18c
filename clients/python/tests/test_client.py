#!/usr/bin/env python3
"""Tests of the Python client (clients/python) against the real codemerge binary.

Usage (from the repository root, after `cargo build` and `pip install -e clients/python`;
`scripts/test.sh` runs it in its venv):

    python3 clients/python/tests/test_client.py [PATH_TO_CODEMERGE_BINARY]

The binary defaults to $CODEMERGE_BIN, else target/debug/codemerge under the repository root.
Every client call is exercised with numpy arrays; the torch side (state_dicts, modules, ties,
bfloat16) is tests/test_torch.py's, run in a venv with torch. Here, without torch, a download
holding BF16 is checked to raise ValueError before its tensors are read. Values are checked against
references computed here in float64 from the rules (tests/e2e/e2e_test.py writes them out). The
last line is `N passed, M failed`; the exit status is non-zero if any check failed. Runs in a
few seconds.
"""

from __future__ import annotations

import http.server
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
import traceback
import uuid

import numpy as np
import requests
import safetensors.numpy as stnp

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
sys.path.insert(0, os.path.join(REPO_ROOT, "clients", "python"))  # works without pip install too

from codemerge_client import Client, CodemergeError, load_numpy, safetensors_metadata  # noqa: E402

PASSED = 0
FAILED = 0


def check(name: str, ok: bool, detail: str = "") -> bool:
    global PASSED, FAILED
    if ok:
        PASSED += 1
    else:
        FAILED += 1
        print(f"  FAIL {name}" + (f": {detail}" if detail else ""), flush=True)
    return bool(ok)


def raises(name: str, fn, status: int, code: str) -> None:
    try:
        fn()
    except CodemergeError as e:
        check(name, e.status == status and e.code == code and bool(e.message), f"got {e.status} {e.code}: {e.message}")
        return
    except Exception as e:  # noqa: BLE001
        check(name, False, f"raised {type(e).__name__}: {e}")
        return
    check(name, False, "no exception")


def close(a, b, tol=1e-6) -> bool:
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    return a.shape == b.shape and bool(np.all(np.abs(a - b) <= tol * (1 + np.abs(b))))


class Server:
    def __init__(self, binary: str):
        self.dir = tempfile.mkdtemp(prefix="codemerge-client-test-")
        self.proc = subprocess.Popen(
            [binary, "serve", "--listen", "127.0.0.1:0", "--data-dir", os.path.join(self.dir, "data")],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        self.addr = None
        ready = threading.Event()

        def read():
            ansi = re.compile(r"\x1b\[[0-9;]*m")
            for raw in self.proc.stderr:
                line = ansi.sub("", raw.decode("utf-8", "replace"))
                m = re.search(r"listen=(\S+)", line)
                if m and self.addr is None:
                    self.addr = m.group(1)
                    ready.set()
            ready.set()

        threading.Thread(target=read, daemon=True).start()
        if not ready.wait(20) or self.addr is None:
            self.stop()
            raise RuntimeError("codemerge did not report listen=ADDR within 20 s")
        self.url = f"http://{self.addr}"

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        shutil.rmtree(self.dir, ignore_errors=True)


class FlakyAdapter(requests.adapters.HTTPAdapter):
    """Fails the first `fail` entry uploads after the server handled them: `mode` "lost" sends
    the request for real and then raises ConnectionError (the answer was lost on the way back);
    "503" answers a made-up 503 without sending anything."""

    def __init__(self, mode: str, fail: int = 1):
        super().__init__()
        self.mode = mode
        self.fail = fail
        self.calls = 0

    def send(self, request, **kw):
        if request.method == "POST" and request.url.endswith("/entries"):
            self.calls += 1
            if self.calls <= self.fail:
                if self.mode == "lost":
                    resp = super().send(request, **kw)
                    resp.close()
                    raise requests.ConnectionError("simulated: the answer was lost")
                r = requests.Response()
                r.status_code = 503
                r._content = b'{"error": {"code": "internal", "message": "simulated"}}'
                r.headers["Content-Type"] = "application/json"
                r.request = request
                r.url = request.url
                return r
        return super().send(request, **kw)


class CountingAdapter(requests.adapters.HTTPAdapter):
    """Counts every request sent through it; `before(request)`, if given, runs before each."""

    def __init__(self, before=None):
        super().__init__()
        self.before = before
        self.calls = 0

    def send(self, request, **kw):
        self.calls += 1
        if self.before is not None:
            self.before(request)
        return super().send(request, **kw)


def counted_client(url: str, before=None):
    """A client that retries (3 times) through a CountingAdapter; returns both."""
    adapter = CountingAdapter(before)
    s = requests.Session()
    s.mount("http://", adapter)
    return Client(url, session=s, retries=3, backoff=0.01), adapter


def raises_local(name: str, fn, adapter: CountingAdapter, exc: type, text: str, calls: int = 0) -> None:
    """`fn()` raises `exc` (an OSError) whose message holds `text`, after `calls` requests."""
    try:
        fn()
    except exc as e:
        check(name, text in str(e) and adapter.calls == calls, f"{type(e).__name__}: {e}; requests sent: {adapter.calls}")
        return
    except Exception as e:  # noqa: BLE001
        check(name, False, f"raised {type(e).__name__}: {e}")
        return
    check(name, False, "no exception")


# ------------------------------------------------------------------------------------------------
# References in float64 (the rules: the comment above tests/e2e/e2e_test.py's references)


def ref_leverage(Z, lam):
    Z = np.asarray(Z, np.float64)
    A = Z.T @ Z / Z.shape[0] + lam * np.eye(Z.shape[1])
    return np.einsum("ij,ij->i", Z @ np.linalg.inv(A), Z)


def run(url: str) -> None:
    c = Client(url, timeout=30)
    rng = np.random.default_rng(0)

    print("== health, codebooks")
    check("health", c.health())
    cb = c.create_codebook("t-main", fingerprint_dim=3, lambda_=0.5)
    check("create_codebook returns the config", cb["name"] == "t-main" and cb["config"]["lambda"] == 0.5)
    check("create again with the same config is fine", c.create_codebook("t-main", fingerprint_dim=3, lambda_=0.5)["name"] == "t-main")
    raises("create with another config: 409 config_conflict", lambda: c.create_codebook("t-main", fingerprint_dim=4), 409, "config_conflict")
    raises("bad name: 400 invalid_name", lambda: c.create_codebook("-bad"), 400, "invalid_name")
    raises("unknown config field: 422 invalid_config", lambda: c.create_codebook("t-x", bogus=1), 422, "invalid_config")
    check("list_codebooks", "t-main" in [b["name"] for b in c.list_codebooks()])
    raises("unknown codebook: 404 codebook_not_found", lambda: c.codebook("nope"), 404, "codebook_not_found")
    raises("merge on an empty codebook: 409 codebook_empty", lambda: c.merged("t-main"), 409, "codebook_empty")

    print("== push, leverage, select (worked example)")
    fps = [[1, 0, 2], [0, 1, 1], [2, 1, 0], [1, 1, 1], [3, 0, 1]]
    ckpts = [
        {"a.weight": rng.standard_normal((4, 3)).astype(np.float32), "b.bias": rng.standard_normal(5)}
        for _ in fps
    ]
    seqs = []
    for i, (fp, ck) in enumerate(zip(fps, ckpts)):
        e = c.push("t-main", ck, fingerprint=np.array(fp, np.float32), metadata={"step": i})
        seqs.append(e["seq"])
        check(f"push {i} answers seq and metadata", e["seq"] == i + 1 and e["metadata"] == {"step": i} and e["evicted"] == [])
    check("stats count the entries", c.codebook("t-main")["stats"]["entries"] == 5)
    lev = c.leverage("t-main", k=3)
    want = ref_leverage(fps, 0.5)
    check("leverage scores = float64 reference", close([s["score"] for s in lev["scores"]], want))
    check("leverage top 3 = seq 5, 1, 3", [s["seq"] for s in lev["top_k"]] == [5, 1, 3])
    check("leverage worked-example weights", close([s["weight"] for s in lev["top_k"]], [0.396799, 0.319260, 0.283940], 1e-5))
    check("leverage override lambda", close([s["score"] for s in c.leverage("t-main", lambda_=0.1)["scores"]], ref_leverage(fps, 0.1)))
    sel = c.select("t-main", k=3)
    check("select leverage", [s["seq"] for s in sel] == [5, 1, 3])
    check("select uniform weights", close([s["weight"] for s in c.select("t-main", k=2, weights="uniform")], [0.5, 0.5]))
    check("select recent: newest first", [s["seq"] for s in c.select("t-main", strategy="recent", k=3)] == [5, 4, 3])
    r1 = c.select("t-main", strategy="random", k=3, seed=7)
    check("select random: same seed, same answer", r1 == c.select("t-main", strategy="random", k=3, seed=7) and len({s["seq"] for s in r1}) == 3)
    km = c.select("t-main", strategy="kmeans++", k=2, seed=1)
    check("select kmeans++", len(km) == 2 and close([s["weight"] for s in km], [0.5, 0.5]))
    ex = c.select("t-main", strategy="explicit", seqs=[2, 4], weights=[1, 3])
    check("select explicit normalises weights", [s["seq"] for s in ex] == [2, 4] and close([s["weight"] for s in ex], [0.25, 0.75]))
    raises("k = 0: 422 invalid_parameter", lambda: c.select("t-main", k=0), 422, "invalid_parameter")
    raises("unknown strategy: 422 unsupported_strategy", lambda: c.select("t-main", strategy="nope"), 422, "unsupported_strategy")
    raises("explicit with an unknown seq: 404 entry_not_found", lambda: c.select("t-main", strategy="explicit", seqs=[99]), 404, "entry_not_found")

    print("== merges")
    w = np.array([0.5, 0.3, 0.2])
    m = c.merged("t-main", strategy="explicit", seqs=[1, 3, 5], weights=[5, 3, 2], method="linear")
    for t in ("a.weight", "b.bias"):
        ref = sum(wi * ckpts[s - 1][t].astype(np.float64) for wi, s in zip(w, [1, 3, 5]))
        check(f"linear merge of {t} = numpy weighted sum (1e-6)", close(m[t], ref) and m[t].dtype == ckpts[0][t].dtype)
    mb = c.merged_bytes("t-main", strategy="explicit", seqs=[1, 3, 5], weights=[5, 3, 2], method="linear")
    check("merged_bytes echoes the selection", mb.selected == [1, 3, 5] and close(mb.weights, w) and mb.method == "linear")
    meta = safetensors_metadata(mb.data)
    check("merged metadata records the selection", meta.get("codemerge.selected") == "[1,3,5]" and meta.get("codemerge.method") == "linear", str(meta))
    only = c.merged("t-main", k=3, tensors=["a.*"])
    check("tensors glob restricts the output", list(only) == ["a.weight"])
    lev_m = c.merged("t-main", k=3)  # paper default: leverage weights, sign_consistent
    sw = np.array([s["weight"] for s in lev["top_k"]])
    X = np.stack([ckpts[s - 1]["a.weight"].astype(np.float64) for s in (5, 1, 3)])
    sg = np.sign(X)
    pos, neg, zer = (sg > 0).sum(0), (sg < 0).sum(0), (sg == 0).sum(0)
    best = np.maximum(np.maximum(pos, neg), zer)
    maj = np.where(pos == best, 1.0, np.where(neg == best, -1.0, 0.0))  # no ties: K=3, no zeros
    ref = np.einsum("k,k...->...", sw, X * (sg == maj))
    check("default merge = sign_consistent with leverage weights", close(lev_m["a.weight"], ref))

    path = os.path.join(tempfile.mkdtemp(prefix="cm-client-"), "merged.safetensors")
    sel_file = c.merged_to_file("t-main", path, strategy="explicit", seqs=[1, 3, 5], weights=[5, 3, 2], method="linear")
    with open(path, "rb") as f:
        on_disk = f.read()
    check("merged_to_file writes the same bytes", on_disk == bytes(mb.data) and sel_file.selected == [1, 3, 5])
    check("merged_to_file leaves no temporary file", os.listdir(os.path.dirname(path)) == ["merged.safetensors"])
    raises("ties without a base: 422 base_required", lambda: c.merged("t-main", method="ties"), 422, "base_required")
    raises("unknown method: 422 unsupported_method", lambda: c.merged("t-main", method="nope"), 422, "unsupported_method")
    raises("density 0: 422 invalid_parameter", lambda: c.merged("t-main", method="linear", density=0.0), 422, "invalid_parameter")

    print("== base, ties, sign_consistent (worked example)")
    c.create_codebook("t-ties", fingerprint_dim=2)
    base = {"head.weight": np.array([0.5, -0.5, 1, 0, 2, -1], np.float32)}
    check("put_base first time", c.put_base("t-ties", base)["logical_bytes"] > 0)
    check("put_base again replaces", c.put_base("t-ties", base)["logical_bytes"] > 0)
    check("base round trip", np.array_equal(c.base("t-ties")["head.weight"], base["head.weight"]))
    thetas = [[1, -1, 1, 0.5, 2, -1.5], [0, -0.25, 1.5, -0.5, 2, -0.5], [0.75, 0.5, 0.5, 0.25, 2, -2]]
    for i, th in enumerate(thetas):
        c.push("t-ties", {"head.weight": np.array(th, np.float32)}, fingerprint=[float(i), 1.0])
    ex3 = dict(strategy="explicit", seqs=[1, 2, 3], weights=[0.5, 0.3, 0.2])
    check("sign_consistent worked example", close(c.merged("t-ties", **ex3, method="sign_consistent")["head.weight"], [0.65, -0.575, 1.05, 0.3, 2, -1.3]))
    check("ties density 1 worked example", close(c.merged("t-ties", **ex3, method="ties")["head.weight"], [0.928571, 0.05, 1.5, 0.428571, 2, -1.642857], 1e-5))
    check(
        "ties density 0.5, scale 0.85, no renormalize",
        close(c.merged("t-ties", **ex3, method="ties", density=0.5, scale=0.85, renormalize=False)["head.weight"], [0.7125, -0.7125, 1.1275, 0.2125, 2, -1.17], 1e-5),
    )
    ta = c.merged_bytes("t-ties", strategy="explicit", seqs=[1, 2, 3], weights=[1, 1, 1], method="task_arithmetic", scale=0.5)
    ta_ref = base["head.weight"] + 0.5 * sum(np.array(th, np.float64) - base["head.weight"] for th in thetas)
    check("task_arithmetic takes the weights as sent", close(load_numpy(ta.data)["head.weight"], ta_ref, 1e-5) and close(ta.weights, [1, 1, 1]))
    dare = dict(strategy="explicit", seqs=[1, 2, 3], method="dare_ties", density=0.5, seed=3, normalize=True, rescale=False)
    d1 = c.merged_bytes("t-ties", **dare)
    meta = safetensors_metadata(d1.data)
    check("dare_ties passes seed, normalize and rescale", (meta.get("codemerge.seed"), meta.get("codemerge.normalize"), meta.get("codemerge.rescale")) == ("3", "true", "false"), str(meta))
    check("dare_ties again: the same bytes", bytes(c.merged_bytes("t-ties", **dare).data) == bytes(d1.data))
    # slerp from the base to entry 2 (numpy float64 reference from mergekit's definition).
    sl = c.merged_bytes("t-ties", strategy="explicit", seqs=[2], method="slerp", t=0.3)
    v0, v1 = np.asarray(base["head.weight"], np.float64), np.asarray(thetas[1], np.float32).astype(np.float64)
    dot = np.clip(np.dot(v0 / np.linalg.norm(v0), v1 / np.linalg.norm(v1)), -1, 1)
    th = np.arccos(dot)
    sl_ref = (np.sin(0.7 * th) * v0 + np.sin(0.3 * th) * v1) / np.sin(th)
    check("slerp passes t", close(load_numpy(sl.data)["head.weight"], sl_ref, 1e-5) and safetensors_metadata(sl.data).get("codemerge.t") == "0.3")
    ks = c.merged_bytes("t-ties", strategy="explicit", seqs=[1, 2, 3], method="karcher", max_iter=3, tol=1e-7)
    check("karcher passes max_iter and tol", (safetensors_metadata(ks.data).get("codemerge.max_iter"), safetensors_metadata(ks.data).get("codemerge.tol")) == ("3", "1e-7"))
    raises("slerp of three entries: 422 invalid_parameter", lambda: c.merged("t-ties", strategy="explicit", seqs=[1, 2, 3], method="slerp", t=0.5), 422, "invalid_parameter")
    raises("renormalize with task_arithmetic: 422 invalid_parameter", lambda: c.merged("t-ties", method="task_arithmetic", renormalize=True), 422, "invalid_parameter")
    raises("schema mismatch: 422 schema_mismatch", lambda: c.push("t-ties", {"head.weight": np.zeros(5, np.float32)}, fingerprint=[0, 0]), 422, "schema_mismatch")
    raises("wrong fingerprint length: 422 invalid_fingerprint", lambda: c.push("t-ties", base, fingerprint=[1, 2, 3]), 422, "invalid_fingerprint")
    raises("NaN fingerprint: 422 non_finite_value", lambda: c.push("t-ties", base, fingerprint=[np.nan, 1]), 422, "non_finite_value")
    raises("features without feature_dim: 422 invalid_upload", lambda: c.push("t-ties", base, features=[1, 2]), 422, "invalid_upload")

    print("== checkpoints, deltas, files, paging, deletes")
    ck = {"backbone": rng.standard_normal((64, 32)).astype(np.float32), "head": rng.standard_normal(10).astype(np.float32)}
    c.create_codebook("t-delta", fingerprint_dim=4, feature_dim=50)
    full = c.push("t-delta", ck, features=rng.standard_normal(50))
    check("push with features: stored fingerprint has fingerprint_dim values", c.fingerprint("t-delta", full["seq"]).shape == (4,))
    check("checkpoint is byte for byte what was uploaded", bytes(c.checkpoint_bytes("t-delta", full["seq"])) == stnp.save(ck))
    new_head = {"head": np.arange(10, dtype=np.float32)}
    d = c.push_delta("t-delta", new_head, parent=full["seq"], features=rng.standard_normal(50))
    back = c.checkpoint("t-delta", d["seq"])
    check("delta inherits the other tensors", np.array_equal(back["backbone"], ck["backbone"]) and np.array_equal(back["head"], new_head["head"]))
    check("delta stores fewer bytes than the full upload", d["stored_bytes"] < full["stored_bytes"], f"{d['stored_bytes']} vs {full['stored_bytes']}")
    fpath = os.path.join(os.path.dirname(path), "ck.safetensors")
    stnp.save_file(ck, fpath)
    fe = c.push("t-delta", fpath, features=np.ones(50))
    check("push from a safetensors file path", np.array_equal(c.checkpoint("t-delta", fe["seq"])["backbone"], ck["backbone"]))
    out = os.path.join(os.path.dirname(path), "back.safetensors")
    n = c.checkpoint_to_file("t-delta", fe["seq"], out)
    check("checkpoint_to_file", n == os.path.getsize(fpath) and open(out, "rb").read() == open(fpath, "rb").read())
    check("entry()", c.entry("t-delta", 1)["seq"] == 1)
    for i in range(4):
        c.push("t-delta", ck, features=rng.standard_normal(50), metadata={"i": i})
    listed = [e["seq"] for e in c.list_entries("t-delta", limit=2)]
    check("list_entries pages through everything", listed == [1, 2, 3, 4, 5, 6, 7], str(listed))
    check("list_entries after=", [e["seq"] for e in c.list_entries("t-delta", after=5, limit=1)] == [6, 7])
    check("pin() answers the pinned entry", c.pin("t-delta", 3)["pinned"] is True)
    check("the pin shows in entry()", c.entry("t-delta", 3)["pinned"] is True)
    check("pin(pinned=False) unpins", c.pin("t-delta", 3, pinned=False)["pinned"] is False)
    raises("pin of an unknown seq: 404", lambda: c.pin("t-delta", 99), 404, "entry_not_found")
    c.delete_entry("t-delta", 2)
    raises("deleted entry: 404 entry_not_found", lambda: c.entry("t-delta", 2), 404, "entry_not_found")
    check("delete removes it from the listing", 2 not in [e["seq"] for e in c.list_entries("t-delta")])
    raises("delete it again: 404", lambda: c.delete_entry("t-delta", 2), 404, "entry_not_found")

    print("== idempotency and retries")
    before = c.codebook("t-delta")["stats"]["entries"]
    key = str(uuid.uuid4())
    fv = rng.standard_normal(50)
    a = c.push("t-delta", ck, features=fv, key=key)
    b = c.push("t-delta", ck, features=fv, key=key)
    check("same key twice: one entry, same seq", a["seq"] == b["seq"] and c.codebook("t-delta")["stats"]["entries"] == before + 1)
    check("the replay stores nothing new", b["stored_bytes"] == 0 and b["evicted"] == [])
    raises("same key, other content: 409 idempotency_conflict", lambda: c.push("t-delta", ck, features=fv + 1, key=key), 409, "idempotency_conflict")
    for mode in ("lost", "503"):
        flaky = FlakyAdapter(mode, fail=2)
        s = requests.Session()
        s.mount("http://", flaky)
        fc = Client(url, session=s, retries=3, backoff=0.01)
        n0 = c.codebook("t-delta")["stats"]["entries"]
        e = fc.push("t-delta", ck, features=rng.standard_normal(50))
        check(
            f"retried push ({mode} twice) makes exactly one entry",
            c.codebook("t-delta")["stats"]["entries"] == n0 + 1 and flaky.calls == 3 and e["seq"] == max(x["seq"] for x in c.list_entries("t-delta")),
            f"calls={flaky.calls}",
        )
    flaky = FlakyAdapter("503", fail=10)
    s = requests.Session()
    s.mount("http://", flaky)
    raises("retries are bounded: the last 5xx is raised", lambda: Client(url, session=s, retries=2, backoff=0.01).push("t-delta", ck, features=fv), 503, "internal")
    check("bounded retries: 1 + 2 attempts", flaky.calls == 3)
    dead = Client("http://127.0.0.1:9", retries=1, backoff=0.01, timeout=2)
    raises("no server: connection_error", lambda: dead.list_codebooks(), 0, "connection_error")

    print("== archives")
    tar_path = os.path.join(os.path.dirname(path), "t-delta.tar")
    n = c.export_to_file("t-delta", tar_path)
    check("export_to_file writes the whole archive", n == os.path.getsize(tar_path) and n > 0)
    with tarfile.open(tar_path) as t:
        names = t.getnames()
    seqs = [e["seq"] for e in c.list_entries("t-delta")]
    want = ["codebook.json"] + [f"entries/{q}/{f}" for q in seqs for f in ("entry.json", "fingerprint.f32", "checkpoint.safetensors")]
    check("the archive is a tar Python's tarfile reads, in the documented layout", names == want, str(names[:5]))
    got = c.import_archive("t-copy", tar_path)
    check("import_archive creates the codebook", got["name"] == "t-copy" and got["entries"] == len(seqs), str(got))
    check("the copy has the same entries", list(c.list_entries("t-copy")) == list(c.list_entries("t-delta")))
    check("and the same checkpoints", all(bytes(c.checkpoint_bytes("t-copy", q)) == bytes(c.checkpoint_bytes("t-delta", q)) for q in seqs))
    check("and the same scores", c.leverage("t-copy")["scores"] == c.leverage("t-delta")["scores"])
    raises("import into a taken name: 409", lambda: c.import_archive("t-copy", tar_path), 409, "codebook_exists")
    raises("import of a cut archive: 422", lambda: c.import_archive("t-cut", _cut_copy(tar_path)), 422, "invalid_archive")
    lc, sent = counted_client(url)
    raises_local("import_archive(a directory)", lambda: lc.import_archive("t-x", os.path.dirname(path)), sent, IsADirectoryError, "import_archive takes one archive file")
    c.delete_codebook("t-copy")

    print("== local file errors: raised at once, never retried, nothing sent")
    local_file_errors(c, url, os.path.dirname(path), ck, fpath)

    print("== checkpoint directories: shards, index and side files as one entry")
    directory_checks(c, tempfile.mkdtemp(prefix="cm-dirs-"))

    print("== a body cut short is an error")
    srv = http.server.HTTPServer(("127.0.0.1", 0), _ShortHandler)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    short = Client(f"http://127.0.0.1:{srv.server_address[1]}", retries=0)
    raises("merged() on a short body: truncated_response", lambda: short.merged("x"), 200, "truncated_response")
    raises("merged_to_file() on a short body", lambda: short.merged_to_file("x", os.path.join(os.path.dirname(path), "short.st")), 200, "truncated_response")
    check("no partial file left behind", not any(f.startswith("short.st") for f in os.listdir(os.path.dirname(path))))
    srv.shutdown()
    srv = http.server.HTTPServer(("127.0.0.1", 0), _CutHandler)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    cut = Client(f"http://127.0.0.1:{srv.server_address[1]}", retries=0)
    short_dir = os.path.join(os.path.dirname(path), "short-dir")
    raises("merged_to_dir() cut off in its second shard", lambda: cut.merged_to_dir("x", short_dir, shard_size=1 << 20), 200, "truncated_response")
    check("merged_to_dir() that fails leaves no directory and no .partial (the first shard was whole)", not any(f.startswith("short-dir") for f in os.listdir(os.path.dirname(path))))
    srv.shutdown()

    print("== a dtype numpy lacks")
    bf16_checks(c)

    print("== delete codebooks")
    for name in ("t-main", "t-ties", "t-delta"):
        c.delete_codebook(name)
    raises("deleted codebook: 404", lambda: c.codebook("t-main"), 404, "codebook_not_found")
    shutil.rmtree(os.path.dirname(path), ignore_errors=True)


def _cut_copy(path: str) -> str:
    """A copy of the file at `path` without its last 1,500 bytes."""
    cut = path + ".cut"
    with open(path, "rb") as f, open(cut, "wb") as g:
        g.write(f.read()[:-1500])
    return cut


class _ShortHandler(http.server.BaseHTTPRequestHandler):
    """Answers a merge with a Content-Length of 1000 and only 16 bytes, then hangs up."""

    def do_POST(self):  # noqa: N802
        self.rfile.read(int(self.headers.get("Content-Length", 0)))
        self.send_response(200)
        self.send_header("Content-Length", "1000")
        self.send_header("X-Codemerge-Selected", "1")
        self.end_headers()
        self.wfile.write(b"\x08" + b"\x00" * 15)
        self.wfile.flush()
        self.close_connection = True

    def log_message(self, *a):
        pass


class _CutHandler(http.server.BaseHTTPRequestHandler):
    """Answers a merge with a safetensors file of three 1 MiB tensors, its header and the
    first 1.5 MiB of data sent of all its Content-Length, then hangs up (the client reads 1 MiB
    at a time: the first shard is written whole before the cut)."""

    def do_POST(self):  # noqa: N802
        self.rfile.read(int(self.headers.get("Content-Length", 0)))
        body = stnp.save({k: np.arange(1 << 18, dtype=np.float32) for k in "abc"})
        self.send_response(200)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("X-Codemerge-Selected", "1")
        self.end_headers()
        self.wfile.write(body[: len(body) - (3 << 19)])
        self.wfile.flush()
        self.close_connection = True

    def log_message(self, *a):
        pass


def directory_checks(c: Client, tmp: str) -> None:
    """A checkpoint directory (two shards, their index, a config) pushed as one entry, listed
    and pulled file for file, and merged into shards that hold the float64 reference."""
    c.create_codebook("t-dirs", fingerprint_dim=2)
    names = ["model-00001-of-00002.safetensors", "model-00002-of-00002.safetensors"]
    tensors = []
    for i in range(2):
        d = os.path.join(tmp, f"dir{i}")
        os.mkdir(d)
        t = {"a": np.arange(6, dtype=np.float32) * (i + 1), "b": np.full(3, 0.5 - i, np.float32), "c": np.linspace(-1, 1, 5).astype(np.float32) + i}
        tensors.append(t)
        stnp.save_file({"a": t["a"], "b": t["b"]}, os.path.join(d, names[0]), metadata={"format": "pt"})
        stnp.save_file({"c": t["c"]}, os.path.join(d, names[1]), metadata={"format": "pt"})
        with open(os.path.join(d, "model.safetensors.index.json"), "w") as f:
            json.dump({"metadata": {"total_size": 56}, "weight_map": {"a": names[0], "b": names[0], "c": names[1]}}, f)
        with open(os.path.join(d, "config.json"), "w") as f:
            f.write('{"model": %d}' % i)
        c.push("t-dirs", d, fingerprint=[1.0, float(i)])
    listed = c.files("t-dirs", 1)
    check("files(): the shards, then the other files, with their sizes", [f["name"] for f in listed] == names + ["config.json", "model.safetensors.index.json"] and listed[0]["kind"] == "safetensors" and listed[2]["kind"] == "file", str(listed))
    out = os.path.join(tmp, "pulled")
    n = c.pull_files("t-dirs", 2, out)
    same = all(open(os.path.join(out, f["name"]), "rb").read() == open(os.path.join(tmp, "dir1", f["name"]), "rb").read() for f in listed)
    check("pull_files gives back every file byte for byte", same and n == sum(f["bytes"] for f in listed), f"{n} bytes")
    merged = os.path.join(tmp, "merged-dir")
    m = c.merged_to_dir("t-dirs", merged, shard_size=30, strategy="explicit", seqs=[1, 2], weights=[0.25, 0.75], method="linear")
    files = sorted(os.listdir(merged))
    index = json.load(open(os.path.join(merged, "model.safetensors.index.json")))
    got = {}
    for shard in set(index["weight_map"].values()):
        got.update(stnp.load_file(os.path.join(merged, shard)))
    want = {k: 0.25 * tensors[0][k].astype(np.float64) + 0.75 * tensors[1][k].astype(np.float64) for k in "abc"}
    check("merged_to_dir: shards of at most 30 data bytes, indexed, the first entry's config", m.selected == [1, 2] and "config.json" in files and len(index["weight_map"]) == 3 and open(os.path.join(merged, "config.json")).read() == '{"model": 0}', str(files))
    check("merged_to_dir: the shards hold the float64 reference", all(np.allclose(got[k], want[k], rtol=0, atol=1e-6) for k in "abc"))
    check("merged_to_dir: the directory under its name, no .partial beside it", sorted(f for f in os.listdir(tmp) if f.startswith("merged-dir")) == ["merged-dir"])
    try:
        c.merged_to_dir("t-dirs", merged, shard_size=30, k=1)
        check("merged_to_dir into a directory that is not empty: FileExistsError", False, "no exception")
    except FileExistsError as e:
        check("merged_to_dir into a directory that is not empty: FileExistsError, the directory untouched", "not empty" in str(e) and sorted(os.listdir(merged)) == files, str(e))
    c.put_base("t-dirs", os.path.join(tmp, "dir0"))
    check("put_base of a directory: its files under base", [f["name"] for f in c.files("t-dirs", "base")] == [f["name"] for f in listed])
    tar_path = os.path.join(tmp, "t-dirs.tar")
    c.export_to_file("t-dirs", tar_path)
    with tarfile.open(tar_path) as t:
        members = t.getnames()
    check("an archive holds each directory's files as members", [f"entries/2/files/{f['name']}" for f in listed] == [m for m in members if m.startswith("entries/2/files/")], str(members))
    c.import_archive("t-dirs-copy", tar_path)
    back = os.path.join(tmp, "through-archive")
    c.pull_files("t-dirs-copy", 2, back)
    same = all(open(os.path.join(back, f["name"]), "rb").read() == open(os.path.join(tmp, "dir1", f["name"]), "rb").read() for f in listed)
    check("import_archive gives the directory back file for file", same and c.files("t-dirs-copy", "base") == c.files("t-dirs", "base"))
    c.delete_codebook("t-dirs-copy")
    c.delete_codebook("t-dirs")


def local_file_errors(c: Client, url: str, tmp: str, ck, fpath: str) -> None:
    """A checkpoint path that is a directory or missing, and a download into a directory or a
    missing folder, raise OSError before any request; a file that shrinks while it is sent
    raises OSError after one attempt; a retried push from a file sends it whole again."""
    shards = os.path.join(tmp, "shards")
    os.mkdir(shards)
    stnp.save_file(ck, os.path.join(shards, "model-00001-of-00001.safetensors"))
    notes = os.path.join(tmp, "notes")
    os.mkdir(notes)
    with open(os.path.join(notes, "config.json"), "w") as f:
        f.write("{}")
    missing = os.path.join(tmp, "missing.safetensors")
    n0 = c.codebook("t-delta")["stats"]["entries"]
    no_checkpoint = "the directory holds no .safetensors file"
    lc, sent = counted_client(url)
    raises_local("push(a directory without a checkpoint): OSError", lambda: lc.push("t-delta", notes, features=np.ones(50)), sent, OSError, no_checkpoint)
    raises_local("put_base(a directory without a checkpoint): OSError", lambda: lc.put_base("t-delta", notes), sent, OSError, no_checkpoint)
    raises_local("push(a missing file): FileNotFoundError", lambda: lc.push("t-delta", missing, features=np.ones(50)), sent, FileNotFoundError, "missing.safetensors")
    raises_local("merged_to_file(a directory)", lambda: lc.merged_to_file("t-delta", shards, k=1), sent, IsADirectoryError, "Is a directory")
    raises_local("merged_to_file(a missing folder)", lambda: lc.merged_to_file("t-delta", os.path.join(tmp, "nowhere", "m.st"), k=1), sent, FileNotFoundError, "nowhere")
    check("the local errors stored nothing", c.codebook("t-delta")["stats"]["entries"] == n0)

    shrinking = os.path.join(tmp, "shrinking.safetensors")
    stnp.save_file(ck, shrinking)
    lc, sent = counted_client(url, before=lambda _req: os.truncate(shrinking, 100))
    raises_local("a file that shrinks while sent: OSError, not retried", lambda: lc.push("t-delta", shrinking, features=np.ones(50)), sent, OSError, "ended after 100 of its", calls=1)
    check("the shrunk file stored nothing", c.codebook("t-delta")["stats"]["entries"] == n0)

    flaky = FlakyAdapter("lost", fail=1)
    s = requests.Session()
    s.mount("http://", flaky)
    e = Client(url, session=s, retries=3, backoff=0.01).push("t-delta", fpath, features=np.ones(50))
    with open(fpath, "rb") as f:
        whole = f.read()
    check("a retried push from a file sends it whole again", flaky.calls == 2 and bytes(c.checkpoint_bytes("t-delta", e["seq"])) == whole, f"calls={flaky.calls}")
    check("the files are left as they were", sorted(os.listdir(shards)) == ["model-00001-of-00001.safetensors"] and not os.path.exists(os.path.join(tmp, "nowhere")))


def _bf16_file(bits: np.ndarray) -> bytes:
    """A safetensors file of one BF16 tensor `h` with the given uint16 bit patterns, by hand."""
    data = np.ascontiguousarray(bits, dtype="<u2").tobytes()
    header = json.dumps({"h": {"dtype": "BF16", "shape": [len(bits)], "data_offsets": [0, len(data)]}}).encode()
    return len(header).to_bytes(8, "little") + header + data


def bf16_checks(c: Client) -> None:
    """Without torch, checkpoint() and merged() of a BF16 file raise ValueError naming the way
    out (the bytes forms still work); with torch they give torch tensors."""
    bits = np.array([0x3F80, 0xC000, 0x3E80], np.uint16)  # 1.0, -2.0, 0.25
    file = _bf16_file(bits)
    c.create_codebook("t-bf16", fingerprint_dim=1)
    c.push("t-bf16", file, fingerprint=[1.0])
    check("the BF16 bytes come back as pushed", bytes(c.checkpoint_bytes("t-bf16", 1)) == file)
    try:
        import torch  # noqa: F401
    except ImportError:
        for label, fn in (("checkpoint()", lambda: c.checkpoint("t-bf16", 1)), ("merged()", lambda: c.merged("t-bf16", k=1))):
            try:
                fn()
                check(f"{label} of BF16 without torch: ValueError", False, "no exception")
            except ValueError as e:
                check(f"{label} of BF16 without torch: ValueError saying to install torch", "BF16" in str(e) and "install torch" in str(e), str(e))
    else:
        got = c.checkpoint("t-bf16", 1)["h"]
        check("checkpoint() of BF16 with torch: a bfloat16 tensor", str(got.dtype) == "torch.bfloat16" and got.float().tolist() == [1.0, -2.0, 0.25])
    check("the client still works after a refused download", c.entry("t-bf16", 1)["seq"] == 1)
    c.delete_codebook("t-bf16")


def main() -> int:
    binary = sys.argv[1] if len(sys.argv) > 1 else os.environ.get("CODEMERGE_BIN", os.path.join(REPO_ROOT, "target", "debug", "codemerge"))
    if not os.path.exists(binary):
        print(f"no codemerge binary at {binary}; build it (cargo build) or pass its path")
        print("0 passed, 1 failed")
        return 1
    t0 = time.time()
    server = Server(binary)
    try:
        run(server.url)
    except Exception:  # noqa: BLE001
        traceback.print_exc()
        check("the test ran to its end", False)
    finally:
        server.stop()
    print(f"({time.time() - t0:.1f} s)")
    print(f"{PASSED} passed, {FAILED} failed")
    return 1 if FAILED else 0


if __name__ == "__main__":
    sys.exit(main())
