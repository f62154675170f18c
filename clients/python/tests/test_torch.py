#!/usr/bin/env python3
"""Tests of the Python client's torch side against the real codemerge binary, with torch and
transformers for real (clients/python/requirements-torch.txt; `scripts/test.sh` runs this in the
venv it builds for them):

    python3 clients/python/tests/test_torch.py [PATH_TO_CODEMERGE_BINARY]

A small CNN (conv, batch norm with its int64 counter, linear), torchvision's ResNet-18 (random
init) and a tiny GPT-2 built from a
`transformers.GPT2Config` (random init, no download, BF16, tied embeddings) are pushed as
modules, state_dicts and `save_pretrained` files, merged, loaded back with `merged_into(...,
strict=True)` and run; `save_pretrained` directories with small shards of it and of a tiny
Llama are pushed with the CLI, merged into sharded directories and loaded by `from_pretrained`
(test_transformers4.py runs those through transformers 4.x). Merged values are checked against a float64 numpy reference computed
here from the pushed tensors and rounded once to the tensor's dtype from the definition of
round-to-nearest-even (not with torch's conversion). The last line is `N passed, M failed`.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
import traceback

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import test_client as tc  # noqa: E402  (Server, check, raises; the client on sys.path)

from codemerge_client import Client, safetensors_metadata  # noqa: E402

check = tc.check


# ------------------------------------------------------------------------------------------------
# References


def f64(t: torch.Tensor) -> np.ndarray:
    """A tensor's values in float64 (exact for every float dtype torch has)."""
    return t.detach().to(torch.float64).numpy()


def round_bf16(x: np.ndarray) -> torch.Tensor:
    """float64 values rounded once to the nearest bfloat16 (ties to even), from the definition:
    8 significant bits. Normal range only (the weights here are far from bf16's subnormals)."""
    m, e = np.frexp(x)  # x = m * 2**e, 0.5 <= |m| < 1
    r = np.ldexp(np.rint(np.ldexp(m, 8)), e - 8)  # np.rint rounds half to even
    return torch.from_numpy(r.astype(np.float32)).to(torch.bfloat16)  # exact: r is a bf16 value


def linear_ref(sds, weights, name: str) -> torch.Tensor:
    """sum_i w_i x_i in float64, rounded once to the inputs' dtype; non-float tensors are copied
    from the first input."""
    first = sds[0][name]
    if not first.is_floating_point():
        return first
    acc = sum(w * f64(sd[name]) for w, sd in zip(weights, sds))
    if first.dtype == torch.bfloat16:
        return round_bf16(acc)
    return torch.from_numpy(acc.astype(np.dtype(str(first.dtype).replace("torch.", ""))))


def same_bits(a: torch.Tensor, b: torch.Tensor) -> bool:
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    if a.dtype.is_floating_point:
        width = {1: torch.uint8, 2: torch.int16, 4: torch.int32, 8: torch.int64}[a.element_size()]
        return torch.equal(a.contiguous().view(width), b.contiguous().view(width))
    return torch.equal(a, b)


def header_of(buf) -> dict:
    n = int.from_bytes(bytes(buf[:8]), "little")
    return json.loads(bytes(buf[8 : 8 + n]))


# ------------------------------------------------------------------------------------------------
# Models


class SmallCNN(torch.nn.Module):
    """Conv, batch norm (running stats and an int64 counter as buffers), pooling, linear."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 8, 3, padding=1)
        self.bn = torch.nn.BatchNorm2d(8)
        self.head = torch.nn.Linear(8, 5)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = torch.relu(self.bn(self.conv(x)))
        return self.head(x.mean(dim=(2, 3)))


def trained_cnn(seed: int) -> SmallCNN:
    """A CNN with random weights and batch-norm statistics that moved (one training-mode pass)."""
    torch.manual_seed(seed)
    m = SmallCNN()
    m.train()
    with torch.no_grad():
        m(torch.randn(4, 3, 8, 8))
    return m.eval()


def tiny_gpt2(seed: int):
    import transformers

    cfg = transformers.GPT2Config(
        vocab_size=96, n_positions=32, n_embd=32, n_layer=2, n_head=2, tie_word_embeddings=True,
        bos_token_id=0, eos_token_id=0,
    )
    torch.manual_seed(seed)
    return transformers.GPT2LMHeadModel(cfg).to(torch.bfloat16).eval()


def tiny_llama(seed: int):
    """A two-layer Llama (grouped-query attention, RMSNorm, SwiGLU, rotary positions) in BF16
    with tied embeddings, random init, no download."""
    import transformers

    cfg = transformers.LlamaConfig(
        vocab_size=96, hidden_size=32, intermediate_size=64, num_hidden_layers=2,
        num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=32,
        tie_word_embeddings=True, bos_token_id=0, eos_token_id=0,
    )
    torch.manual_seed(seed)
    return transformers.LlamaForCausalLM(cfg).to(torch.bfloat16).eval()


# ------------------------------------------------------------------------------------------------
# Checks


def dtype_checks(c: Client) -> None:
    """BF16 and int tensors in a plain state_dict: what comes back, bit for bit."""
    torch.manual_seed(0)
    c.create_codebook("t-torch", fingerprint_dim=2)
    sds = [
        {"w": torch.randn(4, 3), "h": torch.randn(6).to(torch.bfloat16), "steps": torch.tensor([i], dtype=torch.int64)}
        for i in range(2)
    ]
    for i, sd in enumerate(sds):
        c.push("t-torch", sd, fingerprint=torch.tensor([float(i), 1.0]))
    back = c.checkpoint_state_dict("t-torch", 1)
    check("bf16 round trip (checkpoint_state_dict)", all(same_bits(back[k], sds[0][k]) for k in sds[0]))
    auto = c.checkpoint("t-torch", 1)
    check(
        "checkpoint() of a file with BF16 gives torch tensors, bit for bit",
        all(isinstance(v, torch.Tensor) for v in auto.values()) and all(same_bits(auto[k], sds[0][k]) for k in sds[0]),
        str({k: type(v).__name__ for k, v in auto.items()}),
    )
    w = [0.25, 0.75]
    m = c.merged_state_dict("t-torch", strategy="explicit", seqs=[1, 2], weights=w, method="linear")
    check("linear merge of an F32 tensor = float64 reference rounded once", same_bits(m["w"], linear_ref(sds, w, "w")))
    check("linear merge of a BF16 tensor = float64 reference rounded once", same_bits(m["h"], linear_ref(sds, w, "h")))
    check("int tensor copied from the first", same_bits(m["steps"], sds[0]["steps"]))
    auto = c.merged("t-torch", strategy="explicit", seqs=[1, 2], weights=w, method="linear")
    check("merged() with BF16 inside gives torch tensors", all(isinstance(v, torch.Tensor) for v in auto.values()) and same_bits(auto["h"], m["h"]))
    f32 = {"w": torch.randn(2, 2)}
    c.create_codebook("t-torch-f32", fingerprint_dim=2)
    c.push("t-torch-f32", f32, fingerprint=[1.0, 0.0])
    got = c.checkpoint("t-torch-f32", 1)
    check("checkpoint() of an all-F32 file stays numpy", isinstance(got["w"], np.ndarray) and np.array_equal(got["w"], f32["w"].numpy()))
    c.delete_codebook("t-torch-f32")
    c.delete_codebook("t-torch")


def cnn_checks(c: Client) -> None:
    """A torchvision-free CNN pushed as modules, merged, loaded strictly into a fresh one, run."""
    models = [trained_cnn(s) for s in (1, 2, 3)]
    sds = [{k: v.clone() for k, v in m.state_dict().items()} for m in models]
    c.create_codebook("t-cnn", fingerprint_dim=3)
    for i, m in enumerate(models):
        c.push("t-cnn", m, fingerprint=np.eye(3)[i])
    c.put_base("t-cnn", trained_cnn(0))
    check("the base came back as numpy (all F32 and I64)", isinstance(c.base("t-cnn")["conv.weight"], np.ndarray))
    w = [0.5, 0.3, 0.2]
    fresh = trained_cnn(9)
    res = c.merged_into("t-cnn", fresh, strategy="explicit", seqs=[1, 2, 3], weights=w, method="linear")
    check("merged_into(strict=True) of a CNN: no missing or unexpected keys", not res.missing_keys and not res.unexpected_keys, str(res))
    loaded = fresh.state_dict()
    bad = [k for k in sds[0] if not same_bits(loaded[k], linear_ref(sds, w, k))]
    check("every CNN tensor = float64 reference (F32 rounded once; num_batches_tracked copied)", not bad, str(bad))
    x = torch.randn(2, 3, 8, 8)
    ref_model = SmallCNN().eval()
    ref_model.load_state_dict({k: linear_ref(sds, w, k) for k in sds[0]})
    with torch.no_grad():
        y, y_ref = fresh(x), ref_model(x)
    check("the merged CNN runs: same logits as the reference weights", y.shape == (2, 5) and torch.equal(y, y_ref))
    c.delete_codebook("t-cnn")


def trained_resnet18(seed: int):
    """torchvision's ResNet-18 (random init, no download) whose batch-norm statistics moved in
    1 + seed % 3 training-mode passes, so running means, variances and counters differ between
    seeds."""
    import torchvision

    torch.manual_seed(seed)
    m = torchvision.models.resnet18(weights=None)
    m.train()
    with torch.no_grad():
        for _ in range(1 + seed % 3):
            m(torch.randn(2, 3, 32, 32))
    return m.eval()


def resnet_checks(c: Client, tmp: str) -> None:
    """torchvision's ResNet-18 (F32 weights, running stats, int64 num_batches_tracked): pushed
    as a safetensors file, a state_dict and a module, pulled byte for byte, merged, loaded with
    load_state_dict(strict=True) and run, against the float64 reference of the merge."""
    from safetensors.torch import save_file

    models = [trained_resnet18(s) for s in (31, 32, 33)]
    sds = [{k: v.clone() for k, v in m.state_dict().items()} for m in models]
    counters = [k for k, v in sds[0].items() if v.dtype == torch.int64]
    check("ResNet-18 has its 20 int64 num_batches_tracked buffers", len(counters) == 20 and all(k.endswith("num_batches_tracked") for k in counters), str(counters[:3]))
    c.create_codebook("t-resnet", fingerprint_dim=3)
    path = os.path.join(tmp, "resnet-1.safetensors")
    save_file(sds[0], path, metadata={"format": "pt"})
    c.push("t-resnet", path, fingerprint=[1.0, 0, 0])
    c.push("t-resnet", models[1].state_dict(), fingerprint=[0, 1.0, 0])
    c.push("t-resnet", models[2], fingerprint=[0, 0, 1.0])
    with open(path, "rb") as f:
        check("the pushed ResNet-18 file comes back byte for byte", bytes(c.checkpoint_bytes("t-resnet", 1)) == f.read())
    for seq in (2, 3):
        back = c.checkpoint_state_dict("t-resnet", seq)
        check(f"ResNet-18 entry {seq} comes back bit for bit", set(back) == set(sds[0]) and all(same_bits(back[k], sds[seq - 1][k]) for k in sds[0]))

    w = [0.5, 0.3, 0.2]
    fresh = trained_resnet18(99)
    res = c.merged_into("t-resnet", fresh, strategy="explicit", seqs=[1, 2, 3], weights=w, method="linear")
    check("merged_into(strict=True) of a ResNet-18: no missing or unexpected keys", not res.missing_keys and not res.unexpected_keys, str(res))
    loaded = fresh.state_dict()
    bad = [k for k in sds[0] if not same_bits(loaded[k], linear_ref(sds, w, k))]
    check("every ResNet-18 tensor = the float64 reference rounded once to F32; counters copied from the first", not bad, str(bad[:5]))
    check(
        "the counters are the first input's (they differ between the inputs)",
        all(int(loaded[k]) == int(sds[0][k]) for k in counters) and len({int(sd[counters[0]]) for sd in sds}) == 3,
        str([int(sd[counters[0]]) for sd in sds]),
    )
    ref = trained_resnet18(98)
    ref.load_state_dict({k: linear_ref(sds, w, k) for k in sds[0]}, strict=True)
    x = torch.randn(2, 3, 32, 32)
    with torch.no_grad():
        y, y_ref = fresh(x), ref(x)
    check("the merged ResNet-18 runs with the reference's logits", y.shape == (2, 1000) and bool(torch.isfinite(y).all()) and torch.equal(y, y_ref))
    c.delete_codebook("t-resnet")


def gpt2_checks(c: Client, tmp: str) -> None:
    """A BF16 GPT-2 with tied embeddings: pushes of modules, state_dicts and save_pretrained
    files share one schema; merges come back tied, strict, equal to the reference, and run."""
    models = [tiny_gpt2(s) for s in (11, 12, 13)]
    check("the test's GPT-2 is tied", models[0].lm_head.weight.data_ptr() == models[0].transformer.wte.weight.data_ptr())
    sds = [{k: v.clone() for k, v in m.state_dict().items()} for m in models]
    c.create_codebook("t-gpt2", fingerprint_dim=4)
    c.push("t-gpt2", models[0], fingerprint=[1.0, 0, 0, 0])  # a module
    c.push("t-gpt2", models[1].state_dict(), fingerprint=[0, 1.0, 0, 0])  # a state_dict with shared tensors
    models[2].save_pretrained(os.path.join(tmp, "gpt2-3"))  # a save_pretrained file (no ties recorded)
    c.push("t-gpt2", os.path.join(tmp, "gpt2-3", "model.safetensors"), fingerprint=[0, 0, 1.0, 0])

    raw = c.checkpoint_bytes("t-gpt2", 1)
    header = header_of(raw)
    meta = safetensors_metadata(raw)
    check(
        "a tied module goes up once: no lm_head.weight, the tie and format: pt in __metadata__",
        "lm_head.weight" not in header and "transformer.wte.weight" in header
        and meta.get("lm_head.weight") == "transformer.wte.weight" and meta.get("format") == "pt",
        str(meta),
    )
    back = c.checkpoint("t-gpt2", 1)
    check("checkpoint() of a BF16 GPT-2: torch.bfloat16, bit for bit what was pushed", all(same_bits(back[k], sds[0][k]) for k in sds[0]) and back["transformer.h.0.attn.c_attn.weight"].dtype == torch.bfloat16)
    check("the left-out name comes back as the same tensor", back["lm_head.weight"] is back["transformer.wte.weight"] and set(back) == set(sds[0]))

    c.put_base("t-gpt2", tiny_gpt2(10))
    base = c.base("t-gpt2")
    check("put_base of a tied module, base() gives torch tensors with the tie", base["lm_head.weight"] is base["transformer.wte.weight"] and set(base) == set(sds[0]))

    w = [0.5, 0.3, 0.2]
    for order, label in (([1, 2, 3], "first input a pushed module (tie in metadata)"), ([3, 1, 2], "first input a save_pretrained file (tie from the module)")):
        wo = [w[s - 1] for s in order]
        fresh = tiny_gpt2(99)
        res = c.merged_into("t-gpt2", fresh, strategy="explicit", seqs=order, weights=wo, method="linear")
        check(f"merged_into(strict=True), {label}: no missing or unexpected keys", not res.missing_keys and not res.unexpected_keys, str(res))
        check(f"ties kept ({label}): lm_head.weight and wte share storage", fresh.lm_head.weight.data_ptr() == fresh.transformer.wte.weight.data_ptr())
        ordered = [sds[s - 1] for s in order]
        loaded = fresh.state_dict()
        bad = [k for k in sds[0] if not same_bits(loaded[k], linear_ref(ordered, wo, k))]
        check(f"every GPT-2 tensor = float64 reference rounded once to BF16 ({label})", not bad, str(bad[:5]))

    ids = torch.tensor([[1, 5, 9, 2, 7]])
    ref_model = tiny_gpt2(98)
    ref_model.load_state_dict({k: linear_ref(sds, w, k) for k in sds[0]})
    fresh = tiny_gpt2(97)
    c.merged_into("t-gpt2", fresh, strategy="explicit", seqs=[1, 2, 3], weights=w, method="linear")
    with torch.no_grad():
        logits, logits_ref = fresh(ids).logits, ref_model(ids).logits
    check("the merged GPT-2 runs: logits as with the reference weights", logits.shape == (1, 5, 96) and bool(torch.isfinite(logits).all()) and torch.equal(logits, logits_ref))

    sd = c.merged_state_dict("t-gpt2", strategy="explicit", seqs=[1, 2, 3], weights=w, method="linear")
    check("merged_state_dict puts the tie back as the same tensor", sd["lm_head.weight"] is sd["transformer.wte.weight"])
    res = c.merged_into("t-gpt2", tiny_gpt2(96), k=3)  # the codebook's default method and selection
    check("a default merge of the GPT-2 loads strictly too", not res.missing_keys and not res.unexpected_keys, str(res))
    sp = c.merged_state_dict("t-gpt2", strategy="explicit", seqs=[3, 1], weights=[1, 1], method="linear")
    check(
        "merged_state_dict of a merge whose first input is a save_pretrained file has no tie to put back",
        "lm_head.weight" not in sp and "transformer.wte.weight" in sp,
    )
    try:
        c.merged_into("t-gpt2", sd, k=3)
        check("merged_into of a dict is a TypeError", False, "no exception")
    except TypeError as e:
        check("merged_into of a dict is a TypeError", "nn.Module" in str(e), str(e))
    c.delete_codebook("t-gpt2")


def shared_view_checks(c: Client) -> None:
    """Tensors that share memory without being the same view (slices of one buffer) go up as
    copies of their own; equal views of it as ties."""
    buf = torch.arange(12, dtype=torch.float32)
    sd = {"a": buf[:6].view(2, 3), "b": buf[6:], "c": buf[:6].view(2, 3), "d": buf}
    c.create_codebook("t-views", fingerprint_dim=1)
    c.push("t-views", sd, fingerprint=[1.0])
    raw = c.checkpoint_bytes("t-views", 1)
    names = sorted(k for k in header_of(raw) if k != "__metadata__")
    check("slices of one buffer: each sent, the repeated view as a tie", names == ["a", "b", "d"] and safetensors_metadata(raw).get("c") == "a", str(names))
    back = c.checkpoint_state_dict("t-views", 1)
    check("and they come back with their values", all(torch.equal(back[k], sd[k]) for k in sd) and back["c"] is back["a"])
    c.delete_codebook("t-views")


def codemerge_cli(binary: str, url: str, *args: str) -> str:
    """Runs `codemerge ARGS` against `url`; its stdout (a failure is a failed check)."""
    import subprocess

    env = dict(os.environ, CODEMERGE_URL=url, NO_PROXY="*")
    env.pop("CODEMERGE_TOKEN", None)
    out = subprocess.run([binary, *args], env=env, capture_output=True, text=True)
    check(f"codemerge {' '.join(args[:2])} ... exits 0", out.returncode == 0, out.stderr[-500:])
    return out.stdout


def same_files(a: str, b: str, names) -> bool:
    def read(d, n):
        with open(os.path.join(d, n), "rb") as f:
            return f.read()

    return all(read(a, n) == read(b, n) for n in names)


def sharded_checks(c: Client, tmp: str, binary: str, build=None) -> None:
    """save_pretrained directories with small shards (a BF16 model with tied embeddings, by
    default the tiny GPT-2) go up with the CLI as one entry each, come back file for file, and a
    merge written as a sharded directory, by the CLI and by the client, loads with
    from_pretrained and runs with the reference weights."""
    import transformers

    build = build or tiny_gpt2
    models = [build(s) for s in (21, 22, 23)]
    kind = type(models[0]).__name__
    sds = [{k: v.clone() for k, v in m.state_dict().items()} for m in models]
    book = f"t-hf-{kind.lower()}"
    dirs = []
    for i, m in enumerate(models):
        d = os.path.join(tmp, f"{book}-{i}")
        m.save_pretrained(d, max_shard_size="20KB")
        dirs.append(d)
    files = sorted(os.listdir(dirs[0]))
    shards = [f for f in files if f.endswith(".safetensors")]
    check(f"save_pretrained wrote several shards and an index ({kind}, transformers {transformers.__version__})", len(shards) > 1 and "model.safetensors.index.json" in files, str(files))
    c.create_codebook(book, fingerprint_dim=4)
    for i, d in enumerate(dirs):
        fp = ",".join("1" if j == i else "0" for j in range(4))
        codemerge_cli(binary, c.url, "push", book, d, "--fingerprint", fp)
    pulled = os.path.join(tmp, f"{book}-pulled")
    codemerge_cli(binary, c.url, "pull", book, "2", "-o", pulled + "/")
    check(f"pull gives back every file of the {kind} directory byte for byte", sorted(os.listdir(pulled)) == files and same_files(pulled, dirs[1], files), str(sorted(os.listdir(pulled))))

    w = [0.5, 0.3, 0.2]
    by_cli = os.path.join(tmp, f"{book}-merged")
    codemerge_cli(binary, c.url, "merge", book, "--strategy", "explicit", "--seqs", "1,2,3", "--weights", "0.5,0.3,0.2", "--method", "linear", "-o", by_cli, "--shard-size", "20KB")
    by_client = os.path.join(tmp, f"{book}-merged-client")
    c.merged_to_dir(book, by_client, shard_size="20KB", strategy="explicit", seqs=[1, 2, 3], weights=w, method="linear")
    ref_model = build(98)
    ref_model.load_state_dict({k: linear_ref(sds, w, k) for k in sds[0]})
    ids = torch.tensor([[1, 5, 9, 2, 7]])
    with torch.no_grad():
        logits_ref = ref_model(ids).logits
    for merged, by in ((by_cli, "codemerge merge -o DIR"), (by_client, "client.merged_to_dir")):
        out_files = sorted(os.listdir(merged))
        check(f"{by} ({kind}): shards, an index, the first entry's config", "model.safetensors.index.json" in out_files and sum(f.endswith(".safetensors") for f in out_files) > 1 and "config.json" in out_files, str(out_files))
        check(f"{by} ({kind}): its config is the first entry's, byte for byte", same_files(merged, dirs[0], ["config.json"]))
        loaded = type(models[0]).from_pretrained(merged, dtype=torch.bfloat16).eval()
        got = loaded.state_dict()
        bad = [k for k in sds[0] if not same_bits(got[k], linear_ref(sds, w, k))]
        check(f"from_pretrained of {by} ({kind}): every tensor = the float64 reference rounded to BF16", not bad and set(got) == set(sds[0]), str(bad[:5]))
        check(f"from_pretrained of {by} ({kind}) ties the output embeddings to the input's again", loaded.get_output_embeddings().weight.data_ptr() == loaded.get_input_embeddings().weight.data_ptr())
        with torch.no_grad():
            logits = loaded(ids).logits
        check(f"the loaded merge ({by}, {kind}) runs with the reference's logits", logits.shape == (1, 5, 96) and bool(torch.isfinite(logits).all()) and torch.equal(logits, logits_ref))
    c.delete_codebook(book)


def run(url: str, binary: str) -> None:
    c = Client(url, timeout=60)
    tmp = tempfile.mkdtemp(prefix="cm-torch-")
    print("== torch dtypes")
    dtype_checks(c)
    print("== a small CNN")
    cnn_checks(c)
    print("== torchvision's ResNet-18")
    resnet_checks(c, tmp)
    print("== a tiny GPT-2 in BF16 with tied embeddings")
    gpt2_checks(c, tmp)
    print("== tensors sharing memory")
    shared_view_checks(c)
    print("== save_pretrained directories with shards, through the CLI")
    sharded_checks(c, tmp, binary)
    sharded_checks(c, tmp, binary, tiny_llama)


def main() -> int:
    binary = sys.argv[1] if len(sys.argv) > 1 else os.environ.get("CODEMERGE_BIN", os.path.join(tc.REPO_ROOT, "target", "debug", "codemerge"))
    if not os.path.exists(binary):
        print(f"no codemerge binary at {binary}; build it (cargo build) or pass its path")
        print("0 passed, 1 failed")
        return 1
    t0 = time.time()
    server = tc.Server(binary)
    try:
        run(server.url, binary)
    except Exception:  # noqa: BLE001
        traceback.print_exc()
        check("the test ran to its end", False)
    finally:
        server.stop()
    print(f"({time.time() - t0:.1f} s, torch {torch.__version__})")
    print(f"{tc.PASSED} passed, {tc.FAILED} failed")
    return 1 if tc.FAILED else 0


if __name__ == "__main__":
    sys.exit(main())
