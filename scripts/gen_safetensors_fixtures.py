#!/usr/bin/env python3
"""Writes small safetensors files made by the Python `safetensors` package (the format's
reference implementation) into tests/fixtures/safetensors/, plus expected.json listing each
file's tensors (name, dtype, shape, first values as the numbers they encode) and metadata.
tests/safetensors_fixtures.rs reads them with codemerge's StreamReader and checks every field.

Regenerate (from the repository root):
    pip install numpy safetensors   # if missing; tested with numpy 2.4, safetensors 0.8
    python3 scripts/gen_safetensors_fixtures.py

No torch: BF16 goes through safetensors.TensorSpec with bytes we build from float32 by
truncation of exactly representable values, so the expected values are exact.
"""

import json
import os

import numpy as np
import safetensors
from safetensors.numpy import save

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "fixtures", "safetensors")


def first_values(arr, n=4):
    flat = arr.reshape(-1)[:n]
    if arr.dtype == np.bool_:
        return [bool(v) for v in flat]
    if np.issubdtype(arr.dtype, np.integer):
        return [int(v) for v in flat]
    return [float(v) for v in flat]


def bf16_file(name_values, metadata):
    """Serialises float32 arrays whose values are exact in bf16 as BF16 tensors."""
    keep = []
    specs = {}
    expected = []
    for name, arr in name_values:
        arr = np.array(arr, dtype="<f4", order="C")  # keeps 0-d (ascontiguousarray would make it 1-d)
        bits = (arr.reshape(-1).view("<u4") >> 16).astype("<u2")  # flat: 0-d would give a scalar
        assert np.array_equal((bits.astype("<u4") << 16).view("<f4"), arr.reshape(-1)), "not exact in bf16"
        keep.append(bits)
        specs[name] = safetensors.TensorSpec(
            dtype="bfloat16", shape=list(arr.shape), data_ptr=bits.ctypes.data, data_len=bits.nbytes
        )
        expected.append({"name": name, "dtype": "BF16", "shape": list(arr.shape), "first": first_values(arr)})
    data = safetensors.serialize(specs, metadata=metadata)
    del keep
    return data, expected


def main():
    os.makedirs(OUT, exist_ok=True)
    files = {}

    rng = np.random.default_rng(7)
    mixed = {
        "layer.0.weight": rng.standard_normal((4, 3)).astype(np.float32),
        "layer.0.bias": np.array([0.5, -1.25, 3.0], dtype=np.float16),
        "step": np.array(12345678901, dtype=np.int64),  # scalar, shape []
        "mask": np.array([[True, False], [False, True]]),
        "empty": np.zeros((0, 3), dtype=np.float32),
        "counts": np.arange(6, dtype=np.int64).reshape(2, 3) - 2,
    }
    meta = {"format": "pt", "note": "made by scripts/gen_safetensors_fixtures.py \u00e9"}
    files["mixed.safetensors"] = (
        save(mixed, metadata=meta),
        meta,
        [
            {"name": k, "dtype": {"float32": "F32", "float16": "F16", "int64": "I64", "bool": "BOOL"}[str(v.dtype)],
             "shape": list(v.shape), "first": first_values(v)}
            for k, v in mixed.items()
        ],
    )

    plain = {"x": np.linspace(-1, 1, 5, dtype=np.float64)}
    files["no_metadata_f64.safetensors"] = (
        save(plain),
        None,
        [{"name": "x", "dtype": "F64", "shape": [5], "first": first_values(plain["x"])}],
    )

    bf_meta = {"dtype": "bf16"}
    data, expected = bf16_file(
        [("emb", np.array([[1.0, -2.0, 0.5], [3.25, 0.0, -0.125]], dtype=np.float32)),
         ("scale", np.array(1.5, dtype=np.float32))],
        bf_meta,
    )
    files["bf16.safetensors"] = (data, bf_meta, expected)

    listing = {}
    for fname, (data, metadata, tensors) in files.items():
        with open(os.path.join(OUT, fname), "wb") as f:
            f.write(data)
        listing[fname] = {"bytes": len(data), "metadata": metadata, "tensors": tensors}
    with open(os.path.join(OUT, "expected.json"), "w") as f:
        json.dump(listing, f, indent=1, sort_keys=True)
        f.write("\n")


if __name__ == "__main__":
    main()
