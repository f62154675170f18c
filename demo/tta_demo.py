#!/usr/bin/env python3
"""A real continual test-time adaptation (TTA) run against the codemerge server.

Needs: numpy, safetensors, requests, the client (`pip install -e clients/python`),
and `pip install scikit-learn matplotlib` (the digits data set ships inside scikit-learn:
nothing is downloaded at run time). No torch. Runs in about a minute on 2 CPU cores against a
release build:

    cargo build --release
    python3 demo/tta_demo.py --bin target/release/codemerge [--seeds 3] [--write-doc]

Setup
- Source model: scikit-learn's 8x8 digits; an MLP 64 -> 64 (ReLU) -> 10 trained on 1000 clean
  images. Its hidden layer is the frozen feature extractor; its output layer (`head.weight`
  64x10, `head.bias` 10, F32) is the head that adapts.
- Target stream: the 797 held-out images under six corruptions in turn (gaussian noise, blur,
  contrast drop, occlusion, salt-and-pepper, shift), `--per-domain` images each, in batches of
  `--batch`; nothing is labelled.
- One step (a stateless worker: it keeps only its student head; every past checkpoint lives in
  the server): the teacher predicts the batch (that prediction is the online accuracy) and
  labels it; the student head takes `--iters` SGD steps on cross-entropy over the pseudo-labels
  whose teacher confidence is >= `--tau`; the worker pushes the student head (safetensors) with
  the batch's source features (mean and std of the 64 hidden units over the batch, `features`,
  feature_dim 128; the server projects them to a 64-d fingerprint with its seeded gaussian
  projection) and pulls the merged teacher for the next step.

Methods compared
- source:      no adaptation.
- self-train:  teacher = the current student (no merging).
- ema:         teacher = EMA of the student checkpoints (alpha 0.1), computed by the server as an
               `explicit` linear merge of the last 40 entries with weights (1 - alpha)^age.
- recent, random, kmeans++: the server's strategies, k 5, sign_consistent merge, capacity 40,
               eviction oldest.
- leverage:    `preset: paper` (leverage top 5, leverage weights, sign_consistent), capacity 40,
               eviction lowest_leverage.
- released:    `preset: released` (centered leverage, uniform weights, ties with density 0.9 and
               scale 0.85 against the base = the source head), capacity 40, eviction
               lowest_leverage.

Prints a table of online accuracy (mean +- std over seeds), saves docs/tta_results.png, and with
`--write-doc` puts the measured table into docs/tta.md between its result markers.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(REPO_ROOT, "clients", "python"))
from codemerge_client import Client  # noqa: E402

DOMAINS = ["noise", "blur", "contrast", "occlusion", "salt_pepper", "shift"]
METHODS = ["source", "self-train", "ema", "recent", "random", "kmeans++", "leverage", "released"]
SERVER_METHODS = {"ema", "recent", "random", "kmeans++", "leverage", "released"}


# ------------------------------------------------------------------------------------------------
# Data, corruptions, source model


def corrupt(x: np.ndarray, kind: str, rng: np.random.Generator) -> np.ndarray:
    """Corrupt a batch of 8x8 images in [0, 1] (shape n x 64)."""
    img = x.reshape(-1, 8, 8).copy()
    if kind == "noise":
        img = img + rng.normal(0, 0.4, img.shape)
    elif kind == "blur":
        k = np.array([0.25, 0.5, 0.25])
        p = np.pad(img, ((0, 0), (1, 1), (1, 1)), mode="edge")
        img = sum(k[i] * p[:, i : i + 8, 1:9] for i in range(3))
        p = np.pad(img, ((0, 0), (1, 1), (1, 1)), mode="edge")
        img = sum(k[i] * p[:, 1:9, i : i + 8] for i in range(3))
        p = np.pad(img, ((0, 0), (1, 1), (1, 1)), mode="edge")  # twice: a strong blur
        img = sum(k[i] * p[:, i : i + 8, 1:9] for i in range(3))
        p = np.pad(img, ((0, 0), (1, 1), (1, 1)), mode="edge")
        img = sum(k[i] * p[:, 1:9, i : i + 8] for i in range(3))
    elif kind == "contrast":
        img = 0.5 + 0.4 * (img - 0.5)
    elif kind == "occlusion":
        for j in range(len(img)):
            r, c = rng.integers(0, 5, 2)
            img[j, r : r + 4, c : c + 4] = 0.0
    elif kind == "salt_pepper":
        u = rng.random(img.shape)
        img = np.where(u < 0.1, 0.0, np.where(u > 0.9, 1.0, img))
    elif kind == "shift":
        img = np.roll(img, shift=1, axis=2)
        img[:, :, 0] = 0
    return np.clip(img, 0, 1).reshape(-1, 64)


def softmax(z: np.ndarray) -> np.ndarray:
    z = z - z.max(1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(1, keepdims=True)


class Source:
    """The frozen extractor and the source head of an MLP trained on clean digits."""

    def __init__(self, Xtr: np.ndarray, ytr: np.ndarray, seed: int):
        import warnings

        from sklearn.exceptions import ConvergenceWarning
        from sklearn.neural_network import MLPClassifier

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            m = MLPClassifier(hidden_layer_sizes=(64,), max_iter=300, random_state=seed).fit(Xtr, ytr)
        self.W1, self.b1 = m.coefs_[0], m.intercepts_[0]
        self.head = {
            "head.weight": m.coefs_[1].astype(np.float32),
            "head.bias": m.intercepts_[1].astype(np.float32),
        }

    def features(self, x: np.ndarray) -> np.ndarray:
        return np.maximum(x @ self.W1 + self.b1, 0.0)


def logits(head: dict, h: np.ndarray) -> np.ndarray:
    return h @ head["head.weight"].astype(np.float64) + head["head.bias"].astype(np.float64)


# ------------------------------------------------------------------------------------------------
# One run of one method


def codebook_config(method: str, capacity: int) -> dict:
    common = dict(feature_dim=128, fingerprint_dim=64, projection="gaussian", seed=7, capacity=capacity)
    if method == "leverage":
        return dict(preset="paper", eviction="lowest_leverage", **common)
    if method == "released":
        return dict(preset="released", eviction="lowest_leverage", **common)
    if method == "ema":
        return dict(common, capacity=None, method="linear", eviction="oldest")
    return dict(top_k=5, method="sign_consistent", eviction="oldest", **common)


def run_method(method, src, stream_x, stream_y, args, client, seed):
    """Online accuracy per batch for one method on one stream."""
    rng = np.random.default_rng(1000 + seed)
    student = {k: v.copy() for k, v in src.head.items()}
    teacher = {k: v.copy() for k, v in src.head.items()}
    name = f"tta-{method.replace('+', 'p')}-s{seed}"
    if method in SERVER_METHODS:
        try:
            client.delete_codebook(name)
        except Exception:
            pass
        client.create_codebook(name, **{k: v for k, v in codebook_config(method, args.capacity).items() if v is not None})
        if method == "released":
            client.put_base(name, src.head)  # ties merges against the source head
    accs = []
    seqs: list[int] = []
    for start in range(0, len(stream_y), args.batch):
        xb = stream_x[start : start + args.batch]
        yb = stream_y[start : start + args.batch]
        h = src.features(xb)
        if method == "self-train":
            teacher = student
        p = softmax(logits(teacher, h))
        accs.append(float((p.argmax(1) == yb).mean()))
        if method == "source":
            continue
        # Adapt the student head on the teacher's confident pseudo-labels.
        mask = p.max(1) >= args.tau
        if mask.any():
            hm, ym = h[mask], p[mask].argmax(1)
            W = student["head.weight"].astype(np.float64)
            b = student["head.bias"].astype(np.float64)
            for _ in range(args.iters):
                q = softmax(hm @ W + b)
                q[np.arange(len(ym)), ym] -= 1.0
                W -= args.lr * (hm.T @ q) / len(ym)
                b -= args.lr * q.mean(0)
            student = {"head.weight": W.astype(np.float32), "head.bias": b.astype(np.float32)}
        if method == "self-train":
            continue
        # The stateless worker: push this step's head with the batch's source features, pull the teacher.
        feats = np.concatenate([h.mean(0), h.std(0)])
        e = client.push(name, student, features=feats, metadata={"step": len(accs)})
        seqs.append(e["seq"])
        if method == "ema":
            last = seqs[-40:][::-1]  # newest first
            w = [(1 - args.ema_alpha) ** j for j in range(len(last))]
            teacher = client.merged(name, strategy="explicit", seqs=last, weights=w, method="linear")
        elif method == "leverage" or method == "released":
            teacher = client.merged(name)  # the codebook's preset does the rest
        else:
            teacher = client.merged(name, strategy=method, k=args.k, seed=int(rng.integers(0, 2**31)))
    if method in SERVER_METHODS and not args.keep:
        client.delete_codebook(name)
    return np.array(accs)


# ------------------------------------------------------------------------------------------------
# Server, table, plot, doc


class Server:
    def __init__(self, binary: str):
        self.dir = tempfile.mkdtemp(prefix="codemerge-tta-")
        self.proc = subprocess.Popen(
            [binary, "serve", "--listen", "127.0.0.1:0", "--data-dir", self.dir],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        )
        self.url = None
        ready = threading.Event()

        def read():
            for raw in self.proc.stderr:
                m = re.search(r"listen=(\S+)", re.sub(r"\x1b\[[0-9;]*m", "", raw.decode("utf-8", "replace")))
                if m and self.url is None:
                    self.url = "http://" + m.group(1)
                    ready.set()
            ready.set()

        threading.Thread(target=read, daemon=True).start()
        if not ready.wait(20) or self.url is None:
            self.stop()
            raise SystemExit("codemerge did not start (no listen= line within 20 s)")

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        shutil.rmtree(self.dir, ignore_errors=True)


def table(results: dict, n_per_domain_batches: int) -> str:
    """Markdown: overall online accuracy (mean +- std over seeds) and per-domain means."""
    head = "| method | online acc. (mean ± std) | vs source, paired | " + " | ".join(DOMAINS) + " |"
    sep = "|---|---|---|" + "---|" * len(DOMAINS)
    rows = [head, sep]
    src = np.stack(results["source"]).mean(1) * 100
    sd = lambda v: v.std(ddof=1) if len(v) > 1 else 0.0  # noqa: E731
    for m in METHODS:
        runs = np.stack(results[m])  # seeds x batches
        overall = runs.mean(1) * 100
        diff = overall - src
        dom = [runs[:, i * n_per_domain_batches : (i + 1) * n_per_domain_batches].mean() * 100 for i in range(len(DOMAINS))]
        rows.append(
            f"| {m} | {overall.mean():.1f} ± {sd(overall):.1f} | {diff.mean():+.1f} ± {sd(diff):.1f} | "
            + " | ".join(f"{d:.1f}" for d in dom)
            + " |"
        )
    return "\n".join(rows)


def plot(results: dict, args, n_per_domain_batches: int, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(11, 5))
    win = max(1, n_per_domain_batches // 3)
    styles = {"source": ("k", "--"), "self-train": ("tab:gray", ":")}
    for m in METHODS:
        runs = np.stack(results[m]).mean(0) * 100
        sm = np.convolve(runs, np.ones(win) / win, mode="valid")
        color, ls = styles.get(m, (None, "-"))
        ax.plot(np.arange(len(sm)) + win - 1, sm, label=m, color=color, linestyle=ls, linewidth=2.2 if m == "leverage" else 1.4)
    for i, d in enumerate(DOMAINS):
        ax.axvline(i * n_per_domain_batches, color="0.85", linewidth=0.8)
        ax.text(i * n_per_domain_batches + 1, 95, d, fontsize=9, color="0.35")
    ax.set_xlabel(f"batch ({args.batch} images each)")
    ax.set_ylabel(f"online accuracy, %")
    ax.set_ylim(0, 100)
    ax.set_title(
        f"Continual TTA on corrupted digits: teacher accuracy over the stream "
        f"(moving mean over {win} batches, mean of {len(args.seed_list)} seeds)",
        fontsize=10,
    )
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=len(METHODS), fontsize=9, frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def write_doc(path: str, text: str) -> None:
    start, end = "<!-- tta-results:start -->", "<!-- tta-results:end -->"
    doc = open(path).read() if os.path.exists(path) else f"# TTA\n\n{start}\n{end}\n"
    if start not in doc:
        doc += f"\n{start}\n{end}\n"
    before, rest = doc.split(start, 1)
    after = rest.split(end, 1)[1] if end in rest else ""
    with open(path, "w") as f:
        f.write(before + start + "\n" + text + "\n" + end + after)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bin", default=os.environ.get("CODEMERGE_BIN", os.path.join(REPO_ROOT, "target", "release", "codemerge")))
    ap.add_argument("--url", help="use a running server instead of starting --bin")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--per-domain", type=int, default=300, help="images per corruption")
    ap.add_argument("--batch", type=int, default=10)
    ap.add_argument("--lr", type=float, default=0.1)
    ap.add_argument("--iters", type=int, default=1, help="SGD steps per batch")
    ap.add_argument("--tau", type=float, default=0.8, help="pseudo-label confidence threshold")
    ap.add_argument("--k", type=int, default=5)
    ap.add_argument("--capacity", type=int, default=40)
    ap.add_argument("--ema-alpha", type=float, default=0.1)
    ap.add_argument("--plot", default=os.path.join(REPO_ROOT, "docs", "tta_results.png"))
    ap.add_argument("--write-doc", action="store_true", help="write the table into docs/tta.md")
    ap.add_argument("--workers", type=int, default=2, help="methods run at once")
    ap.add_argument("--keep", action="store_true", help="keep the codebooks")
    args = ap.parse_args()
    args.seed_list = list(range(args.seeds))

    from sklearn.datasets import load_digits

    t0 = time.time()
    X, y = load_digits(return_X_y=True)
    X = X / 16.0
    server = None
    if args.url:
        url = args.url
    else:
        if not os.path.exists(args.bin):
            raise SystemExit(f"no codemerge binary at {args.bin}; cargo build --release, or pass --bin / --url")
        server = Server(args.bin)
        url = server.url
    client = Client(url)
    nb = -(-args.per_domain // args.batch)  # batches per domain
    results = {m: [] for m in METHODS}
    try:
        for seed in args.seed_list:
            rng = np.random.default_rng(seed)
            perm = rng.permutation(len(y))
            tr, te = perm[:1000], perm[1000:]
            src = Source(X[tr], y[tr], seed)
            xs, ys = [], []
            for d in DOMAINS:
                idx = rng.choice(te, size=nb * args.batch, replace=nb * args.batch > len(te))
                xs.append(corrupt(X[idx], d, rng))
                ys.append(y[idx])
            sx, sy = np.concatenate(xs), np.concatenate(ys)
            # Two workers at a time (one per core); each method has its own codebook and rng.
            def one(m, src=src, sx=sx, sy=sy, seed=seed):
                t = time.time()
                acc = run_method(m, src, sx, sy, args, client, seed)
                print(f"seed {seed} {m:<11} online acc {acc.mean() * 100:5.1f}%  ({time.time() - t:.1f} s)", flush=True)
                return acc

            with ThreadPoolExecutor(args.workers) as pool:
                for m, acc in zip(METHODS, pool.map(one, METHODS)):
                    results[m].append(acc)
    finally:
        if server:
            server.stop()
    runtime = time.time() - t0
    tab = table(results, nb)
    cmd = "python3 demo/tta_demo.py " + " ".join(sys.argv[1:])
    print()
    print(tab)
    print(f"\n{args.seeds} seeds, {len(DOMAINS)} domains x {nb * args.batch} images, batch {args.batch}; runtime {runtime:.0f} s")
    os.makedirs(os.path.dirname(args.plot), exist_ok=True)
    plot(results, args, nb, args.plot)
    print(f"plot: {args.plot}")
    if args.write_doc:
        text = (
            f"Measured with `{cmd.strip()}` against a release build on {os.cpu_count()} CPU cores "
            f"(runtime {runtime:.0f} s): {args.seeds} seeds (each its own source model and stream), "
            f"{len(DOMAINS)} domains x {nb * args.batch} images, batch {args.batch}, lr {args.lr}, "
            f"{args.iters} SGD step(s) per batch, tau {args.tau}, k {args.k}, capacity {args.capacity}. "
            "Online accuracy = the teacher's accuracy on each batch before adapting on it, in %; "
            "the spread is the sample std over seeds; \"vs source, paired\" is the mean ± std over seeds of "
            "(method − source) on the same seed's model and stream; the domain columns are means over seeds.\n\n" + tab
        )
        write_doc(os.path.join(REPO_ROOT, "docs", "tta.md"), text)
        print("wrote docs/tta.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
