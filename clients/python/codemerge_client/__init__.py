"""A small, typed client for the codemerge server (the API is ``api/openapi.yaml``).

    from codemerge_client import Client
    c = Client("http://127.0.0.1:7070")
    c.create_codebook("run-1", preset="paper", feature_dim=64, fingerprint_dim=32)
    c.push("run-1", {"head.weight": w}, features=f)        # numpy arrays, a state_dict or a module
    teacher = c.merged("run-1", k=5)                      # dict[str, np.ndarray]
    c.merged_into("run-1", model, k=5)                    # straight into a torch module

Depends on numpy, safetensors and requests; torch (the ``torch`` extra) is used only when the
caller passes torch tensors or a module, asks for torch tensors back (``merged_state_dict``,
``checkpoint_state_dict``, ``merged_into``), or downloads a checkpoint holding a dtype numpy
lacks (below).

What comes back: ``merged``, ``checkpoint`` and ``base`` give numpy arrays when numpy holds
every dtype of the file, and torch tensors (all of them, so one dict has one kind) when the
file holds one that numpy lacks (BF16, F8_*) and torch is installed; without torch that is a
ValueError before the tensors are read. The ``*_state_dict`` forms always give torch tensors.
The dict forms put back the names a torch push left out as ties (``_torch``'s docs), as the
same array; the ``*_bytes`` and ``*_to_file`` forms are the file as stored.

Transfers:

- Up: the checkpoint is serialised once (``safetensors.numpy.save`` / ``safetensors.torch.save``,
  the one copy safetensors needs; or a safetensors file on disk, which is streamed from the
  file) and sent as a multipart body that references those bytes without copying them again.
- Up from torch: a state_dict or an ``nn.Module`` (its state_dict) with tied weights sends each
  tied tensor once and records the ties in ``__metadata__`` (``_torch``'s docs say which name
  is kept), as ``save_pretrained`` does; ``format: pt`` is recorded too.
- Down: ``merged_to_file`` / ``checkpoint_to_file`` stream to disk with ``iter_content``; the
  dict forms (``merged``, ``merged_state_dict``, ``merged_into``, ``checkpoint``, ``base``...)
  parse the safetensors header from the first bytes, allocate each tensor and copy the body
  into it as it arrives (``_stream``), so they hold the tensors plus one 1 MiB chunk, never the
  body beside them; ``*_bytes`` read the body into one buffer. A body shorter than its
  Content-Length (the server cut a failing merge short) raises ``CodemergeError``.

Retries: pushes always carry an idempotency ``key`` (a uuid4 unless given), so a push retried
after a connection error or a 5xx answer returns the first entry (200) instead of making a
second one. Reads, selections and merges, which change nothing, are retried the same way.

Checkpoint directories (``save_pretrained``'s: shards, index, config, tokenizer files) are
one entry: ``push`` and ``put_base`` take the directory's path, ``files`` and ``pull_files``
give its files back, ``merged_to_dir`` writes a merge as such a directory (``_dirs``).

Local files are a local matter: a checkpoint path is looked at and opened, and a download's
temporary file created, before the first request. A path that is missing, unreadable, or a
directory with no safetensors file raises ``OSError`` (``FileNotFoundError``,
``PermissionError``, ``IsADirectoryError`` for a download into a directory) at once, and a file that fails or shrinks while it is being sent raises ``OSError`` too: never
retried, never a ``CodemergeError``.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import stat
import time
import uuid
from dataclasses import dataclass
from typing import Any, BinaryIO, Dict, Iterator, List, Mapping, Optional, Sequence, Union

import numpy as np
import requests
import safetensors.numpy as _stnp

from . import _dirs, _stream, _torch

__all__ = ["Client", "CodemergeError", "MergedBytes", "load_numpy", "safetensors_metadata", "__version__"]
__version__ = "0.1.0"

#: A checkpoint as the client accepts it: a dict of numpy arrays, a torch state_dict or
#: ``nn.Module``, the bytes of a safetensors file, or the path of one.
Tensors = Union[Mapping[str, Any], "torch.nn.Module", bytes, bytearray, memoryview, str, "os.PathLike[str]"]
#: A fingerprint or feature vector: anything numpy turns into a 1-D float array.
Vector = Union[np.ndarray, Sequence[float]]

_RETRY_STATUS = {500, 502, 503, 504}


class CodemergeError(Exception):
    """An error answer of the server (``{"error": {"code", "message"}}``), or a transfer failure.

    ``status`` is the HTTP status (0 when no answer came, e.g. a connection that kept failing),
    ``code`` the server's stable snake_case code (``codebook_not_found``, ``schema_mismatch``,
    ...; ``connection_error`` / ``truncated_response`` for client-side failures) and ``message``
    the server's sentence.
    """

    def __init__(self, status: int, code: str, message: str) -> None:
        super().__init__(f"{status} {code}: {message}")
        self.status = status
        self.code = code
        self.message = message


@dataclass
class MergedBytes:
    """A merged checkpoint as raw safetensors bytes, with the selection the server used."""

    data: bytearray
    selected: List[int]
    weights: List[float]
    method: str


# ------------------------------------------------------------------------------------------------
# Serialisation helpers


def _is_torch_tensor(v: Any) -> bool:
    return _torch.is_tensor(v)


#: What a push or put_base sends as the checkpoint: bytes, or a safetensors file opened for it.
_Payload = Union[bytes, memoryview, BinaryIO]


@contextlib.contextmanager
def _checkpoint_parts(tensors: Tensors) -> Iterator[List[tuple]]:
    """The multipart parts (name, content type, payload, file name) of a checkpoint: one
    `checkpoint` part, or for a checkpoint directory (``save_pretrained``'s: shards, index,
    config and tokenizer files) one part per file (``_dirs``), every file opened here."""
    octet = "application/octet-stream"
    if not _dirs.is_dir(tensors):
        with _checkpoint(tensors) as data:
            yield [("checkpoint", octet, data, "checkpoint.safetensors")]
        return
    with contextlib.ExitStack() as stack:
        files = _dirs.dir_files(tensors)
        opened = [stack.enter_context(_open_file(full, "a checkpoint directory holds files")) for _, _, full in files]
        yield [(part, octet, f, name) for (part, name, _), f in zip(files, opened)]


@contextlib.contextmanager
def _checkpoint(tensors: Tensors) -> Iterator[_Payload]:
    """The checkpoint to send: the bytes of `tensors`, or, for a path, the file opened here,
    before the first attempt, and closed when the block ends. A path that is missing,
    unreadable or not a regular file raises OSError at once: a local error, never retried."""
    if not isinstance(tensors, (str, os.PathLike)):
        yield _serialize(tensors)
        return
    with _open_file(tensors, "push and put_base take one .safetensors file") as f:
        yield f


@contextlib.contextmanager
def _open_file(path: Union[str, "os.PathLike[str]"], takes: str) -> Iterator[BinaryIO]:
    """The regular file at `path`, open for reading; OSError at once otherwise (`takes` says
    what was expected)."""
    path = os.fspath(path)
    mode = os.stat(path).st_mode  # FileNotFoundError, PermissionError
    if stat.S_ISDIR(mode):
        raise IsADirectoryError(errno.EISDIR, f"Is a directory; {takes}", path)
    if not stat.S_ISREG(mode):
        raise OSError(errno.EINVAL, f"Not a regular file; {takes}", path)
    with open(path, "rb") as f:
        yield f


def _serialize(tensors: Tensors) -> Union[bytes, memoryview]:
    """Bytes of a safetensors file for `tensors` (anything but a path)."""
    if isinstance(tensors, (bytes, bytearray, memoryview)):
        return memoryview(tensors)
    if _torch.is_module(tensors):
        tensors = tensors.state_dict()  # type: ignore[union-attr]
    if not isinstance(tensors, Mapping):
        raise TypeError("tensors must be a dict of arrays, a torch state_dict or nn.Module, safetensors bytes or a path")
    if any(_is_torch_tensor(v) for v in tensors.values()):
        # safetensors.torch keeps bfloat16 and the other torch-only dtypes exactly; ties go once.
        return _torch.serialize(tensors)
    return _stnp.save({k: np.ascontiguousarray(v) for k, v in tensors.items()})


def _vector_bytes(v: Vector) -> bytes:
    """Little-endian float32 bytes of a 1-D vector (any shape is flattened)."""
    if _is_torch_tensor(v):
        v = v.detach().cpu().float().numpy()  # type: ignore[union-attr]
    return np.ascontiguousarray(np.asarray(v, dtype=np.float64).ravel(), dtype="<f4").tobytes()


class _MultipartBody:
    """A multipart/form-data body read from a list of segments without joining them.

    Segments are bytes-like objects or open files (streamed from their start). ``len()`` is
    exact, so requests sends a Content-Length. A fresh instance is made for each attempt of a
    retried request. A file that fails or ends early while it is read is kept in
    ``local_error``: requests reports it as a connection error, and ``Client._request`` raises
    it instead of retrying.
    """

    def __init__(self, segments: List[_Payload]) -> None:
        self._segments = segments
        self._lens = [
            len(s) if isinstance(s, (bytes, bytearray, memoryview)) else os.fstat(s.fileno()).st_size for s in segments
        ]
        self._len = sum(self._lens)
        self._i = 0
        self._off = 0
        self.local_error: Optional[OSError] = None

    def __len__(self) -> int:
        return self._len

    def __iter__(self) -> Iterator[bytes]:
        while True:
            chunk = self.read(1 << 20)
            if not chunk:
                return
            yield chunk

    def read(self, size: int = -1) -> bytes:
        if size is None or size < 0:
            size = self._len
        out = bytearray()
        while len(out) < size and self._i < len(self._segments):
            seg, seg_len = self._segments[self._i], self._lens[self._i]
            want = min(size - len(out), seg_len - self._off)
            if isinstance(seg, (bytes, bytearray, memoryview)):
                chunk = seg[self._off : self._off + want]
            else:
                chunk = self._read_file(seg, want, seg_len)
            out += chunk
            self._off += len(chunk)
            if self._off >= seg_len:
                self._i += 1
                self._off = 0
        return bytes(out)

    def _read_file(self, f: BinaryIO, want: int, size: int) -> bytes:
        try:
            if self._off == 0:
                f.seek(0)
            chunk = f.read(want)
            if want and not chunk:
                raise OSError(errno.EIO, f"the file ended after {self._off} of its {size} bytes while it was sent", f.name)
        except OSError as e:
            self.local_error = e
            raise
        return chunk


def _multipart(parts: List[tuple]) -> tuple:
    """(body segments, content type) for parts of (name, content type, payload[, file name])."""
    boundary = "codemerge-" + uuid.uuid4().hex
    segs: List[_Payload] = []
    for part in parts:
        name, ctype, payload = part[:3]
        filename = f'; filename="{part[3]}"' if len(part) > 3 else ""
        segs.append(
            (
                f"--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"{filename}\r\n"
                f"Content-Type: {ctype}\r\n\r\n"
            ).encode()
        )
        segs.append(payload)
        segs.append(b"\r\n")
    segs.append(f"--{boundary}--\r\n".encode())
    return segs, f"multipart/form-data; boundary={boundary}"


def _check_length(resp: requests.Response, got: int) -> None:
    want = resp.headers.get("Content-Length")
    if want is not None and int(want) != got:
        raise _truncated(resp, got)


def _truncated(resp: requests.Response, got: int, err: Any = None) -> CodemergeError:
    want = resp.headers.get("Content-Length", "?")
    return CodemergeError(
        resp.status_code,
        "truncated_response",
        f"the server sent {got} of {want} bytes; the merge or download failed part way "
        f"(see the server log){': ' + str(err) if err else ''}",
    )


def _read_all(resp: requests.Response) -> bytearray:
    """The whole body of a streamed response, read into one preallocated buffer (each network
    chunk is copied once, into place); a short body raises CodemergeError."""
    want = resp.headers.get("Content-Length")
    buf = bytearray(int(want)) if want is not None else bytearray()
    n = 0
    try:
        with resp:
            for chunk in resp.iter_content(chunk_size=1 << 20):
                if want is None:
                    buf += chunk
                else:
                    if n + len(chunk) > len(buf):
                        raise _truncated(resp, n + len(chunk))
                    buf[n : n + len(chunk)] = chunk
                n += len(chunk)
    except requests.RequestException as e:
        raise _truncated(resp, n, e) from e
    _check_length(resp, n)
    return buf


_NP_DTYPES = _stream.NP_DTYPES


def _read_tensors(resp: requests.Response, want: str) -> Dict[str, Any]:
    """The tensors of a streamed safetensors response, each allocated once and filled as the
    bytes arrive (``_stream``), with the ties its metadata records put back. `want` is
    ``"torch"`` or ``"auto"`` (numpy when it holds every dtype, else torch when installed)."""
    got = 0

    def chunks() -> Iterator[bytes]:
        nonlocal got
        try:
            for chunk in resp.iter_content(chunk_size=1 << 20):
                got += len(chunk)
                yield chunk
        except requests.RequestException as e:
            raise _truncated(resp, got, e) from e

    with resp:
        try:
            tensors, meta = _stream.read(chunks(), lambda entries: _allocator(entries, want))
        except EOFError:
            raise _truncated(resp, got) from None
        except _stream.FormatError as e:
            # A body cut short can look malformed (its header cut): a short body is the cause.
            for chunk in chunks():
                pass
            if str(got) != resp.headers.get("Content-Length", str(got)):
                raise _truncated(resp, got, e) from e
            raise
    _check_length(resp, got)
    return _stream.restore_ties(tensors, meta)


def _allocator(entries: List[tuple], want: str) -> _stream.Allocator:
    if want == "torch":
        return _torch.allocate
    lacking = [(n, i["dtype"]) for n, i in entries if i["dtype"] not in _NP_DTYPES]
    if not lacking:
        return _stream.numpy_allocate
    if _torch.available():
        return _torch.allocate
    name, dtype = lacking[0]
    raise ValueError(
        f"tensor `{name}` has dtype {dtype}, which numpy cannot hold; install torch "
        "(pip install 'codemerge-client[torch]') to get torch tensors, or download the bytes "
        "(merged_bytes, checkpoint_bytes, *_to_file)"
    )


def load_numpy(buf: Union[bytes, bytearray, memoryview]) -> Dict[str, np.ndarray]:
    """Numpy arrays of a safetensors buffer, as views into `buf` (no copy). BF16 and the
    other dtypes numpy lacks raise ValueError: load those with torch (``merged_state_dict``)."""
    mv = memoryview(buf)
    if len(mv) < 8:
        raise ValueError("not a safetensors file: shorter than 8 bytes")
    hlen = int.from_bytes(mv[:8], "little")
    header = json.loads(bytes(mv[8 : 8 + hlen]))
    start = 8 + hlen
    out: Dict[str, np.ndarray] = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        dt = _NP_DTYPES.get(info["dtype"])
        if dt is None:
            raise ValueError(f"tensor `{name}` has dtype {info['dtype']}, which numpy cannot hold; use torch")
        b, e = info["data_offsets"]
        arr = np.frombuffer(mv[start + b : start + e], dtype=dt)
        out[name] = arr.reshape(info["shape"])
    return out


def safetensors_metadata(buf: Union[bytes, bytearray, memoryview]) -> Dict[str, str]:
    """The ``__metadata__`` of a safetensors buffer (the merge's ``codemerge.*`` keys)."""
    mv = memoryview(buf)
    hlen = int.from_bytes(mv[:8], "little")
    return json.loads(bytes(mv[8 : 8 + hlen])).get("__metadata__", {}) or {}


def _selection_from_headers(resp: requests.Response) -> tuple:
    sel = resp.headers.get("X-Codemerge-Selected", "")
    w = resp.headers.get("X-Codemerge-Weights", "")
    selected = [int(s) for s in sel.split(",") if s]
    weights = [float(s) for s in w.split(",") if s]
    return selected, weights, resp.headers.get("X-Codemerge-Method", "")


# ------------------------------------------------------------------------------------------------
# The client


class Client:
    """A codemerge server at ``url`` (e.g. ``http://127.0.0.1:7070``).

    ``token`` is sent as ``Authorization: Bearer``. ``timeout`` is the connect and read timeout
    of each request in seconds. ``retries`` bounds how many times a retryable request (a push,
    a read, a selection or a merge) is tried again after a connection error or a 5xx answer,
    waiting ``backoff * 2**attempt`` seconds (capped at 10 s) between tries.
    """

    def __init__(
        self,
        url: str,
        token: Optional[str] = None,
        timeout: float = 60.0,
        retries: int = 4,
        backoff: float = 0.2,
        session: Optional[requests.Session] = None,
    ) -> None:
        self.url = url.rstrip("/")
        self.timeout = timeout
        self.retries = retries
        self.backoff = backoff
        self.session = session or requests.Session()
        if token:
            self.session.headers["Authorization"] = f"Bearer {token}"

    # -- transport ------------------------------------------------------------------------------

    def _cb(self, name: str, *rest: Union[str, int]) -> str:
        return "/v1/codebooks/" + "/".join([requests.utils.quote(name, safe="")] + [str(r) for r in rest])

    def _request(
        self,
        method: str,
        path: str,
        *,
        retry: bool = False,
        body_factory: Any = None,
        **kw: Any,
    ) -> requests.Response:
        """One request; raises CodemergeError on an error answer or after the last retry."""
        attempts = 1 + (self.retries if retry else 0)
        kw.setdefault("timeout", self.timeout)
        last: Optional[BaseException] = None
        for attempt in range(attempts):
            if attempt:
                time.sleep(min(10.0, self.backoff * 2 ** (attempt - 1)))
            if body_factory is not None:
                kw["data"] = body_factory()
            try:
                resp = self.session.request(method, self.url + path, **kw)
            except (requests.ConnectionError, requests.Timeout) as e:
                local = getattr(kw.get("data"), "local_error", None)
                if local is not None:
                    raise local from e
                last = e
                continue
            if resp.status_code in _RETRY_STATUS and attempt + 1 < attempts:
                resp.close()
                continue
            if resp.status_code >= 400:
                raise self._error(resp)
            return resp
        raise CodemergeError(0, "connection_error", f"{method} {path} failed after {attempts} attempt(s): {last}")

    @staticmethod
    def _error(resp: requests.Response) -> CodemergeError:
        try:
            err = resp.json()["error"]
            return CodemergeError(resp.status_code, str(err["code"]), str(err["message"]))
        except Exception:
            return CodemergeError(resp.status_code, "http_error", resp.text[:500] or resp.reason or "")

    def _json(self, method: str, path: str, *, retry: bool = False, **kw: Any) -> Any:
        resp = self._request(method, path, retry=retry, **kw)
        return resp.json() if resp.content else None

    # -- health ---------------------------------------------------------------------------------

    def health(self) -> bool:
        """True when ``/healthz`` answers ``ok``."""
        return self._request("GET", "/healthz", retry=True).text.strip() == "ok"

    def metrics(self) -> str:
        """The Prometheus text of ``/metrics``."""
        return self._request("GET", "/metrics", retry=True).text

    # -- codebooks ------------------------------------------------------------------------------

    def create_codebook(self, name: str, **config: Any) -> Dict[str, Any]:
        """Create codebook `name` (``PUT /v1/codebooks/{name}``); returns ``{name, config, stats}``.

        `config` holds the fields of ``CodebookConfigRequest``: ``preset`` (``paper`` or
        ``released``), ``fingerprint_dim``, ``feature_dim``, ``projection``, ``seed``,
        ``lambda_`` (or ``**{"lambda": ...}``), ``normalization``, ``center``, ``top_k``,
        ``weights``, ``method``, ``renormalize``, ``density``, ``scale``, ``capacity``,
        ``eviction``. The same configuration again is a no-op (200); another one raises
        ``CodemergeError(409, "config_conflict", ...)``.
        """
        if "lambda_" in config:
            config["lambda"] = config.pop("lambda_")
        return self._json("PUT", self._cb(name), retry=True, json=config)

    def codebook(self, name: str) -> Dict[str, Any]:
        """``{name, config, stats}`` of one codebook; ``stats`` holds ``entries``, ``logical_bytes``,
        ``stored_bytes``, ``base_bytes`` and ``last_upload_at`` (api/openapi.yaml)."""
        return self._json("GET", self._cb(name), retry=True)

    def list_codebooks(self) -> List[Dict[str, Any]]:
        """Every codebook (that the token may see), in name order."""
        return self._json("GET", "/v1/codebooks", retry=True)["codebooks"]

    def delete_codebook(self, name: str) -> None:
        """Delete a codebook with its entries and base (not retried: a repeat would answer 404)."""
        self._request("DELETE", self._cb(name))

    # -- base -----------------------------------------------------------------------------------

    def put_base(self, name: str, tensors: Tensors) -> Dict[str, Any]:
        """Store or replace the base checkpoint (the source model; needed by ``ties``);
        `tensors` as for ``push``, a checkpoint directory included."""
        if _dirs.is_dir(tensors):
            with _checkpoint_parts(tensors) as parts:
                segs, ctype = _multipart(parts)
                return self._json(
                    "PUT", self._cb(name, "base"), retry=True,
                    body_factory=lambda: _MultipartBody(segs), headers={"Content-Type": ctype},
                )
        with _checkpoint(tensors) as data:
            return self._json(
                "PUT",
                self._cb(name, "base"),
                retry=True,
                body_factory=lambda: _MultipartBody([data]),
                headers={"Content-Type": "application/octet-stream"},
            )

    def base(self, name: str) -> Dict[str, Any]:
        """The base checkpoint: numpy arrays, or torch tensors when it holds a dtype numpy
        lacks (the module's docs)."""
        return self._download_tensors("GET", self._cb(name, "base"), "auto")

    # -- entries --------------------------------------------------------------------------------

    def push(
        self,
        name: str,
        tensors: Tensors,
        fingerprint: Optional[Vector] = None,
        features: Optional[Vector] = None,
        metadata: Optional[Mapping[str, Any]] = None,
        parent: Optional[Union[int, str]] = None,
        key: Optional[str] = None,
    ) -> Dict[str, Any]:
        """Add an entry (``POST .../entries``); returns ``{seq, created_at, metadata,
        logical_bytes, stored_bytes, evicted}``.

        Exactly one of `fingerprint` (``fingerprint_dim`` numbers) or `features`
        (``feature_dim`` numbers; the server projects them) is required; both are sent as
        little-endian f32. `tensors` is a dict of numpy arrays, a torch state_dict or
        ``nn.Module`` (tied tensors sent once, the ties in ``__metadata__``: the module's docs),
        safetensors bytes, the path of a safetensors file, or the path of a checkpoint directory
        as ``save_pretrained`` writes it (its shards, index, config and tokenizer files: one
        entry, given back by ``pull_files``). With `parent` (a seq or ``"base"``), `tensors`
        may hold only the changed tensors; the rest are inherited. `key` is the idempotency
        key (a uuid4 when not given): the push is retried with it on connection errors and 5xx
        answers, and the server answers a repeat with the first entry, so no retry duplicates
        an entry.
        """
        if (fingerprint is None) == (features is None):
            raise ValueError("pass exactly one of fingerprint= or features=")
        key = key or str(uuid.uuid4())
        parts: List[tuple] = []
        if fingerprint is not None:
            parts.append(("fingerprint", "application/octet-stream", _vector_bytes(fingerprint)))
        else:
            parts.append(("features", "application/octet-stream", _vector_bytes(features)))  # type: ignore[arg-type]
        if metadata is not None:
            parts.append(("metadata", "application/json", json.dumps(dict(metadata)).encode()))
        if parent is not None:
            parts.append(("parent", "text/plain", str(parent).encode()))
        parts.append(("key", "text/plain", key.encode()))
        with _checkpoint_parts(tensors) as checkpoint:
            segs, ctype = _multipart(parts + checkpoint)
            return self._json(
                "POST",
                self._cb(name, "entries"),
                retry=True,
                body_factory=lambda: _MultipartBody(segs),
                headers={"Content-Type": ctype},
            )

    def push_delta(
        self,
        name: str,
        tensors: Tensors,
        parent: Union[int, str],
        fingerprint: Optional[Vector] = None,
        features: Optional[Vector] = None,
        metadata: Optional[Mapping[str, Any]] = None,
        key: Optional[str] = None,
    ) -> Dict[str, Any]:
        """Push only the changed `tensors`; the others are inherited from `parent` (a seq or
        ``"base"``) and stored once. Otherwise as ``push``."""
        return self.push(name, tensors, fingerprint, features, metadata, parent=parent, key=key)

    def list_entries(self, name: str, after: int = 0, limit: int = 100) -> Iterator[Dict[str, Any]]:
        """Every entry with seq > `after`, seq ascending, fetched `limit` at a time (follows
        ``next``). Yields ``{seq, created_at, metadata, logical_bytes}``."""
        while True:
            page = self._json(
                "GET", self._cb(name, "entries"), retry=True, params={"after": after, "limit": limit}
            )
            yield from page["entries"]
            if page.get("next") is None:
                return
            after = int(page["next"])

    def entry(self, name: str, seq: int) -> Dict[str, Any]:
        """One entry's ``{seq, created_at, metadata, logical_bytes, pinned}``."""
        return self._json("GET", self._cb(name, "entries", seq), retry=True)

    def pin(self, name: str, seq: int, pinned: bool = True) -> Dict[str, Any]:
        """Pin an entry (eviction never takes it; ``delete_entry`` still does), or unpin it
        with ``pinned=False``; returns the entry. Setting it again is a no-op, so it is retried."""
        body = {"pinned": bool(pinned)}
        return self._json("PATCH", self._cb(name, "entries", seq), retry=True, json=body)

    def delete_entry(self, name: str, seq: int) -> None:
        """Delete an entry (its seq is never reused)."""
        self._request("DELETE", self._cb(name, "entries", seq))

    def fingerprint(self, name: str, seq: int) -> np.ndarray:
        """An entry's stored fingerprint (f32; for a features upload, the server's projection)."""
        return np.asarray(
            self._json("GET", self._cb(name, "entries", seq, "fingerprint"), retry=True)["fingerprint"],
            dtype=np.float32,
        )

    def checkpoint(self, name: str, seq: int) -> Dict[str, Any]:
        """An entry's checkpoint: numpy arrays, or torch tensors when it holds a dtype numpy
        lacks (the module's docs)."""
        return self._download_tensors("GET", self._cb(name, "entries", seq, "checkpoint"), "auto")

    def checkpoint_bytes(self, name: str, seq: int) -> bytearray:
        """An entry's checkpoint, the safetensors bytes as stored."""
        return self._download("GET", self._cb(name, "entries", seq, "checkpoint"))

    def checkpoint_state_dict(self, name: str, seq: int) -> Dict[str, Any]:
        """An entry's checkpoint as torch tensors (needs torch; keeps bfloat16), with the
        names a push left out as ties put back."""
        return self._download_tensors("GET", self._cb(name, "entries", seq, "checkpoint"), "torch")

    def checkpoint_to_file(self, name: str, seq: int, path: Union[str, "os.PathLike[str]"]) -> int:
        """Stream an entry's checkpoint to `path`; returns the bytes written."""
        return self._download_to_file("GET", self._cb(name, "entries", seq, "checkpoint"), path)

    def files(self, name: str, seq: Union[int, str]) -> List[Dict[str, Any]]:
        """The files entry `seq` (or ``"base"``) was pushed as: ``[{name, bytes, kind}]``,
        shards (``kind: safetensors``) first; one ``model.safetensors`` for a single file."""
        return self._json("GET", self._stored(name, seq) + "/files", retry=True)["files"]

    def pull_files(self, name: str, seq: Union[int, str], dest: Union[str, "os.PathLike[str]"]) -> int:
        """Write every file entry `seq` (or ``"base"``) was pushed as into directory `dest`,
        byte for byte; returns the bytes written."""
        return self._pull_files(self._stored(name, seq), os.fspath(dest), lambda f: True)

    def merged_to_dir(
        self, name: str, dest: Union[str, "os.PathLike[str]"], shard_size: Union[int, str] = "5GB", **merge_request: Any
    ) -> MergedBytes:
        """Stream the merge into directory `dest` as ``save_pretrained`` writes a model: shards
        of at most `shard_size` bytes of tensor data (``"5GB"``, ``"500MB"``, ``"2GiB"`` or
        bytes; a larger tensor alone), an index when there are several, and the first selected
        entry's side files (config, tokenizer; not its index), so ``from_pretrained(dest)``
        loads it. All of it goes into ``dest.partial`` first, renamed to `dest` when complete
        (a failed merge leaves neither); `dest` must not exist or be empty. Returns the
        selection (``data`` is empty)."""
        dest = os.fspath(dest)
        max_bytes = _dirs.parse_size(shard_size)
        with _dirs.partial_dir(dest) as partial:
            resp = self._request("POST", self._cb(name, "merge"), retry=True, stream=True, json=_merge_body(merge_request))
            with resp:
                try:
                    _dirs.write_sharded(resp.iter_content(chunk_size=1 << 20), partial, max_bytes)
                except (requests.RequestException, _stream.FormatError) as e:
                    raise _truncated(resp, 0, e) from e
            selected, weights, method = _selection_from_headers(resp)
            if selected:
                side = lambda f: f["kind"] == "file" and not f["name"].endswith(".index.json")  # noqa: E731
                self._pull_files(self._stored(name, selected[0]), partial, side)
        return MergedBytes(bytearray(), selected, weights, method)

    def _stored(self, name: str, seq: Union[int, str]) -> str:
        return self._cb(name, "base") if seq == "base" else self._cb(name, "entries", int(seq))

    def _pull_files(self, stored: str, dest: str, keep: Any) -> int:
        os.makedirs(dest, exist_ok=True)
        n = 0
        for f in self._json("GET", stored + "/files", retry=True)["files"]:
            if keep(f):
                if "/" in f["name"] or f["name"].startswith("."):
                    raise CodemergeError(200, "bad_file_name", f"the server listed a file named {f['name']!r}")
                n += self._download_to_file("GET", f"{stored}/files/{f['name']}", os.path.join(dest, f["name"]))
        return n

    # -- archives -------------------------------------------------------------------------------

    def export_to_file(self, name: str, path: Union[str, "os.PathLike[str]"]) -> int:
        """Stream the whole codebook (config, base, entries with fingerprints and checkpoints)
        as one archive to `path`; returns the bytes written."""
        return self._download_to_file("GET", self._cb(name, "archive"), path)

    def import_archive(self, name: str, path: Union[str, "os.PathLike[str]"]) -> Dict[str, Any]:
        """Create codebook `name` from an archive file made by ``export_to_file`` (on this
        server or another); returns ``{name, entries, logical_bytes, stored_bytes}``. Retried
        like an upload: if an answer is lost after the import committed, the retry raises
        ``codebook_exists`` although the codebook was imported."""
        with _open_file(path, "import_archive takes one archive file") as f:
            return self._json(
                "PUT",
                self._cb(name, "archive"),
                retry=True,
                body_factory=lambda: _MultipartBody([f]),
                headers={"Content-Type": "application/x-tar"},
            )

    # -- queries --------------------------------------------------------------------------------

    def leverage(
        self,
        name: str,
        k: Optional[int] = None,
        lambda_: Optional[float] = None,
        normalization: Optional[str] = None,
        center: Optional[bool] = None,
    ) -> Dict[str, Any]:
        """``{n, lambda, normalization, center, scores: [{seq, score}], top_k: [{seq, score,
        weight}]}``: every entry's ridge leverage score and the top `k` in selection order."""
        params: Dict[str, Any] = {}
        if k is not None:
            params["k"] = k
        if lambda_ is not None:
            params["lambda"] = repr(float(lambda_))
        if normalization is not None:
            params["normalization"] = normalization
        if center is not None:
            params["center"] = "true" if center else "false"
        return self._json("GET", self._cb(name, "leverage"), retry=True, params=params)

    def select(
        self,
        name: str,
        strategy: Optional[str] = None,
        k: Optional[int] = None,
        seed: Optional[int] = None,
        seqs: Optional[Sequence[int]] = None,
        weights: Optional[Union[str, Sequence[float]]] = None,
        **overrides: Any,
    ) -> List[Dict[str, Any]]:
        """Run a selection; returns ``[{seq, score?, weight}]`` in selection order.

        `strategy`: ``leverage`` (default), ``recent``, ``random``, ``kmeans++``, ``explicit``
        (with `seqs` and optional `weights`, normalised by the server). `weights` is
        ``"leverage"``/``"uniform"`` for ``leverage``. `overrides`: ``lambda_``,
        ``normalization``, ``center``.
        """
        body = _selection_body(strategy, k, seed, seqs, weights, overrides)
        return self._json("POST", self._cb(name, "select"), retry=True, json=body)["selected"]

    def merged_bytes(self, name: str, **merge_request: Any) -> MergedBytes:
        """``POST .../merge``; the merged safetensors bytes and the selection it used.

        `merge_request` holds the fields of ``MergeRequest``: ``strategy``, ``k``, ``seed``
        (also the seed of DARE's and DELLA's masks), ``seqs``, ``weights``, ``lambda_``,
        ``normalization``, ``center``, ``method`` (``sign_consistent``, ``ties``, ``linear``,
        ``task_arithmetic``, ``dare_linear``, ``dare_ties``, ``breadcrumbs``,
        ``breadcrumbs_ties``, ``della``, ``della_linear``), ``renormalize`` (sign_consistent,
        ties), ``normalize`` (the task-vector methods, mergekit's; without it explicit weights
        are used as sent), ``density``, ``rescale`` (the DARE and DELLA methods), ``gamma``
        (breadcrumbs), ``epsilon`` (DELLA), ``scale`` (mergekit's ``lambda``), ``trim`` (ties),
        ``tensors`` (glob patterns). Defaults are the codebook's, and mergekit's for
        ``normalize`` (False; True for della), ``rescale`` (True), ``gamma`` (0.01) and
        ``epsilon`` (0.15). The geometric methods (``slerp``,
        ``nuslerp``, ``multislerp``, ``karcher``, ``model_stock``) take ``t`` (slerp, required),
        ``use_base`` (nuslerp, multislerp), ``normalize`` (multislerp, default True),
        ``max_iter`` and ``tol`` (karcher), ``filter_wise`` (model_stock),
        ``nuslerp_flatten`` and ``nuslerp_row_wise`` (nuslerp; per column along dim 0, with
        ``nuslerp_flatten=False``); ``sce`` takes ``select_topk`` (default 1) and no
        explicit weights; every field is passed through as given.
        """
        resp = self._request(
            "POST", self._cb(name, "merge"), retry=True, json=_merge_body(merge_request), stream=True
        )
        data = _read_all(resp)
        selected, weights, method = _selection_from_headers(resp)
        return MergedBytes(data, selected, weights, method)

    def merged(self, name: str, **merge_request: Any) -> Dict[str, Any]:
        """The merged checkpoint as numpy arrays, or torch tensors when it holds a dtype numpy
        lacks (the module's docs; see ``merged_bytes`` for the fields)."""
        return self._merged_tensors(name, merge_request, "auto")

    def merged_state_dict(self, name: str, **merge_request: Any) -> Dict[str, Any]:
        """The merged checkpoint as torch tensors (needs torch; keeps bfloat16), with the
        names the inputs left out as ties put back; it costs the tensors and one 1 MiB chunk."""
        return self._merged_tensors(name, merge_request, "torch")

    def merged_into(self, name: str, module: Any, strict: bool = True, **merge_request: Any) -> Any:
        """Load a merge into the torch `module` (see ``merged_bytes`` for the fields); returns
        what ``module.load_state_dict(..., strict=strict)`` returns.

        The merge is read into tensors of its own (``merged_state_dict``) and then copied into
        the module, so a download that fails leaves the module as it was; the peak is the
        module plus the merge once. Names the module ties to a merged name (the same storage)
        are filled in from it, as are those the file records as ties, so a tied module loads
        with ``strict=True`` and keeps its ties: ``load_state_dict`` copies into the existing
        parameters. Dtypes are converted by ``copy_`` (a BF16 merge into an F32 module)."""
        if not _torch.is_module(module):
            raise TypeError("merged_into takes a torch nn.Module; merged_state_dict gives the tensors")
        state_dict = _torch.fill_module_ties(self.merged_state_dict(name, **merge_request), module)
        return module.load_state_dict(state_dict, strict=strict)

    def merged_to_file(self, name: str, path: Union[str, "os.PathLike[str]"], **merge_request: Any) -> MergedBytes:
        """Stream the merged checkpoint to `path` without holding it in memory. Returns the
        selection (``data`` is empty). The file is written under a temporary name and renamed
        into place once complete, so `path` never holds a partial merge."""
        n, resp = self._download_to_file(
            "POST", self._cb(name, "merge"), path, json=_merge_body(merge_request), with_response=True
        )
        selected, weights, method = _selection_from_headers(resp)
        return MergedBytes(bytearray(), selected, weights, method)

    # -- downloads ------------------------------------------------------------------------------

    def _download(self, method: str, path: str, **kw: Any) -> bytearray:
        return _read_all(self._request(method, path, retry=True, stream=True, **kw))

    def _download_tensors(self, method: str, path: str, want: str, **kw: Any) -> Dict[str, Any]:
        return _read_tensors(self._request(method, path, retry=True, stream=True, **kw), want)

    def _merged_tensors(self, name: str, merge_request: Mapping[str, Any], want: str) -> Dict[str, Any]:
        return self._download_tensors("POST", self._cb(name, "merge"), want, json=_merge_body(merge_request))

    def _download_to_file(
        self,
        method: str,
        path: str,
        dest: Union[str, "os.PathLike[str]"],
        with_response: bool = False,
        **kw: Any,
    ) -> Any:
        """Streams the answer into `dest` through a temporary file, created before the request
        (a destination that cannot be written raises OSError before the server does any work)
        and renamed into place once complete."""
        dest = os.fspath(dest)
        if os.path.isdir(dest):
            raise IsADirectoryError(errno.EISDIR, "Is a directory; the destination is a file path", dest)
        tmp = f"{dest}.part-{uuid.uuid4().hex[:8]}"
        n = 0
        try:
            with open(tmp, "wb") as f:
                resp = self._request(method, path, retry=True, stream=True, **kw)
                with resp:
                    try:
                        for chunk in resp.iter_content(chunk_size=1 << 20):
                            f.write(chunk)
                            n += len(chunk)
                    except requests.RequestException as e:
                        raise _truncated(resp, n, e) from e
            _check_length(resp, n)
            os.replace(tmp, dest)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        return (n, resp) if with_response else n


def _selection_body(
    strategy: Optional[str],
    k: Optional[int],
    seed: Optional[int],
    seqs: Optional[Sequence[int]],
    weights: Optional[Union[str, Sequence[float]]],
    overrides: Mapping[str, Any],
) -> Dict[str, Any]:
    body: Dict[str, Any] = {}
    if strategy is not None:
        body["strategy"] = strategy
    if k is not None:
        body["k"] = int(k)
    if seed is not None:
        body["seed"] = int(seed)
    if seqs is not None:
        body["seqs"] = [int(s) for s in seqs]
    if weights is not None:
        body["weights"] = weights if isinstance(weights, str) else [float(w) for w in weights]
    for key, v in overrides.items():
        if v is not None:
            body["lambda" if key == "lambda_" else key] = v
    return body


def _merge_body(req: Mapping[str, Any]) -> Dict[str, Any]:
    req = dict(req)
    sel = {k: req.pop(k, None) for k in ("strategy", "k", "seed", "seqs", "weights")}
    return _selection_body(sel["strategy"], sel["k"], sel["seed"], sel["seqs"], sel["weights"], req)
