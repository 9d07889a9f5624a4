"""Output paths: checked before any work starts, and never written over what bayesense did not write.

The rules every command that writes follows (the CLI calls these checks first, so an unusable
path fails in a second rather than after a long run):

* **A file** (``--json``, ``--csv``, a data export, a model file) may be new, or an existing regular
  file that bayesense wrote, recognized by its content (a JSON result holding ``bayesense_version``,
  a model bundle with bayesense's header, a table with the same header, an empty file). A folder,
  a device or pipe, another program's file, or a file that is also an input of the command is
  refused. A symbolic link is written through: its target is replaced and the link kept. An
  existing file keeps its permissions (:func:`bayesense.io.atomic_file`).
* **A folder** (``--out``, ``--report``) may be new or exist; a file in it that the command would
  write under the same name must be one bayesense wrote, and nothing else in it is touched.
* A probe file is written and removed in the folder (or its nearest existing parent) during the
  check; nothing is created until the command writes.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path

from .errors import OutputPathError

Predicate = Callable[[Path], bool]


def is_bayesense_json(path: Path) -> bool:
    """An empty file, or a JSON object holding ``bayesense_version`` (every JSON result bayesense
    writes) or naming one of its experiments (benchmark results written before the version was)."""
    try:
        if path.stat().st_size == 0:
            return True
        with open(path, encoding="utf-8") as f:
            d = json.load(f)
    except (OSError, ValueError):
        return False
    return isinstance(d, dict) and ("bayesense_version" in d or d.get("experiment") in ("viscosity", "softrobot"))


def is_bayesense_model(path: Path) -> bool:
    """An empty file, or a safetensors file whose header holds bayesense's metadata."""
    from .io import META_KEY

    try:
        if path.stat().st_size == 0:
            return True
        from safetensors import safe_open

        with safe_open(str(path), framework="pt") as f:
            return META_KEY in (f.metadata() or {})
    except Exception:  # safetensors raises several types on foreign bytes
        return False


def is_bayesense_report(path: Path) -> bool:
    """An ``index.html`` that bayesense wrote (its generator line)."""
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            head = f.read(4096)
    except OSError:
        return False
    return REPORT_MARK in head or re.search(r"<p>Generated [0-9T:-]+ by bayesense [^<]*\.</p>", head) is not None


REPORT_MARK = '<meta name="generator" content="bayesense">'  # reports before it: their "Generated … by bayesense" line


def table_with_header(header_ok: Callable[[list[str]], bool]) -> Predicate:
    """A CSV whose first line (or a Parquet file whose column names) ``header_ok`` accepts, or an empty file."""

    def pred(path: Path) -> bool:
        try:
            if path.stat().st_size == 0:
                return True
            if path.suffix.lower() in (".parquet", ".pq"):
                import pyarrow.parquet as pq

                names = list(pq.read_schema(path).names)
            else:
                import csv

                with open(path, encoding="utf-8", newline="") as f:
                    names = next(csv.reader(f), None) or []
            return bool(header_ok(names))
        except Exception:  # unreadable, foreign or binary: not ours
            return False

    return pred


def _same(a: Path, b) -> bool:
    try:
        return b is not None and Path(b).exists() and os.path.samefile(a, b)
    except OSError:
        return False


def _probe(folder: Path, option: str, shown: Path) -> None:
    """Write and remove a probe file in ``folder``'s nearest existing ancestor (``folder`` itself if it
    exists), or raise; nothing is created (the command creates the folder when it writes)."""
    base = Path(os.path.abspath(folder))
    while not base.exists() and base != base.parent:
        base = base.parent
    if not base.is_dir():
        raise OutputPathError(f"{option} {shown}: {base} is a file, so the folder {folder} cannot be made")
    try:
        fd, tmp = tempfile.mkstemp(dir=base, prefix=".probe-")
        os.close(fd)
        os.unlink(tmp)
    except OSError as exc:
        why = exc.strerror or str(exc)
        raise OutputPathError(f"{option} {shown}: cannot write into {base} ({why})") from None


def check_output_file(path, option: str, ours: Predicate, what: str, inputs: Iterable = ()) -> Path:
    """Validate a file to be written; returns the path to write (a link's target for a link).

    Args:
        path: the path given. option: its option name, for messages (``--json``).
        ours: tells an existing file bayesense wrote (it may then be replaced).
        what: what bayesense writes there, for messages ("a JSON result").
        inputs: the command's input paths (never overwritten).
    """
    shown = Path(path)
    if str(path).strip() == "":
        raise OutputPathError(f"{option} needs a file path, got an empty one")
    target = Path(os.path.realpath(shown)) if shown.is_symlink() else shown
    if target.exists():
        if target.is_dir():
            raise OutputPathError(f"{option} {shown}: is a folder; give a file path for {what}")
        if not target.is_file():
            raise OutputPathError(f"{option} {shown}: is not a regular file (a device or pipe); give a file path")
        for i in inputs:
            if _same(target, i):
                raise OutputPathError(f"{option} {shown}: is also an input of this command ({i}); give another path")
        if not ours(target):
            raise OutputPathError(f"{option} {shown}: exists and is not {what} written by bayesense; refusing to "
                                  "overwrite it (remove it or give another path)")
    _probe(target.parent if str(target.parent) else Path("."), option, shown)
    return target


def check_output_dir(path, option: str, files: dict[str, Predicate] | None = None, inputs: Iterable = (),
                     probe: bool = True) -> Path:
    """Validate a folder to be written into; ``files`` maps the names the command writes there to
    the test that an existing file of that name is bayesense's (it may then be replaced). With
    ``probe`` a file is written and removed there (:func:`_probe`)."""
    folder = Path(path)
    if str(path).strip() == "":
        raise OutputPathError(f"{option} needs a folder path, got an empty one")
    if folder.exists() and not folder.is_dir():
        raise OutputPathError(f"{option} {folder}: is a file, not a folder; give a folder path")
    inputs = list(inputs)
    for name, ours in (files or {}).items():
        f = folder / name
        if not (f.exists() or f.is_symlink()):
            continue
        for i in inputs:
            if _same(f, i):
                raise OutputPathError(f"{option} {folder}: would overwrite {name}, an input of this command; "
                                      "give another folder")
        if not f.is_file() or not ours(f):
            raise OutputPathError(f"{option} {folder}: holds a {name} that bayesense did not write; refusing to "
                                  "overwrite it (move it or give another folder)")
    if probe:
        _probe(folder, option, folder)
    return folder


# ------------------------------------------------------------------------------------------------
# the command line's outputs
# ------------------------------------------------------------------------------------------------
def check_json_output(path, inputs: Iterable = (), option: str = "--json") -> Path | None:
    """A JSON result file (None passes through)."""
    if path is None:
        return None
    return check_output_file(path, option, is_bayesense_json, "a JSON result", inputs)


def check_report_output(path, inputs: Iterable = (), option: str = "--report") -> Path | None:
    """An HTML report folder (None passes through): see :func:`bayesense.report.write_report`."""
    if path is None:
        return None
    from .report import report_files_ok

    return check_output_dir(path, option, report_files_ok(path), inputs)


def check_results_output(path, result_json: str, figures: Iterable[str], inputs: Iterable = (),
                         option: str = "--out") -> Path:
    """A benchmark's folder: ``result_json`` (bayesense's, if present) and its figures, which are
    taken for bayesense's when the result file beside them is."""
    folder = Path(path)

    def fig_ok(f: Path) -> bool:
        j = f.parent / result_json
        return j.is_file() and is_bayesense_json(j) and j.stat().st_size > 0

    return check_output_dir(folder, option, {result_json: is_bayesense_json, **{n: fig_ok for n in figures}}, inputs)
