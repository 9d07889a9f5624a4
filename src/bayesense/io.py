"""Safe model files: tensors in safetensors + a JSON header, with a format name and version.

A bundle is one ``.safetensors`` file whose metadata holds our JSON (``bayesense`` key). Nothing is
ever pickled. Writes are atomic (temporary file, then rename), so a crash never leaves a
half-written model behind.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import torch

from .errors import ModelFileError, OutputPathError

META_KEY = "bayesense"


def write_failure(path, exc: BaseException) -> OutputPathError:
    """The error for a write to ``path`` that failed with ``exc`` (an OS error: a full disk, a
    quota, a read-only file system …): ``cannot write PATH: why``. Its ``why`` attribute is the
    reason alone, so a caller that staged the file elsewhere can name its real destination."""
    why = getattr(exc, "why", None) or (exc.strerror if isinstance(exc, OSError) and exc.strerror else None)
    if why is None:
        why = " ".join(str(exc).split()) or type(exc).__name__
        for prefix in ("Error while serializing: ", "I/O error: "):  # safetensors' wording
            why = why.removeprefix(prefix)
    err = OutputPathError(f"cannot write {path}: {why}")
    err.why = why
    return err


def is_write_failure(exc: BaseException) -> bool:
    """An OS error of a write (or :func:`write_failure`'s error), not one of bayesense's refusals."""
    from .errors import BayesenseError

    return isinstance(exc, OSError) and (not isinstance(exc, BayesenseError) or hasattr(exc, "why"))


def make_folders(folder) -> list[Path]:
    """Create ``folder`` and its missing parents; returns the folders created, deepest first (for
    :func:`remove_folders` after a failed write). Raises :func:`write_failure`'s error."""
    created = []
    p = Path(os.path.abspath(folder))
    while not (p.exists() or p.is_symlink()) and p != p.parent:
        created.append(p)
        p = p.parent
    made = []
    for d in reversed(created):
        try:
            os.mkdir(d)
        except FileExistsError:  # made meanwhile by another process: not ours to remove
            continue
        except OSError as exc:
            remove_folders(made[::-1])
            raise write_failure(d, exc) from exc
        made.append(d)
    return made[::-1]


def remove_folders(created: list[Path]) -> None:
    """Remove the folders :func:`make_folders` created, deepest first, as long as they are empty."""
    for d in created:
        try:
            os.rmdir(d)
        except OSError:
            break


@contextmanager
def atomic_file(path: str | os.PathLike, suffix: str = "") -> Iterator[str]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path``.

    On any error the temporary file is removed and ``path`` is left as it was (atomic write), and
    the folders made for it are removed again; an OS error of the write (a full disk, say) becomes
    :class:`~bayesense.errors.OutputPathError` ``cannot write PATH: why`` (:func:`write_failure`). A
    symbolic link is written through (its target is replaced, the link kept); an existing file
    keeps its permissions, a new one is made 0644. A folder, a device or a pipe at ``path`` is
    refused (:class:`~bayesense.errors.OutputPathError`), never replaced.
    """
    shown = path = Path(path)
    if path.is_symlink():
        try:
            os.path.realpath(path, strict=True)
        except FileNotFoundError:
            pass  # a dangling link: its target is created
        except OSError as exc:
            raise OutputPathError(f"{path} is a symbolic link that cannot be followed ({exc.strerror})") from None
        path = Path(os.path.realpath(path))
    mode = 0o644  # mkstemp creates 0600; results and models are meant to be shared
    if path.exists():
        if not path.is_file():
            raise OutputPathError(f"{path} is {'a folder' if path.is_dir() else 'not a regular file'}; "
                                  "expected a file path to write")
        mode = stat.S_IMODE(path.stat().st_mode)
    created = make_folders(path.parent)
    tmp = None
    ok = False
    try:
        try:
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=suffix)
            os.close(fd)
        except OSError as exc:
            raise write_failure(shown, exc) from exc
        try:
            yield tmp
            os.chmod(tmp, mode)
            os.replace(tmp, path)
        except OSError as exc:
            if not is_write_failure(exc):
                raise
            raise write_failure(shown, exc) from exc
        ok = True
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
        if not ok:
            remove_folders(created)


def write_bundle(path: str | os.PathLike, tensors: dict[str, torch.Tensor], meta: dict) -> Path:
    """Write ``tensors`` and JSON-serializable ``meta`` (must hold ``format``, ``format_version``).

    The header gets two checksums: :data:`CHECKSUM_KEY` over the tensors and
    :data:`META_CHECKSUM_KEY` over the rest of the header (:func:`meta_sha256`), both verified by
    :func:`read_bundle`.

    Raises:
        ConfigError: ``meta`` lacks the format keys or is not JSON-serializable.
        OutputPathError: ``path`` is a folder, or an existing file bayesense did not write.
    """
    from safetensors.torch import save_file

    from .errors import ConfigError

    if not isinstance(meta, dict) or "format" not in meta or "format_version" not in meta:
        raise ConfigError("bundle metadata must be a dict holding 'format' and 'format_version'")
    if not isinstance(path, str | os.PathLike):
        raise OutputPathError(f"a model path must be a str or os.PathLike, got {type(path).__name__}")
    from .outputs import check_output_file, is_bayesense_model

    # an existing file may be replaced only if it is a bayesense model file (or empty)
    path = check_output_file(path, "model path", is_bayesense_model, "a model file")
    clean = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    meta = {k: v for k, v in meta.items() if k not in (CHECKSUM_KEY, META_CHECKSUM_KEY)}
    meta[CHECKSUM_KEY] = tensors_sha256(clean)
    try:
        meta = json.loads(json.dumps(meta))  # as it will read back (tuples as lists, keys as strings)
        meta[META_CHECKSUM_KEY] = meta_sha256(meta)
        text = json.dumps(meta)
    except (TypeError, ValueError) as exc:  # a set, an object, a circular reference ...
        raise ConfigError(f"the model's metadata cannot be written as JSON ({exc}); it may hold only dicts with "
                          "string keys, lists, strings, numbers, booleans and None") from exc
    with atomic_file(path, suffix=".safetensors") as tmp:
        try:
            save_file(clean, tmp, metadata={META_KEY: text})
        except Exception as exc:  # SafetensorError (not an OSError) on a full disk or a failed write
            if isinstance(exc, OSError):
                raise
            raise write_failure(path, exc) from exc
    return path


CHECKSUM_KEY = "tensors_sha256"
META_CHECKSUM_KEY = "meta_sha256"


def meta_sha256(meta: dict) -> str:
    """SHA-256 of the header ``meta`` without :data:`META_CHECKSUM_KEY`, as canonical JSON (sorted
    keys, no spaces, ASCII): what the header said when it was written, whatever the key order.

    A float survives the JSON round trip exactly (``repr``), so a header read back hashes alike.
    """
    body = {k: v for k, v in meta.items() if k != META_CHECKSUM_KEY}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode("ascii")).hexdigest()


def tensors_sha256(tensors: dict[str, torch.Tensor]) -> str:
    """SHA-256 over the tensors' names, dtypes, shapes and bytes (in name order).

    Stored in the header at write time and checked at read time: safetensors checks the header and
    the sizes, not the values, so a flipped byte in a tensor would otherwise load as a different
    model (and fail later, far from the cause, e.g. as a covariance that is not positive definite).
    """
    h = hashlib.sha256()
    for k in sorted(tensors):
        v = tensors[k].detach().contiguous().cpu()
        h.update(f"{k}|{v.dtype}|{tuple(v.shape)}|".encode())
        h.update(v.reshape(-1).view(torch.uint8).numpy().tobytes() if v.numel() else b"")
    return h.hexdigest()


def read_bundle(
    path: str | os.PathLike, expected_format: str, max_version: int
) -> tuple[dict[str, torch.Tensor], dict]:
    """Read a bundle written by :func:`write_bundle`, checking format name and version.

    Raises:
        ModelFileError: missing, truncated, corrupt or foreign file, or a newer format version.
    """
    from safetensors import safe_open

    if not isinstance(path, str | os.PathLike):
        raise ModelFileError(f"a model path must be a str or os.PathLike, got {type(path).__name__}")
    path = Path(path)
    if not path.exists():
        raise ModelFileError(f"model file {path} does not exist")
    if path.is_dir():
        raise ModelFileError(f"{path} is a directory, expected a model file")
    try:
        with safe_open(str(path), framework="pt") as f:
            raw_meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as exc:  # safetensors raises several types for corrupt headers
        raise ModelFileError(
            f"{path} is not a readable bayesense model file (corrupt, truncated or another format): {exc}"
        ) from exc
    if META_KEY not in raw_meta:
        raise ModelFileError(f"{path} is a safetensors file but not a bayesense model (no '{META_KEY}' header)")
    try:
        meta = json.loads(raw_meta[META_KEY])
    except json.JSONDecodeError as exc:
        raise ModelFileError(f"{path}: the bayesense header is not valid JSON ({exc})") from exc
    if not isinstance(meta, dict):
        raise ModelFileError(f"{path}: the bayesense header is not a JSON object")
    fmt = meta.get("format")
    if fmt != expected_format:
        raise ModelFileError(f"{path} holds a '{fmt}' model, expected '{expected_format}'")
    ver = meta.get("format_version")
    if not isinstance(ver, int) or isinstance(ver, bool) or ver < 1 or ver > max_version:
        raise ModelFileError(f"{path} has format version {ver!r}; this bayesense reads versions 1..{max_version}")
    meta_digest = meta.get(META_CHECKSUM_KEY)  # files written before the header was checksummed have none
    if meta_digest is not None and meta_digest != meta_sha256(meta):
        raise ModelFileError(f"{path} is corrupt: its header (the model's settings) does not match the checksum "
                             f"'{META_CHECKSUM_KEY}' written with it (the file was edited or damaged after it was saved)")
    meta.pop(META_CHECKSUM_KEY, None)
    digest = meta.pop(CHECKSUM_KEY, None)  # files written before checksums were kept have none
    if digest is not None and digest != tensors_sha256(tensors):
        raise ModelFileError(f"{path} is corrupt: its tensors do not match the checksum written with them "
                             "(the file was changed or damaged after it was saved)")
    return tensors, meta


def require_tensors(path, tensors: dict, names: list[str]) -> None:
    missing = [n for n in names if n not in tensors]
    if missing:
        raise ModelFileError(f"{path} is missing tensor(s) {missing}; the file is incomplete or foreign")
