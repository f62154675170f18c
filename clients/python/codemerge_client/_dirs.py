"""Checkpoint directories as ``save_pretrained`` writes them (shards, their index, config and
tokenizer files), on the client's side; the same rules as the CLI (README, "Hugging Face
checkpoint directories"):

- up: every regular, non-hidden file at the top of the directory; ``*.safetensors`` files are
  ``checkpoint`` parts (in name order), the others ``file`` parts of at most 64 MiB each;
- down: a merge streamed into shards of at most ``shard_size`` bytes of tensor data (a larger
  tensor alone), named and indexed as ``save_pretrained`` names them, each with the merged
  file's ``__metadata__``, all written into ``DEST.partial`` and renamed to ``DEST`` once
  complete (``partial_dir``), so a merge that fails leaves no directory that looks whole;
  ``DEST`` may be an empty directory, a non-empty one is an ``OSError`` before anything is
  sent. No I/O of the network here: chunks in, files out.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import shutil
import stat
from typing import Any, Dict, Iterator, List, Tuple

from . import _stream

#: The server's limit for a file beside the checkpoint (``src/codebook/ingest/files.rs``).
MAX_SIDE_FILE_BYTES = 64 << 20
INDEX_NAME = "model.safetensors.index.json"


def is_dir(path: Any) -> bool:
    return isinstance(path, (str, os.PathLike)) and os.path.isdir(path)


def dir_files(path: Any) -> List[Tuple[str, str, str]]:
    """(part, file name, path) of each file a checkpoint directory is sent as; OSError for a
    directory without a safetensors file or with a side file over the limit."""
    path = os.fspath(path)
    shards, side = [], []
    for name in sorted(os.listdir(path)):
        full = os.path.join(path, name)
        st = os.stat(full)
        if name.startswith(".") or not stat.S_ISREG(st.st_mode):
            continue
        if name.endswith(".safetensors"):
            shards.append(("checkpoint", name, full))
        elif st.st_size > MAX_SIDE_FILE_BYTES:
            raise OSError(errno.EFBIG, f"files beside the checkpoint may be at most {MAX_SIDE_FILE_BYTES} bytes (only .safetensors files may be larger); move it out of the directory", full)
        else:
            side.append(("file", name, full))
    if not shards:
        raise OSError(errno.ENOENT, "the directory holds no .safetensors file", path)
    return shards + side


def parse_size(size: Any) -> int:
    """Bytes of ``5GB``, ``500MB``, ``2GiB`` or an int, as ``save_pretrained``'s ``max_shard_size``."""
    if isinstance(size, int) and size > 0:
        return size
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([KMG]i?B|B)?\s*", str(size), re.IGNORECASE)
    units = {"B": 1, "KB": 10**3, "MB": 10**6, "GB": 10**9, "KIB": 1 << 10, "MIB": 1 << 20, "GIB": 1 << 30}
    if not m or float(m.group(1)) <= 0:
        raise ValueError(f"shard_size must be a size such as 5GB, 500MB or 2GiB, got {size!r}")
    return int(float(m.group(1)) * units[(m.group(2) or "B").upper()])


def shard_plan(entries: List[Tuple[str, Dict[str, Any]]], max_bytes: int) -> List[List[Tuple[str, Dict[str, Any]]]]:
    """Runs of tensors in data order whose data stays within `max_bytes` (a larger one alone)."""
    shards: List[List[Tuple[str, Dict[str, Any]]]] = []
    size = 0
    for name, info in entries:
        n = info["data_offsets"][1] - info["data_offsets"][0]
        if not shards or (shards[-1] and size + n > max_bytes):
            shards.append([])
            size = 0
        shards[-1].append((name, info))
        size += n
    return shards


def shard_name(i: int, n: int) -> str:
    return "model.safetensors" if n == 1 else f"model-{i + 1:05d}-of-{n:05d}.safetensors"


def _header(meta: Dict[str, Any], tensors: List[Tuple[str, Dict[str, Any]]]) -> bytes:
    """A shard's first bytes: the length and a JSON header padded to 8 bytes, as safetensors writes."""
    h: Dict[str, Any] = {"__metadata__": meta} if meta else {}
    at = 0
    for name, info in tensors:
        n = info["data_offsets"][1] - info["data_offsets"][0]
        h[name] = {"dtype": info["dtype"], "shape": info["shape"], "data_offsets": [at, at + n]}
        at += n
    raw = json.dumps(h, separators=(",", ":")).encode()
    raw += b" " * (-len(raw) % 8)
    return len(raw).to_bytes(8, "little") + raw


@contextlib.contextmanager
def partial_dir(dest: str) -> Iterator[str]:
    """Yields ``DEST.partial``, empty (a left-over of an interrupted run removed), to write a
    directory into; renamed to `dest` when the block ends normally, removed when it raises."""
    if os.path.lexists(dest) and not (os.path.isdir(dest) and not os.listdir(dest)):
        what = "a directory that is not empty" if os.path.isdir(dest) else "a file"
        raise FileExistsError(errno.EEXIST, f"{dest} is {what}; a merged directory is written only where nothing is: remove it or choose another", dest)
    partial = os.path.normpath(dest) + ".partial"
    if os.path.isdir(partial) and not os.path.islink(partial):
        shutil.rmtree(partial)
    elif os.path.lexists(partial):
        os.remove(partial)
    os.makedirs(partial)
    try:
        yield partial
        if os.path.isdir(dest):
            os.rmdir(dest)
        os.rename(partial, dest)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise


def write_sharded(chunks: Iterator[bytes], dest: str, max_bytes: int) -> int:
    """Writes the safetensors body arriving as `chunks` into directory `dest` as shards (and an
    index when there are several); returns the bytes written."""
    it = iter(chunks)
    buf = bytearray()
    while len(buf) < 8 or len(buf) < 8 + int.from_bytes(buf[:8], "little"):
        chunk = next(it, None)
        if chunk is None:
            raise _stream.FormatError("the merged file ended in its header")
        buf += chunk
    hl = int.from_bytes(buf[:8], "little")
    meta, entries = _stream.parse_header(bytes(buf[8 : 8 + hl]))
    rest = memoryview(bytes(buf[8 + hl :]))
    plan = shard_plan(entries, max_bytes)
    os.makedirs(dest, exist_ok=True)
    written, weight_map, total = 0, {}, 0
    for i, tensors in enumerate(plan):
        name = shard_name(i, len(plan))
        left = sum(t["data_offsets"][1] - t["data_offsets"][0] for _, t in tensors)
        total += left
        with open(os.path.join(dest, name), "wb") as f:
            head = _header(meta, tensors)
            f.write(head)
            written += len(head) + left
            while left:
                if not rest:
                    chunk = next(it, None)
                    if chunk is None:
                        raise _stream.FormatError("the merged file was cut off")
                    rest = memoryview(chunk)
                take = min(left, len(rest))
                f.write(rest[:take])
                rest, left = rest[take:], left - take
        weight_map.update({t: name for t, _ in tensors})
    if len(plan) > 1:
        index = json.dumps({"metadata": {"total_size": total}, "weight_map": dict(sorted(weight_map.items()))}, indent=2).encode()
        with open(os.path.join(dest, INDEX_NAME), "wb") as f:
            f.write(index)
        written += len(index)
    return written
