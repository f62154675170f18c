"""Reading a safetensors body as it arrives, into arrays allocated for it.

The header (its 8-byte length, then JSON) is parsed from the first bytes; each tensor's array is
then allocated and filled in file order from the chunks as they come, so a download costs the
tensors themselves plus one chunk, never the whole body beside them. Nothing here does I/O or
imports torch: the caller hands in the chunks and the allocator (numpy's here, torch's in
``_torch``).

Ties: ``safetensors.torch.save_model`` and the client's torch pushes send each tied tensor once
and record every name left out in ``__metadata__`` as ``{left_out_name: kept_name}``.
``restore_ties`` puts those names back, as the same array, so a state_dict comes back with the
names it was pushed with.
"""

from __future__ import annotations

import json
from typing import Any, Callable, Dict, Iterator, List, Mapping, Tuple

import numpy as np

#: safetensors' own bound on a header (it refuses larger ones).
MAX_HEADER_BYTES = 100_000_000

#: The safetensors dtypes numpy holds, as numpy dtypes (little-endian, as the format is).
NP_DTYPES = {
    "F64": "<f8", "F32": "<f4", "F16": "<f2", "I64": "<i8", "I32": "<i4", "I16": "<i2", "I8": "i1",
    "U64": "<u8", "U32": "<u4", "U16": "<u2", "U8": "u1", "BOOL": "?",
}

class FormatError(ValueError):
    """The body is not the safetensors file its header describes."""


#: One tensor's array and a writable byte view of its memory (what the body's bytes go into).
Allocated = Tuple[Any, memoryview]
#: allocate(name, dtype, shape) -> Allocated, for one header entry.
Allocator = Callable[[str, str, List[int]], Allocated]


def numpy_allocate(name: str, dtype: str, shape: List[int]) -> Allocated:
    dt = NP_DTYPES.get(dtype)
    if dt is None:
        raise ValueError(f"tensor `{name}` has dtype {dtype}, which numpy cannot hold; use torch")
    arr = np.empty(shape, dtype=dt)
    return arr, memoryview(arr.reshape(-1).view(np.uint8))


class _Chunks:
    """The body's chunks, consumed a byte range at a time; EOFError when it ends early."""

    def __init__(self, chunks: Iterator[bytes]) -> None:
        self._it = iter(chunks)
        self._cur = memoryview(b"")
        self._pos = 0

    def _more(self) -> bool:
        while self._pos >= len(self._cur):
            nxt = next(self._it, None)
            if nxt is None:
                return False
            self._cur, self._pos = memoryview(nxt), 0
        return True

    def fill(self, dest: memoryview) -> None:
        """Copies exactly len(dest) bytes into dest."""
        got = 0
        while got < len(dest):
            if not self._more():
                raise EOFError
            n = min(len(dest) - got, len(self._cur) - self._pos)
            dest[got : got + n] = self._cur[self._pos : self._pos + n]
            got += n
            self._pos += n

    def at_end(self) -> bool:
        return not self._more()


def _ints(v: Any) -> bool:
    return isinstance(v, list) and all(isinstance(x, int) and x >= 0 for x in v)


def parse_header(raw: bytes) -> Tuple[Dict[str, Any], List[Tuple[str, Dict[str, Any]]]]:
    """(``__metadata__``, [(name, info)] in file order) of a header's JSON, checked: offsets
    that tile the data area from 0 without gaps or overlaps, as safetensors requires."""
    try:
        header = json.loads(raw)
    except ValueError as e:
        raise FormatError(f"not a safetensors file: the header is not JSON ({e})") from None
    if not isinstance(header, dict):
        raise FormatError("not a safetensors file: the header is not a JSON object")
    meta = header.pop("__metadata__", None) or {}
    for name, info in header.items():
        ok = isinstance(info, dict) and isinstance(info.get("dtype"), str)
        ok = ok and _ints(info.get("shape")) and _ints(info.get("data_offsets")) and len(info["data_offsets"]) == 2
        if not ok:
            raise FormatError(f"not a safetensors file: tensor `{name}` has no dtype, shape and data_offsets")
    entries = sorted(header.items(), key=lambda kv: tuple(kv[1]["data_offsets"]))
    at = 0
    for name, info in entries:
        begin, end = info["data_offsets"]
        if begin != at or end < begin:
            raise FormatError(f"not a safetensors file: tensor `{name}` starts at {begin}, expected {at}")
        at = end
    return meta, entries


def read(chunks: Iterator[bytes], choose: Callable[[List[Tuple[str, Dict[str, Any]]]], Allocator]) -> Tuple[Dict[str, Any], Dict[str, str]]:
    """The tensors of a safetensors body, in file order, and its ``__metadata__``.

    `choose(entries)` sees the header's [(name, info)] before anything is allocated and
    returns the allocator for all of them (numpy, or torch for the dtypes numpy lacks). A body
    that ends early raises EOFError; one that is no safetensors file, is longer than its header
    says, or whose tensors' sizes differ from the header's offsets raises FormatError.
    """
    src = _Chunks(chunks)
    prefix = bytearray(8)
    src.fill(memoryview(prefix))
    header_bytes = int.from_bytes(prefix, "little")
    if header_bytes > MAX_HEADER_BYTES:
        raise FormatError(f"not a safetensors file: a header of {header_bytes} bytes")
    raw = bytearray(header_bytes)
    src.fill(memoryview(raw))
    meta, entries = parse_header(bytes(raw))
    allocate = choose(entries)
    out: Dict[str, Any] = {}
    for name, info in entries:
        arr, dest = allocate(name, info["dtype"], list(info["shape"]))
        begin, end = info["data_offsets"]
        if len(dest) != end - begin:
            raise FormatError(f"tensor `{name}`: {info['dtype']} {info['shape']} is {len(dest)} bytes, the header gives {end - begin}")
        src.fill(dest)
        out[name] = arr
    if not src.at_end():
        raise FormatError("the body is longer than its safetensors header says")
    return out, {str(k): str(v) for k, v in meta.items()}


def restore_ties(tensors: Dict[str, Any], meta: Mapping[str, str]) -> Dict[str, Any]:
    """`tensors` with every name `meta` records as tied (a key that is no tensor of the file,
    whose value is one) added as that same array."""
    ties = {k: v for k, v in meta.items() if k not in tensors and v in tensors}
    for left_out, kept in ties.items():
        tensors[left_out] = tensors[kept]
    return tensors
