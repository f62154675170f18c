#!/usr/bin/env python3
"""The Python client's peak memory when it downloads a checkpoint or a merge as torch tensors.

    python3 bench/client_memory.py [--mib 400] [--bin target/debug/codemerge] [--client DIR ...]
        [--call NAME ...]

Needs torch (the venv of scripts/venv.sh's venv_torch) and a built binary. Starts a server,
pushes two BF16 checkpoints of --mib MiB each (8 tensors), then, for each --client folder (the
folder holding a `codemerge_client` package; default this checkout's clients/python; pass an
older checkout's to compare), runs in a fresh subprocess each of
`checkpoint_state_dict`, `merged_state_dict` (linear, two inputs), `merged` and `merged_into`
(a module of the same tensors, allocated and resident before the call) and prints how
much its peak resident memory rose over the resident memory just before the call
(/proc/self/status VmHWM after the call minus VmRSS before: what the call held at its peak,
torch's allocations included, which tracemalloc does not see), as a multiple of the
checkpoint's size. The result is kept alive until VmHWM is read.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)

CALLS = ("checkpoint_state_dict", "merged_state_dict", "merged", "merged_into")

CHILD = r"""
import os, sys
sys.path.insert(0, sys.argv[1])
import torch  # noqa: F401
from codemerge_client import Client

def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return int(line.split()[1]) * 1024

c = Client(sys.argv[2], timeout=600)
call = sys.argv[3]
if call == "merged_into":  # a module of the checkpoint's names, its memory touched (resident)
    module = torch.nn.Module()
    for j in range(8):
        layer = torch.nn.Module()
        layer.weight = torch.nn.Parameter(torch.zeros(int(sys.argv[4]), dtype=torch.bfloat16), requires_grad=False)
        module.add_module(f"layer{j}", layer)
rss0 = status("VmRSS")
if call == "merged_into":
    c.merged_into("mem", module, strategy="explicit", seqs=[1, 2], weights=[0.5, 0.5], method="linear")
    out = module.state_dict()
elif call == "checkpoint_state_dict":
    out = c.checkpoint_state_dict("mem", 1)
elif call == "merged_state_dict":
    out = c.merged_state_dict("mem", strategy="explicit", seqs=[1, 2], weights=[0.5, 0.5], method="linear")
else:
    out = c.merged("mem", strategy="explicit", seqs=[1, 2], weights=[0.5, 0.5], method="linear")
hwm = status("VmHWM")
n = sum(t.numel() * t.element_size() for t in out.values())
print(hwm - rss0, n)
"""


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--mib", type=int, default=400)
    ap.add_argument("--bin", default=os.path.join(os.environ.get("CARGO_TARGET_DIR", os.path.join(ROOT, "target")), "debug", "codemerge"))
    ap.add_argument("--client", action="append", help="a folder holding a codemerge_client package")
    ap.add_argument("--call", action="append", choices=CALLS, help="the calls to measure (default: all)")
    args = ap.parse_args()
    clients = args.client or [os.path.join(ROOT, "clients", "python")]

    import torch

    sys.path.insert(0, os.path.join(ROOT, "clients", "python", "tests"))
    import test_client as tc  # the Server helper
    from codemerge_client import Client

    server = tc.Server(args.bin)
    try:
        c = Client(server.url, timeout=600)
        c.create_codebook("mem", fingerprint_dim=2)
        per_tensor = args.mib * (1 << 20) // 8 // 2  # BF16 elements per tensor
        for i in range(2):
            g = torch.Generator().manual_seed(i)
            sd = {f"layer{j}.weight": torch.randn(per_tensor, generator=g).to(torch.bfloat16) for j in range(8)}
            c.push("mem", sd, fingerprint=[1.0, float(i)])
            del sd
        model_bytes = args.mib << 20
        print(f"model: {model_bytes / (1 << 20):.0f} MiB BF16 (8 tensors); peak RSS rise of the call / model size")
        for client in clients:
            for call in args.call or CALLS:
                out = subprocess.run(
                    [sys.executable, "-c", CHILD, client, server.url, call, str(per_tensor)],
                    capture_output=True,
                    text=True,
                    check=False,
                )
                if out.returncode != 0:
                    print(f"  {client} {call}: failed: {out.stderr.strip().splitlines()[-1:]}")
                    continue
                rise, n = (int(x) for x in out.stdout.split())
                print(f"  {client} {call}: {rise / (1 << 20):.0f} MiB = {rise / model_bytes:.2f}x (got {n / (1 << 20):.0f} MiB of tensors)")
    finally:
        server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
