#!/usr/bin/env python3
"""codemerge's `ties` against mergekit's on the same merge (issue 4, item 6c).

    python3 bench/vs_mergekit.py [--mb 673] [--density 0.5 [--density 1.0]]
        [--weights 1,0.6,0.4] [--bin target/release/codemerge] [--venv DIR] [--work DIR] [--keep]

Builds nothing: run `cargo build --release` first. Needs numpy and curl (and /usr/bin/time if
present). mergekit runs from its own virtual environment: --venv (default
~/.cache/codemerge/venv-mergekit) is created with `python3 -m venv` and
`pip install -r bench/requirements-mergekit.txt` when it has no `mergekit-yaml` (this is the
only step that uses the network: it pulls torch, several GB). mergekit itself runs with
HF_HUB_OFFLINE=1. Disk: about 9 x --mb under --work (4 inputs, the server's copy of them, two
outputs per density); removed at the end unless --keep.

What it does, in one run on one machine:
  1. Writes a base and three checkpoints as Hugging Face model directories (config.json of a small
     LlamaForCausalLM sized so its F32 weights make --mb MB, and a model.safetensors with exactly
     the tensor names and shapes mergekit's llama architecture expects, written by hand). Each
     checkpoint is base + delta_i, delta_i = 1e-3 (0.6 g + 0.8 e_i) with g shared by the three
     (so the signs partly agree and the election matters) and 2% of each delta exactly 0.
  2. mergekit: `mergekit-yaml` with merge_method ties, the base, the three models with
     `weight: w_i, density: D`, `normalize: true`, dtype float32, on the CPU, under
     /usr/bin/time -v (its peak RSS; wall time from here).
  3. codemerge: the same inputs uploaded to a server started with --merge-cache-bytes 0 (every
     merge computes), then POST .../merge with strategy explicit, the same weights in the same
     order, method ties, density D, scale 1, renormalize true, written to a file by curl; the
     server's peak RSS during the merge (VmHWM after a reset through /proc/PID/clear_refs, and
     /proc sampling). The upload time is printed but is not part of the ratio.
     codemerge normalises the weights to sum 1 and mergekit does not, but with renormalize /
     normalize both divide sum_i w_i delta_i [kept] by sum_i w_i [kept], so the weights' scale
     cancels; the default weights (sum 2) test exactly that.
  4. Every element of every tensor is compared with codemerge's F32 tolerance (the one
     tests/e2e/e2e_test.py holds the server to),
     |mergekit - codemerge| <= 1e-6 (largest input magnitude in the tensor + |codemerge|).
     Elements outside it must be explained, as computed here in numpy from the inputs: either
     (cut) some delta_i's |delta| equals the trim cut of its tensor while only some of the equal
     magnitudes are kept (codemerge gives them to the lower flat index; mergekit's torch.argsort
     breaks such ties its own way), or (near 0) the elected sum sum_i w_i delta_i over the trimmed
     deltas is within rounding of 0, |sum| <= 1e-6 sum_i |w_i delta_i| (mergekit sums in f32 with
     unnormalised weights, codemerge in f64, so the elected sign may differ). The comparison
     passes when every differing element is explained; exit status 1 otherwise. Both outputs are
     also checked against an f64 numpy evaluation of the ties rule (trim with the lower index
     winning at the cut, elect, mix, renormalise, scale; tests/e2e/e2e_test.py writes it out)
     (informational).
"""
import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REQUIREMENTS = os.path.join(ROOT, "bench", "requirements-mergekit.txt")
BLOCK = 1 << 22  # elements per generated / compared block


# ---------------------------------------------------------------------------- model layout

def llama_dims(mb):
    """(hidden, intermediate, layers, vocab) of a LlamaForCausalLM whose F32 weights make about
    `mb` MB (10^6 bytes); 673 MB gives hidden 1024, intermediate 2816, 8 layers, vocab 32000."""
    params = mb * 1e6 / 4
    hidden = 1024 if params >= 50e6 else 512 if params >= 4e6 else 128
    inter = hidden * 11 // 4
    per_layer = 4 * hidden * hidden + 3 * hidden * inter + 2 * hidden
    vocab = min(32000, max(64, int(0.4 * params / (2 * hidden)) // 64 * 64))
    layers = max(1, round((params - 2 * vocab * hidden - hidden) / per_layer))
    return hidden, inter, layers, vocab


def llama_tensors(hidden, inter, layers, vocab):
    """Names and shapes in the order of mergekit's llama architecture (_data/architectures/llama.json)."""
    t = [("model.embed_tokens.weight", [vocab, hidden])]
    for i in range(layers):
        p = f"model.layers.{i}."
        t += [(p + "input_layernorm.weight", [hidden]),
              (p + "self_attn.q_proj.weight", [hidden, hidden]),
              (p + "self_attn.k_proj.weight", [hidden, hidden]),
              (p + "self_attn.v_proj.weight", [hidden, hidden]),
              (p + "self_attn.o_proj.weight", [hidden, hidden]),
              (p + "post_attention_layernorm.weight", [hidden]),
              (p + "mlp.up_proj.weight", [inter, hidden]),
              (p + "mlp.gate_proj.weight", [inter, hidden]),
              (p + "mlp.down_proj.weight", [hidden, inter])]
    t += [("model.norm.weight", [hidden]), ("lm_head.weight", [vocab, hidden])]
    return t


def llama_config(hidden, inter, layers, vocab):
    heads = hidden // 64
    return {"architectures": ["LlamaForCausalLM"], "model_type": "llama", "hidden_size": hidden,
            "intermediate_size": inter, "num_hidden_layers": layers, "num_attention_heads": heads,
            "num_key_value_heads": heads, "vocab_size": vocab, "max_position_embeddings": 2048,
            "rms_norm_eps": 1e-5, "rope_theta": 10000.0, "hidden_act": "silu",
            "tie_word_embeddings": False, "torch_dtype": "float32", "bos_token_id": 1,
            "eos_token_id": 2}


def st_header(tensors):
    header, off = {"__metadata__": {"format": "pt"}}, 0
    for name, shape in tensors:
        n = math.prod(shape) * 4
        header[name] = {"dtype": "F32", "shape": shape, "data_offsets": [off, off + n]}
        off += n
    h = json.dumps(header).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    return len(h).to_bytes(8, "little") + h


def write_models(dirs, tensors, config, seed):
    """dirs[0] is the base, dirs[1:] the checkpoints; F32 safetensors written block by block
    (the safetensors package would need every tensor in memory at once)."""
    rng = np.random.default_rng(seed)
    files = []
    for d in dirs:
        os.makedirs(d, exist_ok=True)
        with open(os.path.join(d, "config.json"), "w") as f:
            json.dump(config, f, indent=1)
        f = open(os.path.join(d, "model.safetensors"), "wb")
        f.write(st_header(tensors))
        files.append(f)
    try:
        for name, shape in tensors:
            left = math.prod(shape)
            while left:
                m = min(left, BLOCK)
                left -= m
                if name.endswith("norm.weight"):
                    base = np.ones(m, np.float32)  # as llama initialises them: δ then rounds at ulp(1)
                else:
                    base = rng.standard_normal(m, dtype=np.float32) * np.float32(0.02)
                files[0].write(base.tobytes())
                g = rng.standard_normal(m, dtype=np.float32) * np.float32(0.6e-3)
                for f in files[1:]:
                    d = g + rng.standard_normal(m, dtype=np.float32) * np.float32(0.8e-3)
                    d[rng.random(m, dtype=np.float32) < 0.02] = 0
                    f.write((base + d).tobytes())
    finally:
        for f in files:
            f.close()


def st_index(path):
    """{name: (path, data offset, shape)} of a safetensors file (F32 only here)."""
    with open(path, "rb") as f:
        n = int.from_bytes(f.read(8), "little")
        header = json.loads(f.read(n))
    header.pop("__metadata__", None)
    out = {}
    for name, v in header.items():
        if v["dtype"] != "F32":
            raise SystemExit(f"{path}: {name} is {v['dtype']}, expected F32")
        out[name] = (path, 8 + n + v["data_offsets"][0], v["shape"])
    return out


def st_array(entry):
    path, off, shape = entry
    return np.memmap(path, np.float32, "r", off, (math.prod(shape),))


# ---------------------------------------------------------------------------- processes

def ensure_venv(venv):
    exe = os.path.join(venv, "bin", "mergekit-yaml")
    if not os.path.exists(exe):
        print(f"# creating {venv} and installing mergekit ({REQUIREMENTS}); this pulls torch", flush=True)
        subprocess.run([sys.executable, "-m", "venv", venv], check=True)
        subprocess.run([os.path.join(venv, "bin", "pip"), "install", "-r", REQUIREMENTS], check=True)
    version = subprocess.run([os.path.join(venv, "bin", "python"), "-c",
                              "import importlib.metadata as m; print(m.version('mergekit'), m.version('torch'))"],
                             check=True, capture_output=True, text=True).stdout.split()
    return exe, version[0], version[1]


def start_server(binary, data_dir):
    p = subprocess.Popen([binary, "serve", "--listen", "127.0.0.1:0", "--data-dir", data_dir,
                          "--merge-cache-bytes", "0"],
                         stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    for line in p.stderr:
        if "listen=" in line:
            addr = line.split("listen=")[1].split()[0]
            threading.Thread(target=lambda: [None for _ in p.stderr], daemon=True).start()
            return p, f"http://{addr}"
    raise SystemExit("server did not start")


def curl(*args):
    return subprocess.run(["curl", "-sS", "-f", *args], check=True, capture_output=True, text=True).stdout


def proc_status(pid, key):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024
    return 0


def cpu_seconds(pid):
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


def peak_rss_during(pid, fn):
    """(seconds, peak RSS bytes, CPU seconds) of `pid` while fn runs: peak = VmHWM after
    resetting it (exact), or sampling every 20 ms where /proc/PID/clear_refs cannot be written."""
    try:
        with open(f"/proc/{pid}/clear_refs", "w") as f:
            f.write("5")
        hwm_reset = True
    except OSError:
        hwm_reset = False
    peak = [0]
    stop = threading.Event()

    def sample():
        while not stop.is_set():
            try:
                peak[0] = max(peak[0], proc_status(pid, "VmRSS"))
            except OSError:
                pass
            time.sleep(0.02)

    th = threading.Thread(target=sample)
    th.start()
    cpu = cpu_seconds(pid)
    t = time.perf_counter()
    try:
        fn()
    finally:
        dt = time.perf_counter() - t
        stop.set()
        th.join()
    cpu = cpu_seconds(pid) - cpu
    if hwm_reset:
        peak[0] = max(peak[0], proc_status(pid, "VmHWM"))
    return dt, peak[0], cpu


def run_mergekit(exe, venv, cfg_path, out_dir, log_path, work):
    """(seconds, peak RSS bytes, CPU seconds) of one mergekit-yaml run."""
    env = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1", HF_DATASETS_OFFLINE="1",
               HF_HOME=os.path.join(work, "hf-home"), PATH=os.path.join(venv, "bin") + ":" + os.environ["PATH"])
    cmd = [exe, cfg_path, out_dir, "--device", "cpu", "--no-copy-tokenizer", "--no-write-model-card"]
    time_out = os.path.join(work, "mergekit.time")
    gnu_time = shutil.which("time") or ("/usr/bin/time" if os.path.exists("/usr/bin/time") else None)
    if gnu_time:
        cmd = [gnu_time, "-v", "-o", time_out] + cmd
    with open(log_path, "w") as log:
        t = time.perf_counter()
        p = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        _, status, rusage = os.wait4(p.pid, 0)
        dt = time.perf_counter() - t
    p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode != 0:
        with open(log_path) as f:
            sys.stderr.write(f.read()[-4000:])
        raise SystemExit(f"mergekit-yaml failed ({p.returncode}); log: {log_path}")
    peak = rusage.ru_maxrss * 1024  # the same number GNU time reports (it also reads wait4)
    if gnu_time and os.path.exists(time_out):
        with open(time_out) as f:
            for line in f:
                if "Maximum resident set size" in line:
                    peak = int(line.split(":")[1]) * 1024
    return dt, peak, rusage.ru_utime + rusage.ru_stime


# ---------------------------------------------------------------------------- comparison

def compare(tensors, base_f, ckpt_fs, weights, density, mk_idx, cm_idx):
    """Counts over all elements of mergekit vs codemerge, and the explanation of every element
    outside the tolerance; see the module docstring."""
    w = np.asarray(weights, np.float64)
    w = w / w.sum()
    base_idx = st_index(base_f)
    ck_idx = [st_index(p) for p in ckpt_fs]
    c = dict(total=0, within=0, differ=0, cut=0, near0=0, both=0, unexplained=0,
             cm_vs_ref=0, mk_vs_ref=0, cm_vs_ref_unexpl=0, mk_vs_ref_unexpl=0, ambiguous_cut=0)
    examples = []
    for name, shape in tensors:
        b = st_array(base_idx[name])
        xs = [st_array(ix[name]) for ix in ck_idx]
        mk = st_array(mk_idx[name])
        cm = st_array(cm_idx[name])
        n = b.size
        max_in = max(float(np.abs(a).max()) for a in [b] + xs)
        # Trim: δ in f32 as both implementations take it; codemerge's kept set (lower index wins
        # at the cut) and the elements whose fate at the cut is up to the tie-break.
        keep, amb = [], np.zeros(n, bool)
        k = int(math.floor(density * n)) if density < 1 else n
        for x in xs:
            mag = np.abs(x - b)
            if k >= n:
                keep.append(None)
                continue
            cut = np.partition(mag, n - k)[n - k]
            kp = mag > cut
            eq = np.flatnonzero(mag == cut)
            need = k - int(kp.sum())
            kp[eq[:need]] = True
            if need < eq.size:
                amb[eq] = True
                c["ambiguous_cut"] += eq.size
            keep.append(kp)
            del mag
        for s in range(0, n, BLOCK):
            e = min(n, s + BLOCK)
            b64 = b[s:e].astype(np.float64)
            d = np.stack([(x[s:e] - b[s:e]).astype(np.float64) for x in xs])  # f32 δ, exactly in f64
            for i, kp in enumerate(keep):
                if kp is not None:
                    d[i, ~kp[s:e]] = 0
            wd = w[:, None] * d
            ssum = wd.sum(0)
            asum = np.abs(wd).sum(0)
            elected = np.where(ssum >= 0, 1.0, -1.0)
            agree = (np.sign(d) == elected) & (d != 0)
            kept_w = (w[:, None] * agree).sum(0)
            mixed = (wd * agree).sum(0) / np.where(kept_w == 0, 1.0, kept_w)
            ref = b64 + mixed
            a32 = mk[s:e].astype(np.float64)
            c32 = cm[s:e].astype(np.float64)
            diff = np.abs(a32 - c32) > 1e-6 * (max_in + np.abs(c32))
            near0 = np.abs(ssum) <= 1e-6 * asum
            cut = amb[s:e]
            explained = near0 | cut
            c["total"] += e - s
            c["differ"] += int(diff.sum())
            c["cut"] += int((diff & cut & ~near0).sum())
            c["near0"] += int((diff & near0 & ~cut).sum())
            c["both"] += int((diff & near0 & cut).sum())
            bad = diff & ~explained
            c["unexplained"] += int(bad.sum())
            for j in np.flatnonzero(bad)[:max(0, 5 - len(examples))]:
                examples.append(f"{name}[{s + j}]: mergekit {a32[j]!r} codemerge {c32[j]!r} ref {ref[j]!r} "
                                f"deltas {d[:, j].tolist()} sum {ssum[j]!r}")
            for key, out in (("cm_vs_ref", c32), ("mk_vs_ref", a32)):
                off = np.abs(out - ref) > 1e-6 * (max_in + np.abs(ref))
                c[key] += int(off.sum())
                c[key + "_unexpl"] += int((off & ~explained).sum())
        del keep, amb
    c["within"] = c["total"] - c["differ"]
    return c, examples


# ---------------------------------------------------------------------------- main

def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mb", type=float, default=673.0, help="size of each checkpoint in MB (10^6 bytes)")
    ap.add_argument("--density", type=float, action="append", help="ties density (repeatable; default 0.5)")
    ap.add_argument("--weights", default="1,0.6,0.4", help="the three checkpoints' weights, in order")
    ap.add_argument("--bin", default=os.path.join(ROOT, "target", "release", "codemerge"))
    ap.add_argument("--venv", default=os.path.expanduser("~/.cache/codemerge/venv-mergekit"))
    ap.add_argument("--work", default=None, help="scratch directory (default: a temp dir under /tmp)")
    ap.add_argument("--keep", action="store_true", help="keep the scratch directory")
    ap.add_argument("--seed", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=1,
                    help="run each codemerge merge this many times (the ratio uses the first, the one compared)")
    args = ap.parse_args()
    densities = args.density or [0.5]
    weights = [float(x) for x in args.weights.split(",")]
    if len(weights) != 3:
        raise SystemExit("--weights takes three numbers")

    exe, mk_version, torch_version = ensure_venv(args.venv)
    load0 = os.getloadavg()[0]
    work = args.work or tempfile.mkdtemp(prefix="codemerge-mergekit-")
    os.makedirs(work, exist_ok=True)
    srv = None
    ok = True
    try:
        hidden, inter, layers, vocab = llama_dims(args.mb)
        tensors = llama_tensors(hidden, inter, layers, vocab)
        params = sum(math.prod(s) for _, s in tensors)
        dirs = [os.path.join(work, n) for n in ("base", "ckpt1", "ckpt2", "ckpt3")]
        t = time.perf_counter()
        write_models(dirs, tensors, llama_config(hidden, inter, layers, vocab), args.seed)
        files = [os.path.join(d, "model.safetensors") for d in dirs]
        size = os.path.getsize(files[0])
        print(f"# wrote base + 3 checkpoints of {size / 1e6:.0f} MB in {time.perf_counter() - t:.1f} s "
              f"(LlamaForCausalLM hidden {hidden}, intermediate {inter}, {layers} layers, vocab {vocab}, "
              f"{params / 1e6:.1f}M F32 params, {len(tensors)} tensors)", flush=True)

        srv, url = start_server(args.bin, os.path.join(work, "data"))
        curl("-X", "PUT", f"{url}/v1/codebooks/mk", "-H", "content-type: application/json",
             "-d", json.dumps({"fingerprint_dim": 4}))
        t = time.perf_counter()
        curl("-X", "PUT", f"{url}/v1/codebooks/mk/base", "--data-binary", f"@{files[0]}", "-o", "/dev/null")
        for i, f in enumerate(files[1:]):
            out = json.loads(curl("-X", "POST", f"{url}/v1/codebooks/mk/entries",
                                  "-F", f"fingerprint={json.dumps([float(i + 1), 1.0, 0.5, 0.25])}",
                                  "-F", f"checkpoint=@{f}"))
            assert out["seq"] == i + 1, out
        t_upload = time.perf_counter() - t

        rows = []
        for density in densities:
            tag = f"d{density:g}"
            cfg = {"merge_method": "ties", "base_model": dirs[0],
                   "models": [{"model": d, "parameters": {"weight": wi, "density": density}}
                              for d, wi in zip(dirs[1:], weights)],
                   "parameters": {"normalize": True}, "dtype": "float32"}
            cfg_path = os.path.join(work, f"mergekit-{tag}.yml")
            with open(cfg_path, "w") as f:
                json.dump(cfg, f, indent=1)  # JSON is YAML
            mk_out = os.path.join(work, f"mergekit-{tag}")
            print(f"# density {density:g}: mergekit ...", flush=True)
            t_mk, rss_mk, cpu_mk = run_mergekit(exe, args.venv, cfg_path, mk_out, os.path.join(work, f"mergekit-{tag}.log"), work)
            mk_idx = {}
            for fn in sorted(os.listdir(mk_out)):
                if fn.endswith(".safetensors"):
                    mk_idx.update(st_index(os.path.join(mk_out, fn)))

            cm_out = os.path.join(work, f"codemerge-{tag}.safetensors")
            body = {"strategy": "explicit", "seqs": [1, 2, 3], "weights": weights, "method": "ties",
                    "density": density, "scale": 1.0, "renormalize": True}
            print(f"# density {density:g}: codemerge ...", flush=True)
            t_cm, rss_cm, cpu_cm = peak_rss_during(srv.pid, lambda: curl(
                "-X", "POST", f"{url}/v1/codebooks/mk/merge", "-H", "content-type: application/json",
                "-d", json.dumps(body), "-o", cm_out))
            cm_idx = st_index(cm_out)
            # Repeats (the chunks now in the page cache and hash-checked), written to a file like
            # the first merge and like mergekit's output.
            again_out = cm_out + ".again"
            t_again = [peak_rss_during(srv.pid, lambda: curl(
                "-X", "POST", f"{url}/v1/codebooks/mk/merge", "-H", "content-type: application/json",
                "-d", json.dumps(body), "-o", again_out))[0] for _ in range(args.repeat - 1)]
            if os.path.exists(again_out):
                os.remove(again_out)
            missing = {n for n, _ in tensors} - set(mk_idx) | {n for n, _ in tensors} - set(cm_idx)
            if missing:
                raise SystemExit(f"outputs lack tensors: {sorted(missing)[:5]}")

            print(f"# density {density:g}: comparing ...", flush=True)
            t = time.perf_counter()
            c, examples = compare(tensors, files[0], files[1:], weights, density, mk_idx, cm_idx)
            t_cmp = time.perf_counter() - t
            passed = c["unexplained"] == 0
            ok &= passed
            rows.append((density, t_mk, t_cm, rss_mk, rss_cm, c, examples, passed, t_cmp, t_again, cpu_mk, cpu_cm))
            shutil.rmtree(mk_out, ignore_errors=True)
            os.remove(cm_out)
        srv.terminate()
        srv.wait()
        srv = None
        load1 = os.getloadavg()[0]
        t = time.perf_counter()
        subprocess.run([os.path.join(args.venv, "bin", "python"), "-c", "import mergekit.merge"], check=True,
                       env=dict(os.environ, HF_HUB_OFFLINE="1"))
        t_import = time.perf_counter() - t

        print()
        print(f"# codemerge ties vs mergekit {mk_version} (torch {torch_version}) ties: base + 3 checkpoints of "
              f"{size / 1e6:.0f} MB F32 ({params / 1e6:.1f}M params, {len(tensors)} tensors), weights "
              f"{','.join(f'{x:g}' for x in weights)}, {os.cpu_count()} cores")
        print(f"{'density':>7} {'mergekit s':>10} {'codemerge s':>11} {'ratio':>7} {'mergekit RSS':>12} "
              f"{'codemerge RSS':>13}  agreement (|mk-cm| <= 1e-6 (max|input| + |cm|))")
        for density, t_mk, t_cm, rss_mk, rss_cm, c, _, passed, _, _, _, _ in rows:
            print(f"{density:7g} {t_mk:10.2f} {t_cm:11.2f} {t_mk / t_cm:6.1f}x {rss_mk / 2**20:8.0f} MiB "
                  f"{rss_cm / 2**20:9.0f} MiB  {c['within']}/{c['total']} within "
                  f"({100 * c['within'] / c['total']:.6f}%), {c['differ']} differ: {'PASS' if passed else 'FAIL'}")
        print(f"upload of base + 3 checkpoints to codemerge (not in the ratio): {t_upload:.1f} s; "
              "RSS = peak resident memory (mergekit: the whole process, from wait4/GNU time; "
              "codemerge: the server during the merge)")
        print(f"mergekit's own start-up (python -c 'import mergekit.merge', part of its time above): "
              f"{t_import:.1f} s; 1-minute load average {load0:.1f} at the start, {load1:.1f} after the merges "
              "(a shared machine: ratios are more stable than absolute times)")
        for density, t_mk, _, _, _, c, examples, passed, t_cmp, t_again, cpu_mk, cpu_cm in rows:
            print(f"density {density:g}: of the {c['differ']} differing elements, {c['cut']} have a delta at an "
                  f"ambiguous trim cut, {c['near0']} an elected sum within rounding of 0, {c['both']} both, "
                  f"{c['unexplained']} unexplained ({c['ambiguous_cut']} (checkpoint, element) pairs sit at "
                  f"an ambiguous cut in all)")
            print(f"  vs an f64 numpy evaluation of the ties rule (lower index wins at the cut): codemerge "
                  f"{c['cm_vs_ref']} outside tolerance ({c['cm_vs_ref_unexpl']} unexplained), mergekit "
                  f"{c['mk_vs_ref']} ({c['mk_vs_ref_unexpl']} unexplained); comparison took {t_cmp:.0f} s")
            print(f"  CPU seconds (user + system, less sensitive to a loaded machine than wall time): mergekit "
                  f"{cpu_mk:.1f}, codemerge server {cpu_cm:.1f}, ratio {cpu_mk / max(cpu_cm, 1e-9):.1f}x")
            if t_again:
                print(f"  codemerge merge repeated (to a file): {' '.join(f'{x:.2f}' for x in t_again)} s, "
                      f"best {t_mk / min(t_again):.1f}x mergekit")
            for ex in examples:
                print("  unexplained:", ex)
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
    sys.exit(main())
