"""Output paths: checked before any work starts, and never written over what bayesense did not write.

The rules every command that writes follows (the CLI calls these checks first, so an unusable
path fails in a second rather than after a long run):

* **A file** (``--json``, ``--csv``, a data export, a model file) may be new, or an existing regular
  file that bayesense wrote *of the same kind*, recognized by its content: a JSON result whose
  ``"result"`` names the writer's kind (:data:`RESULT_KINDS`; a result of an earlier version, without
  ``"result"``, by its top-level keys), a model bundle with bayesense's header, a table whose first
  line is bayesense's marker (``# bayesense <version>: <command>``; Parquet: the ``bayesense`` key
  of the schema metadata) followed by the header that writer writes, an empty file. A result of
  another kind, a folder, a device or pipe, another program's file (even one in the documented
  layout), a file of the command's inputs (or inside an input folder), or a link loop is refused. A
  symbolic link is written through: its target is replaced and the link kept. An existing file
  keeps its permissions (:func:`bayesense.io.atomic_file`). A write that fails (a full disk, say)
  raises :class:`~bayesense.errors.OutputPathError` naming the path, and leaves no partial file
  and no folder the write created.
* **A folder** (``--out``, ``--report``) may be new or exist; a file in it that the command would
  write under the same name must be one bayesense wrote, and nothing else in it is touched. Files
  go in through :func:`install` (links written through, modes kept, same file system).
* **Outputs of one command** must not be each other, nor a file inside another output folder
  under a name that folder's writer uses (:func:`check_distinct`).
* A probe file is written and removed in the folder (or its nearest existing parent) during the
  check; nothing is created until the command writes. A dangling link on the way is refused.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path

from .errors import OutputPathError

Predicate = Callable[[Path], bool]

# The kinds of JSON result bayesense writes: each records its kind as the top-level ``"result"``, and a
# writer replaces only a result of its own kind.
VISCOSITY_ESTIMATE = "viscosity estimate"  # viscosity estimate --json (RunResult.to_json)
VISCOSITY_BENCHMARK = "viscosity benchmark"  # viscosity benchmark --out DIR: viscosity.json
SOFTROBOT_FILTER = "softrobot filter"  # softrobot filter --json (simulated rig or --data)
SOFTROBOT_BENCHMARK = "softrobot benchmark"  # softrobot benchmark --out DIR: softrobot.json
REPORT_CONFIG = "report config"  # a report's config.json (every --report, the demo's report)
RESULT_KINDS = (VISCOSITY_ESTIMATE, VISCOSITY_BENCHMARK, SOFTROBOT_FILTER, SOFTROBOT_BENCHMARK, REPORT_CONFIG)

# The top-level keys of the JSON results written before they recorded their kind (any one set, all of
# its keys present, tells the kind). A report's config.json of then is one holding ``bayesense_version``
# and none of these sets.
_LEGACY_RESULT_KEYS = {
    VISCOSITY_ESTIMATE: ({"strategy", "true_log10_cst", "prior", "seed", "steps"},),
    VISCOSITY_BENCHMARK: ({"strategies", "steps_to_match", "landscape", "config"},),
    SOFTROBOT_BENCHMARK: ({"experiment", "methods", "paper", "checks", "config"},),
    SOFTROBOT_FILTER: ({"experiment", "methods", "seed", "model", "signals"},  # the simulated rig
                       {"experiment", "mode", "seed", "model", "data", "time_s", "methods"}),  # --data
}


def json_result_kind(path: Path) -> str | None:
    """The kind of bayesense JSON result at ``path``: its ``"result"`` (one of :data:`RESULT_KINDS`, or a
    newer version's), for an older result the kind its top-level keys tell, ``""`` for an empty file;
    None for anything else (not JSON, not an object, not bayesense's)."""
    try:
        if path.stat().st_size == 0:
            return ""
        with open(path, encoding="utf-8") as f:
            d = json.load(f)
    except (OSError, ValueError):
        return None
    if not isinstance(d, dict):
        return None
    if "result" in d:
        r = d["result"]
        return r if isinstance(r, str) and r and "bayesense_version" in d else None
    for kind, sets in _LEGACY_RESULT_KEYS.items():
        if any(keys <= d.keys() for keys in sets):
            return kind
    return REPORT_CONFIG if "bayesense_version" in d else None


def describe_json(path: Path) -> str | None:
    """What an existing JSON file is, for a refusal: "a viscosity benchmark result", … (None: not bayesense's)."""
    kind = json_result_kind(path)
    if not kind:
        return None
    return "a bayesense report's config.json" if kind == REPORT_CONFIG else f"a bayesense {kind} result"


def is_bayesense_json(path: Path, kind: str | None = None) -> bool:
    """An empty file, or a JSON result of bayesense (:func:`json_result_kind`); with ``kind``, only
    a result of that kind."""
    got = json_result_kind(path)
    if got is None:
        return False
    return got == "" or kind is None or got == kind


def json_result(kind: str) -> Predicate:
    """The test that an existing file may be replaced by a JSON result of ``kind``."""
    if kind not in RESULT_KINDS:
        raise ValueError(f"unknown result kind {kind!r}; one of {RESULT_KINDS}")
    return lambda path: is_bayesense_json(path, kind)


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


REPORT_MARK = '<meta name="generator" content="bayesense">'  # reports before it: their "Generated … by bayesense" line
PNG_MARK = b"bayesense"  # in the tEXt "Software" chunk of every figure bayesense saves (plots._save)


def is_bayesense_report(path: Path) -> bool:
    """An ``index.html`` that bayesense wrote (its generator tag or line)."""
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            head = f.read(4096)
    except OSError:
        return False
    return REPORT_MARK in head or re.search(r"<p>Generated [0-9T:-]+ by bayesense [^<]*\.</p>", head) is not None


def is_bayesense_png(path: Path) -> bool:
    """A PNG whose metadata names bayesense as its software (figures saved by :mod:`bayesense.plots`)."""
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError:
        return False
    return head.startswith(b"\x89PNG") and b"Software\x00" + PNG_MARK in head


TABLE_MARK = "bayesense"  # a table's marker: CSV first line "# bayesense <version>: <command>"; Parquet metadata key


def table_marker(source: str = "") -> str:
    """The text that marks a table as bayesense's: ``bayesense <version>`` and what wrote it."""
    from . import __version__

    return f"{TABLE_MARK} {__version__}" + (f": {source}" if source else "")


def table_mark(path: Path) -> tuple[str | None, list[str]]:
    """A table's marker (None without one) and its column names; raises on an unreadable file."""
    if path.suffix.lower() in (".parquet", ".pq"):
        import pyarrow.parquet as pq

        schema = pq.read_schema(path)
        meta = schema.metadata or {}
        mark = meta.get(TABLE_MARK.encode())
        return (None if mark is None else mark.decode("utf-8", "replace")), list(schema.names)
    import csv

    with open(path, encoding="utf-8-sig", newline="") as f:
        first = f.readline(4096).rstrip("\r\n")
        if _CSV_MARK.fullmatch(first) is None:
            return None, next(csv.reader([first]), [])
        names = next(csv.reader(f), None) or []
        return first[2:], names


_CSV_MARK = re.compile(rf"# {TABLE_MARK} [0-9]+\.[0-9]+[^\s:]*(: .*)?")  # "# bayesense 0.1.0: viscosity export-data"


def table_with_header(header_ok: Callable[[list[str]], bool]) -> Predicate:
    """A table bayesense wrote whose column names ``header_ok`` accepts: a CSV whose first line is
    bayesense's marker (:func:`table_marker`) and whose header follows it, or a Parquet file with the
    marker in its schema metadata; or an empty file. A table without the marker (another program's,
    or an export of a version before the marker) is not bayesense's, whatever its header."""

    def pred(path: Path) -> bool:
        try:
            if path.stat().st_size == 0:
                return True
            mark, names = table_mark(path)
            return mark is not None and bool(header_ok(names))
        except Exception:  # unreadable, foreign or binary: not ours
            return False

    return pred


def describe_table(path: Path) -> str | None:
    """What an existing table is, when it is bayesense's but of another kind (its marker names the
    command that wrote it); None otherwise (no marker: someone else's file, one in the documented
    layout, or an export from before the marker)."""
    try:
        mark, _ = table_mark(path)
    except Exception:
        return None
    return None if mark is None else f"another kind of bayesense table ({mark})"


TABLE_HINT = (" (a table bayesense writes starts with a '# bayesense <version>: <command>' line, or holds that in "
              "its Parquet metadata; without it the file is another program's, or an export of a version before "
              "the marker)")


def check_table_output(path, option: str, header_ok: Callable[[list[str]], bool], what: str,
                       inputs: Iterable = ()) -> Path:
    """A table (CSV or Parquet) to be written: new, empty, or one bayesense wrote (its marker) with a
    header ``header_ok`` accepts (:func:`table_with_header`)."""
    return check_output_file(path, option, table_with_header(header_ok), what, inputs, describe=describe_table,
                             hint=TABLE_HINT)


def check_table_suffix(path, option: str) -> Path:
    """A table output must end in .csv or .parquet; Parquet needs pyarrow (checked now, not after the work)."""
    from .errors import ConfigError

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".csv", ".txt", ".parquet", ".pq"):
        raise ConfigError(f"{option} {path}: write a .csv or a .parquet file (got {path.suffix or 'no extension'!r})")
    if suffix in (".parquet", ".pq"):
        try:
            import pyarrow.parquet  # noqa: F401
        except ImportError:
            raise ConfigError(f"{option} {path}: writing Parquet needs pyarrow (pip install 'bayesense[data]'); "
                              "or write a .csv") from None
    return path


def _inside(path: Path, folder: Path) -> bool:
    try:
        Path(os.path.realpath(path)).relative_to(os.path.realpath(folder))
        return True
    except ValueError:
        return False


def _is_input(path: Path, inputs: Iterable) -> object | None:
    """The input that ``path`` is, or lies inside (an input folder), if any."""
    for i in inputs:
        if i is None:
            continue
        i = Path(i)
        try:
            if i.exists() and os.path.samefile(path, i):
                return i
        except OSError:
            pass
        if i.is_dir() and _inside(path, i):
            return i
    return None


def _no_dangling_links(path: Path, option: str, shown) -> None:
    """Refuse a link loop or a dangling link among ``path``'s folders (which could not be made)."""
    p = Path(os.path.abspath(path))
    for q in [p, *p.parents]:
        if q.is_symlink():
            try:
                os.path.realpath(q, strict=True)
            except OSError as exc:
                if q == p and not isinstance(exc, FileNotFoundError):
                    raise OutputPathError(f"{option} {shown}: is a symbolic link loop") from None
                if q != p:
                    raise OutputPathError(f"{option} {shown}: {q} is a symbolic link to "
                                          f"{os.readlink(q)}, which does not exist") from None


def _probe(folder: Path, option: str, shown) -> None:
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


def check_output_file(path, option: str, ours: Predicate, what: str, inputs: Iterable = (),
                      describe: Callable[[Path], str | None] | None = None, hint: str = "") -> Path:
    """Validate a file to be written; returns the path to write (a link's target for a link).

    Args:
        path: the path given. option: its option name, for messages (``--json``).
        ours: tells an existing file bayesense wrote (it may then be replaced).
        what: what bayesense writes there, for messages ("a JSON result").
        inputs: the command's input paths, files or folders (never written into).
        describe: what a refused existing file is, if bayesense wrote it (a result of another
            kind: "a bayesense viscosity benchmark result"), for the message; None: not bayesense's.
        hint: added to the message refusing a file that is not bayesense's (how bayesense's are told).
    """
    shown = Path(path)
    if str(path).strip() == "":
        raise OutputPathError(f"{option} needs a file path, got an empty one")
    _no_dangling_links(shown, option, shown)
    target = Path(os.path.realpath(shown)) if shown.is_symlink() else shown
    hit = _is_input(target, inputs)
    if hit is not None:
        raise OutputPathError(f"{option} {shown}: is {'inside ' if Path(hit).is_dir() else ''}an input of this "
                              f"command ({hit}); give another path")
    if target.exists():
        if target.is_dir():
            raise OutputPathError(f"{option} {shown}: is a folder; give a file path for {what}")
        if not target.is_file():
            raise OutputPathError(f"{option} {shown}: is not a regular file (a device or pipe); give a file path")
        if not ours(target):
            is_ = describe(target) if describe is not None else None
            if is_:
                raise OutputPathError(f"{option} {shown}: exists and is {is_}, not {what}; refusing to replace it "
                                      f"with {what} (remove it or give another path)")
            raise OutputPathError(f"{option} {shown}: exists and is not {what} written by bayesense{hint}; refusing "
                                  "to overwrite it (remove it or give another path)")
    _probe(target.parent if str(target.parent) else Path("."), option, shown)
    return target


def check_output_dir(path, option: str, files: dict[str, Predicate] | None = None, inputs: Iterable = (),
                     probe: bool = True, describe: dict[str, tuple[str, Callable[[Path], str | None]]] | None = None
                     ) -> Path:
    """Validate a folder to be written into; ``files`` maps the names the command writes there to
    the test that an existing file of that name is bayesense's (it may then be replaced). With
    ``probe`` a file is written and removed there (:func:`_probe`). ``describe`` maps a name to
    (what the command writes there, what a refused file is: see :func:`check_output_file`)."""
    folder = Path(path)
    if str(path).strip() == "":
        raise OutputPathError(f"{option} needs a folder path, got an empty one")
    _no_dangling_links(folder / "x", option, folder)
    if folder.exists() and not folder.is_dir():
        raise OutputPathError(f"{option} {folder}: is a file, not a folder; give a folder path")
    inputs = list(inputs)
    for name, ours in (files or {}).items():
        f = folder / name
        if not (f.exists() or f.is_symlink()):
            continue
        if _is_input(f, inputs) is not None:
            raise OutputPathError(f"{option} {folder}: would overwrite {name}, an input of this command; "
                                  "give another folder")
        if not f.is_file() or not ours(f):
            what, desc = (describe or {}).get(name, (None, None))
            is_ = desc(f) if desc is not None and f.is_file() else None
            art = "an" if name[:1].lower() in "aeiou" else "a"
            if is_:
                raise OutputPathError(f"{option} {folder}: holds {art} {name} that is {is_}, not {what}; refusing to "
                                      f"replace it with {what} (move it or give another folder)")
            raise OutputPathError(f"{option} {folder}: holds {art} {name} that bayesense did not write; refusing to "
                                  "overwrite it (move it or give another folder)")
    if probe:
        _probe(folder, option, folder)
    return folder


def check_distinct(files: dict[str, object], folders: dict[str, tuple[object, Callable[[str], bool]]]) -> None:
    """The outputs of one command must not collide: no two of ``files`` (option → path) the same,
    none of them a folder of ``folders`` (option → (path, the names its writer uses)) or inside one
    under a name that folder's writer uses."""
    given = {o: Path(p) for o, p in files.items() if p is not None}
    dirs = {o: (Path(p), uses) for o, (p, uses) in folders.items() if p is not None}
    seen: dict[str, str] = {}
    for o, p in given.items():
        key = os.path.realpath(p)
        if key in seen:
            raise OutputPathError(f"{o} and {seen[key]} name the same file ({p}); give two paths")
        seen[key] = o
        for od, (d, uses) in dirs.items():
            if os.path.realpath(d) == key:
                raise OutputPathError(f"{o} and {od} name the same path ({p}); give a file and a folder")
            if os.path.realpath(p.parent) == os.path.realpath(d) and uses(p.name):
                raise OutputPathError(f"{o} {p}: {od} {d} writes a file of that name; give another path")


def install(staged: Path, dest: Path) -> None:
    """Put the finished file ``staged`` at ``dest``: renamed when ``dest`` is new (same file system:
    ``staged`` was made beside it), else written through :func:`bayesense.io.atomic_file` (a link's
    target replaced, the mode kept)."""
    from .io import atomic_file

    if not (dest.exists() or dest.is_symlink()):
        os.replace(staged, dest)
        return
    with atomic_file(dest, suffix=dest.suffix) as tmp:
        shutil.copyfile(staged, tmp)
    staged.unlink(missing_ok=True)


# ------------------------------------------------------------------------------------------------
# the command line's outputs
# ------------------------------------------------------------------------------------------------
def check_json_output(path, inputs: Iterable = (), option: str = "--json", *, kind: str) -> Path | None:
    """A JSON result file of ``kind`` (:data:`RESULT_KINDS`; None passes through): new, empty, or an
    earlier result of the same kind."""
    if path is None:
        return None
    return check_output_file(path, option, json_result(kind), f"a {kind} result", inputs, describe=describe_json)


REPORT_DESCRIBE = {"config.json": ("a report's config.json", describe_json)}  # for a refused config.json


def check_report_output(path, inputs: Iterable = (), option: str = "--report") -> Path | None:
    """An HTML report folder (None passes through): see :func:`bayesense.report.write_report`."""
    if path is None:
        return None
    from .report import report_files_ok

    return check_output_dir(path, option, report_files_ok(), inputs, describe=REPORT_DESCRIBE)


def report_uses(name: str) -> bool:
    """The names a report writes: its index, its config and figures."""
    return name in ("index.html", "config.json") or name.lower().endswith(".png")


def check_results_output(path, result_json: str, figures: Iterable[str], inputs: Iterable = (),
                         option: str = "--out", *, kind: str) -> Path:
    """A benchmark's folder: ``result_json`` (bayesense's result of ``kind``, if present) and its figures
    (bayesense's by their metadata, or, for figures saved before it, beside that result file)."""
    folder = Path(path)
    ours = json_result(kind)

    def fig_ok(f: Path) -> bool:
        j = f.parent / result_json
        return is_bayesense_png(f) or (j.is_file() and j.stat().st_size > 0 and ours(j))

    return check_output_dir(folder, option, {result_json: ours, **{n: fig_ok for n in figures}}, inputs,
                            describe={result_json: (f"a {kind} result", describe_json)})
