"""The client's torch side: state_dicts and modules going up, torch tensors coming down.

torch is imported only inside these functions, so the client runs without it; ``available()``
says whether it is there.

Tied weights (shared memory) go up once, as ``save_pretrained`` and ``safetensors.torch.
save_model`` write them: of the names that are the very same view of one storage (GPT-2's
``transformer.wte.weight`` and ``lm_head.weight``), the first in the state_dict's order is sent
and every other is recorded in the file's ``__metadata__`` as ``{other_name: first_name}``
(safetensors' own convention; ``format: pt`` is recorded too, for transformers' loaders). For
GPT-2 and Llama that keeps the embedding and leaves out ``lm_head.weight``, as ``save_pretrained``
does, so entries pushed from a state_dict and from a ``save_pretrained`` file have one schema.
Tensors that share memory without being the same view (slices of one buffer) go up as copies.
The merged file carries the first input's ``__metadata__``, so the ties come back with a merge:
the client's dict forms put the left-out names back as the same tensor, and ``merged_into``
also fills in the names the module itself ties (for entries pushed from ``save_pretrained``
files, which record no ties), so ``load_state_dict(strict=True)`` sees every key.
"""

from __future__ import annotations

import importlib.util
import sys
from collections import defaultdict
from typing import Any, Dict, List, Mapping, Tuple

import numpy as np

#: safetensors dtype -> name of the torch dtype (those this torch lacks are left out).
_TORCH_DTYPE_NAMES = {
    "F64": "float64", "F32": "float32", "F16": "float16", "BF16": "bfloat16",
    "I64": "int64", "I32": "int32", "I16": "int16", "I8": "int8",
    "U64": "uint64", "U32": "uint32", "U16": "uint16", "U8": "uint8", "BOOL": "bool",
    "F8_E4M3": "float8_e4m3fn", "F8_E5M2": "float8_e5m2", "F8_E8M0": "float8_e8m0fnu",
}


def available() -> bool:
    return "torch" in sys.modules or importlib.util.find_spec("torch") is not None


def is_module(x: Any) -> bool:
    """True for a torch ``nn.Module`` (without importing torch when nothing imported it)."""
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.nn.Module)


def is_tensor(x: Any) -> bool:
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def allocate(name: str, dtype: str, shape: List[int]) -> Tuple[Any, memoryview]:
    """An uninitialised torch tensor for one header entry and a writable view of its bytes."""
    import torch

    td = getattr(torch, _TORCH_DTYPE_NAMES.get(dtype, ""), None)
    if not isinstance(td, torch.dtype):
        raise ValueError(f"tensor `{name}` has dtype {dtype}, which this torch ({torch.__version__}) cannot hold")
    t = torch.empty(shape, dtype=td)
    if t.numel() == 0:
        return t, memoryview(bytearray(0))
    return t, memoryview(t.reshape(-1).view(torch.uint8).numpy())


def _view_key(t: Any) -> tuple:
    """What makes two tensors the same view: one storage, offset, shape, strides and dtype."""
    return (t.device, t.untyped_storage().data_ptr(), t.storage_offset(), tuple(t.shape), tuple(t.stride()), t.dtype)


def serialize(tensors: Mapping[str, Any]) -> bytes:
    """The safetensors bytes of a state_dict (torch tensors, numpy arrays allowed beside them),
    each tied tensor once with the ties in ``__metadata__`` (the module's docs)."""
    import safetensors.torch as stt
    import torch

    kept: Dict[str, Any] = {}
    meta: Dict[str, str] = {"format": "pt"}
    first_of: Dict[tuple, str] = {}
    for name, v in tensors.items():
        t = v.detach() if isinstance(v, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(v))
        key = _view_key(t) if t.numel() else None
        if key in first_of and name not in meta:
            meta[name] = first_of[key]
            continue
        if key is not None:
            first_of.setdefault(key, name)
        kept[name] = t
    # Different views of one storage (or a tie whose name is taken in the metadata) would make
    # safetensors refuse the file: those go up as copies of their own.
    users: Dict[tuple, int] = defaultdict(int)
    for t in kept.values():
        users[(t.device, t.untyped_storage().data_ptr())] += int(t.numel() > 0)
    out = {}
    for name, t in kept.items():
        shared = users[(t.device, t.untyped_storage().data_ptr())] > 1
        c = t.cpu().contiguous()
        out[name] = c.clone() if shared and c.data_ptr() == t.data_ptr() else c
    return stt.save(out, metadata=meta)


def fill_module_ties(state_dict: Dict[str, Any], module: Any) -> Dict[str, Any]:
    """`state_dict` with every name that `module` ties to one of its names (the same view of
    one storage in the module's own state_dict) added as that same tensor."""
    groups: Dict[tuple, List[str]] = defaultdict(list)
    for name, t in module.state_dict().items():
        if t.numel():
            groups[_view_key(t)].append(name)
    for names in groups.values():
        present = [n for n in names if n in state_dict]
        for n in names:
            if present and n not in state_dict:
                state_dict[n] = state_dict[present[0]]
    return state_dict
