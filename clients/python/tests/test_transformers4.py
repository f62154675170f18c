#!/usr/bin/env python3
"""Merged sharded directories load with transformers 4.x too (the torch tests run 5.x):

    PYTHONPATH=DIR python3 clients/python/tests/test_transformers4.py [PATH_TO_CODEMERGE_BINARY]

DIR holds transformers 4.57 with the huggingface-hub and tokenizers it needs
(clients/python/requirements-transformers4.txt), installed beside the torch venv's 5.x by
scripts/venv.sh's `venv_transformers4`, which scripts/test.sh runs; the python is the torch
venv's. A tiny BF16 Llama and GPT-2 with tied embeddings are written by this transformers'
`save_pretrained` with small shards, pushed with the CLI, pulled byte for byte, merged into
sharded directories by the CLI and by the client, loaded with `from_pretrained` and run: every
tensor and the logits must equal those of the float64 numpy reference merge rounded once to
BF16 (test_torch.py's `sharded_checks`). The last line is `N passed, M failed`.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
import traceback

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import test_torch as tt  # noqa: E402  (sets the offline environment before transformers loads)

import transformers  # noqa: E402

tc = tt.tc


def main() -> int:
    binary = sys.argv[1] if len(sys.argv) > 1 else os.environ.get("CODEMERGE_BIN", os.path.join(tc.REPO_ROOT, "target", "debug", "codemerge"))
    if not transformers.__version__.startswith("4."):
        print(f"transformers {transformers.__version__} from {os.path.dirname(transformers.__file__)}: put the 4.57 install first on PYTHONPATH")
        print("0 passed, 1 failed")
        return 1
    if not os.path.exists(binary):
        print(f"no codemerge binary at {binary}; build it (cargo build) or pass its path")
        print("0 passed, 1 failed")
        return 1
    t0 = time.time()
    server = tc.Server(binary)
    try:
        c = tt.Client(server.url, timeout=60)
        tmp = tempfile.mkdtemp(prefix="cm-tf4-")
        for build in (tt.tiny_llama, tt.tiny_gpt2):
            print(f"== {build.__name__}: save_pretrained shards, merged, from_pretrained (transformers {transformers.__version__})")
            tt.sharded_checks(c, tmp, binary, build)
    except Exception:  # noqa: BLE001
        traceback.print_exc()
        tc.check("the test ran to its end", False)
    finally:
        server.stop()
    print(f"({time.time() - t0:.1f} s, transformers {transformers.__version__}, torch {tt.torch.__version__})")
    print(f"{tc.PASSED} passed, {tc.FAILED} failed")
    return 1 if tc.FAILED else 0


if __name__ == "__main__":
    sys.exit(main())
