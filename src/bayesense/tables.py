"""User data files (CSV or Parquet): reading, and validation whose messages name the row and column.

CSV is read with the standard library (no extra dependency); Parquet needs ``pyarrow`` (the
``data`` extra: ``pip install bayesense[data]``). Row numbers in messages are 1-based data rows
(the header is not counted) together with the file line for CSV. Leading CSV lines starting with
``#`` are comments and skipped: every table bayesense writes starts with one, its marker
``# bayesense <version>: <command>`` (:func:`write_table`).
"""

from __future__ import annotations

import csv
import decimal
import math
import numbers
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .checks import real_or_nan
from .errors import ConfigError, DataFileError, ShapeError

N_VISCOSITY_FEATURES = 11


@dataclass
class Table:
    path: Path
    columns: list[str]
    rows: list[list[str]] | None  # CSV: raw text cells; None for Parquet
    arrays: dict[str, np.ndarray] | None  # Parquet: columns as arrays
    header_lines: int = 1
    line_numbers: list[int] | None = None  # CSV: the file line (1-based) of each data row

    def where(self, i: int) -> str:
        """``row i+1`` (1-based data row) for 0-based ``i``, with the file line for CSV."""
        line = f" (line {self.line_numbers[i]})" if self.line_numbers else ""
        return f"row {i + 1}{line}"

    @property
    def num_rows(self) -> int:
        return len(self.rows) if self.rows is not None else (len(next(iter(self.arrays.values()))) if self.arrays else 0)


def read_table(path) -> Table:
    """Read a CSV or Parquet file (by extension; ``.csv``/``.txt`` or ``.parquet``/``.pq``)."""
    path = Path(path)
    if not path.exists():
        raise DataFileError(f"{path}: no such file")
    if path.is_dir():
        raise DataFileError(f"{path} is a directory, expected a CSV or Parquet file")
    suffix = path.suffix.lower()
    if suffix in (".parquet", ".pq"):
        try:
            import pyarrow.parquet as pq
        except ImportError as exc:
            raise DataFileError(f"{path}: reading Parquet needs pyarrow (pip install 'bayesense[data]')") from exc
        try:
            tab = pq.read_table(path)
        except Exception as exc:
            raise DataFileError(f"{path}: not a readable Parquet file ({exc})") from exc
        arrays = {name: tab.column(name).to_numpy(zero_copy_only=False) for name in tab.column_names}
        if tab.num_rows == 0:
            raise DataFileError(f"{path}: the file has no data rows")
        return Table(path, list(tab.column_names), None, arrays)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise DataFileError(f"{path}: not a text CSV file (could not decode as UTF-8)") from exc
    lines = [ln for ln in text.splitlines()]
    if not any(ln.strip() for ln in lines):
        raise DataFileError(f"{path}: the file is empty")
    reader = csv.reader(lines)
    header = None
    rows = []
    line_numbers = []
    skipped = 0
    for raw in reader:
        if header is None:
            if not raw or all(not c.strip() for c in raw) or raw[0].lstrip().startswith("#"):
                skipped += 1
                continue
            header = [c.strip() for c in raw]
            continue
        if not raw or all(not c.strip() for c in raw):
            continue
        rows.append(raw)
        line_numbers.append(reader.line_num)
    if header is None:
        raise DataFileError(f"{path}: the file is empty")
    if not rows:
        raise DataFileError(f"{path}: the file has a header ({', '.join(header)}) but no data rows")
    if len(set(header)) != len(header):
        dup = sorted({c for c in header if header.count(c) > 1})
        raise DataFileError(f"{path}: duplicate column name(s) {dup}")
    table = Table(path, header, rows, None, header_lines=1 + skipped, line_numbers=line_numbers)
    for i, r in enumerate(rows):
        if len(r) != len(header):
            raise DataFileError(f"{path}: {table.where(i)} has {len(r)} fields, the header has {len(header)}")
    return table


def require_columns(table: Table, names: list[str], what: str = "") -> None:
    missing = [n for n in names if n not in table.columns]
    if missing:
        more = f" ({what})" if what else ""
        raise DataFileError(
            f"{table.path}: missing column(s) {', '.join(repr(m) for m in missing)}{more}; "
            f"the file has {', '.join(repr(c) for c in table.columns)}"
        )


def _number(cell: str) -> float:
    """A cell's number as Python reads a plain decimal literal (``1.5``, ``-2e-3``, ``nan``, ``inf``).

    ``float`` alone also takes ``1_000`` (PEP 515 digit grouping) and non-ASCII digits (``١٢``),
    which a data file is far more likely to hold by mistake than by intent: refused (ValueError).
    """
    if "_" in cell or not cell.isascii():
        raise ValueError(cell)
    return float(cell)


def numeric_column(table: Table, name: str, *, allow_nan: bool = False) -> np.ndarray:
    """Column ``name`` as float64; raises DataFileError naming the first bad row."""
    require_columns(table, [name])
    if table.rows is not None:
        j = table.columns.index(name)
        out = np.empty(len(table.rows))
        for i, r in enumerate(table.rows):
            cell = r[j].strip()
            try:
                v = _number(cell)
            except ValueError:
                what = "is empty" if cell == "" else f"holds {cell!r}, not a number"
                raise DataFileError(f"{table.path}: {table.where(i)} column '{name}' {what}") from None
            if not allow_nan and not math.isfinite(v):
                raise DataFileError(f"{table.path}: {table.where(i)} column '{name}' is {cell} (NaN/inf not allowed)")
            out[i] = v
        return out
    col = np.asarray(table.arrays[name])
    if col.dtype.kind == "b":
        raise DataFileError(f"{table.path}: column '{name}' holds booleans, not numbers")
    if col.dtype.kind in "iuf":
        out = col.astype(np.float64)
    else:  # strings or objects: each cell a real number or a plain decimal string
        out = np.empty(len(col))
        for i, v in enumerate(col):
            try:
                if isinstance(v, str):
                    out[i] = _number(v.strip())
                elif isinstance(v, numbers.Real | decimal.Decimal) and not isinstance(v, bool | np.bool_):
                    out[i] = float(v)  # ints, floats, numpy scalars, Fractions, Parquet decimals
                else:
                    raise ValueError(v)
            except (TypeError, ValueError, OverflowError):
                raise DataFileError(f"{table.path}: row {i + 1} column '{name}' holds {v!r}, not a number") from None
    if not allow_nan:
        bad = np.flatnonzero(~np.isfinite(out))
        if bad.size:
            raise DataFileError(f"{table.path}: row {bad[0] + 1} column '{name}' is {out[bad[0]]} (NaN/inf not allowed)")
    return out


def check_rate(table: Table, rate_hz: float, time_col: str = "time_s", rel_tol: float = 0.02) -> float:
    """If the file has a time column, check its spacing equals 1/rate (returns the rate used)."""
    r = real_or_nan(rate_hz)  # a number (or a 0-d array/tensor, a Fraction): not a bool or a string
    if not (math.isfinite(r) and r > 0):
        raise ConfigError(f"the sample rate must be a finite number > 0 Hz, got {rate_hz!r}")
    if time_col not in table.columns:
        return rate_hz
    t = numeric_column(table, time_col)
    if t.size < 2:
        return rate_hz
    dt = np.diff(t)
    expected = 1.0 / rate_hz
    bad = np.flatnonzero(np.abs(dt - expected) > rel_tol * expected)
    if bad.size:
        i = int(bad[0])
        raise DataFileError(
            f"{table.path}: {table.where(i + 1)} column '{time_col}': time step {dt[i]:.4g} s does not match the "
            f"rate {rate_hz:g} Hz (expected {expected:.4g} s between rows)"
        )
    return rate_hz


# ------------------------------------------------------------------------------------------------
# viscosity tables
# ------------------------------------------------------------------------------------------------
#
# Two forms, told apart by their columns (or forced with ``form=``):
#
# * features — one row per sample: θ (``log10_cst`` or ``viscosity_cst``), the two action columns and
#   the 11 feature columns ``y0..y10`` (the paper's normalized band powers);
# * raw — one row per *frame*: a ``sample`` id, θ, the two actions, optional ``time_s`` and texel
#   columns ``texel0..texelK`` (any K ≥ 0, any numbering); the rows of a sample are consecutive, in
#   time order, at ``rate_hz``. Each sample's frames go through
#   :func:`bayesense.features.tactile.features_from_texels`, the function the simulator's
#   recordings go through.
#
# Both forms may carry a ``grasp_id`` column: samples recorded in one grasp are then held out
# together in the validation split (as on the simulated rig), else rows are split one by one.
DEFAULT_ACTION_COLS = "frequency_hz,angle_deg"
FORMS = ("auto", "features", "raw")


def feature_columns(prefix: str, n: int = N_VISCOSITY_FEATURES) -> list[str]:
    return [f"{prefix}{k}" for k in range(n)]


def texel_columns(table: Table, prefix: str) -> list[str]:
    """The columns named ``PREFIX<integer>``, ordered by the integer."""
    pat = re.compile(rf"{re.escape(prefix)}(\d+)")
    found = [(int(m.group(1)), c) for c in table.columns if (m := pat.fullmatch(c))]
    return [c for _, c in sorted(found)]


@dataclass(frozen=True)
class ViscositySamples:
    """Samples of a viscosity file, in file order.

    Attributes:
        theta: (N,) log10 cSt, or None for an observation log.
        actions: (N, 2) (f Hz, φ deg).
        features: (N, 11) normalized band powers (computed from the frames for the raw form).
        groups: (N,) int grasp codes (order of first appearance), or None without a grasp column.
        form: "features" or "raw".
        rate_hz: frame rate used for the raw form (None for the feature form).
        first_row: (N,) 0-based data row where each sample starts.
        theta_col: the column θ came from (``viscosity_cst``, in cSt, when it stood in for
            ``log10_cst``), for messages; None for an observation log.
    """

    theta: np.ndarray | None
    actions: np.ndarray
    features: np.ndarray
    groups: np.ndarray | None
    form: str
    rate_hz: float | None
    first_row: np.ndarray
    theta_col: str | None = None


def _action_names(action_cols: str) -> list[str]:
    acols = [c.strip() for c in action_cols.split(",") if c.strip()]
    if len(acols) != 2:
        raise DataFileError(f"--action-cols must name 2 columns (frequency, angle); got {acols}")
    return acols


def _text_column(table: Table, name: str) -> list[str]:
    """Column ``name`` as stripped text (ids); empty / null cells are errors naming the row."""
    require_columns(table, [name])
    if table.rows is not None:
        j = table.columns.index(name)
        vals = [r[j].strip() for r in table.rows]
    else:
        vals = ["" if v is None or (isinstance(v, float) and math.isnan(v)) else str(v) for v in table.arrays[name]]
    for i, v in enumerate(vals):
        if v == "":
            raise DataFileError(f"{table.path}: {table.where(i)} column '{name}' is empty (an id is needed)")
    return vals


def _codes(ids: list[str]) -> np.ndarray:
    seen: dict[str, int] = {}
    return np.array([seen.setdefault(s, len(seen)) for s in ids], dtype=np.int64)


def _numeric_block(table: Table, names: list[str]) -> np.ndarray:
    """(rows, len(names)) float64; a fast path for CSV, and :func:`numeric_column`'s messages on failure."""
    if table.rows is not None and names:
        idx = [table.columns.index(n) for n in names]
        cells = [[r[j] for j in idx] for r in table.rows]
        text = "".join("".join(c) for c in cells)  # what _number refuses, checked in one pass
        try:
            out = None if "_" in text or not text.isascii() else np.array(cells, dtype=np.float64)
        except ValueError:
            out = None
        if out is not None and np.isfinite(out).all():
            return out.reshape(len(table.rows), len(names))
    return np.column_stack([numeric_column(table, n) for n in names])


def _theta(table: Table, theta_col: str) -> np.ndarray:
    if theta_col not in table.columns and "viscosity_cst" in table.columns and theta_col == "log10_cst":
        cst = numeric_column(table, "viscosity_cst")
        bad = np.flatnonzero(cst <= 0)
        if bad.size:
            raise DataFileError(f"{table.path}: {table.where(int(bad[0]))} column 'viscosity_cst' is {cst[bad[0]]}, "
                                "must be > 0")
        return np.log10(cst)
    require_columns(table, [theta_col], "the hidden parameter, log10 cSt")
    return numeric_column(table, theta_col)


def _theta_name(table: Table, theta_col: str) -> str:
    return "viscosity_cst" if (theta_col == "log10_cst" and theta_col not in table.columns
                               and "viscosity_cst" in table.columns) else theta_col


def _detect_form(table: Table, form: str, fcols: list[str], tcols: list[str], texel_prefix: str) -> str:
    if form not in FORMS:
        raise ConfigError(f"form must be one of {FORMS}, got {form!r}")
    if form != "auto":
        return form
    has_f = any(c in table.columns for c in fcols)
    if has_f and tcols:
        raise DataFileError(f"{table.path}: has both feature columns ({fcols[0]}..{fcols[-1]}) and texel columns "
                            f"({tcols[0]}, ...); say which form it is with --form features or --form raw")
    if tcols:
        return "raw"
    if has_f:
        return "features"
    raise DataFileError(
        f"{table.path}: found neither the 11 feature columns {fcols[0]}..{fcols[-1]} (one row per sample) nor "
        f"texel columns {texel_prefix}0, {texel_prefix}1, ... (one row per frame); the file has "
        f"{', '.join(repr(c) for c in table.columns)}")


def _check_constant(table: Table, name: str, values, starts: np.ndarray, ends: np.ndarray, ids) -> None:
    """Every row of a sample must repeat the sample's first value of column ``name``."""
    v = np.asarray(values)
    first = np.repeat(v[starts], ends - starts)
    bad = np.flatnonzero(first != v)
    if bad.size:
        i = int(bad[0])
        k = int(np.searchsorted(starts, i, side="right") - 1)
        here, there = (x.item() if isinstance(x, np.generic) else x for x in (v[i], v[starts[k]]))
        raise DataFileError(
            f"{table.path}: {table.where(i)} column '{name}' is {here!r} but sample {ids[starts[k]]!r} started with "
            f"{there!r} at {table.where(int(starts[k]))}; θ, the action and the grasp must be the same on "
            "every frame of a sample")


def _check_times(table: Table, t: np.ndarray, starts, ends, rate_hz: float, name: str, rel_tol: float = 0.02):
    expected = 1.0 / rate_hz
    dt = np.diff(t)
    inside = np.ones(dt.size, dtype=bool)
    inside[ends[:-1] - 1] = False  # the step from one sample's last frame to the next sample's first
    bad = np.flatnonzero(inside & (np.abs(dt - expected) > rel_tol * expected))
    if bad.size:
        i = int(bad[0])
        raise DataFileError(
            f"{table.path}: {table.where(i + 1)} column '{name}': time step {dt[i]:.4g} s ({1 / dt[i]:.4g} Hz) does "
            f"not match the rate {rate_hz:g} Hz (expected {expected:.4g} s between frames of a sample; give the "
            "sensor's rate with --rate)")


def check_frame_rate(rate_hz) -> float:
    from .features.tactile import BAND_HZ

    r = real_or_nan(rate_hz)  # a number (or a 0-d array/tensor, a Fraction): not a bool or a string
    if not (math.isfinite(r) and r > 2 * BAND_HZ[1]):
        raise ConfigError(f"the frame rate must be a number > {2 * BAND_HZ[1]:g} Hz (Nyquist above the "
                          f"{BAND_HZ[1]:g} Hz band edge), got {rate_hz!r}")
    return r


def _read_raw(table: Table, *, theta_col, acols, texel_prefix, sample_col, group_col, time_col, rate_hz):
    from .errors import BayesenseError
    from .features.tactile import MIN_DURATION_S, MIN_FRAMES, features_from_texels

    path = table.path
    tcols = texel_columns(table, texel_prefix)
    if not tcols:
        raise DataFileError(f"{path}: no texel columns {texel_prefix}0, {texel_prefix}1, ... (raw form); the file "
                            f"has {', '.join(repr(c) for c in table.columns)}")
    require_columns(table, [sample_col], "the sample id of each frame (raw form)")
    ids = _text_column(table, sample_col)
    R = len(ids)
    change = np.flatnonzero([ids[i] != ids[i - 1] for i in range(1, R)]) + 1
    starts = np.r_[0, change].astype(np.int64)
    ends = np.r_[change, R].astype(np.int64)
    seen: dict[str, int] = {}
    for s in starts:
        if ids[s] in seen:
            raise DataFileError(
                f"{path}: {table.where(int(s))} column '{sample_col}': sample {ids[s]!r} appears again after other "
                f"samples (it started at {table.where(seen[ids[s]])}); the frames of a sample must be consecutive rows")
        seen[ids[s]] = int(s)
    theta = None
    if theta_col is not None:
        th_rows = _theta(table, theta_col)
        _check_constant(table, _theta_name(table, theta_col), th_rows, starts, ends, ids)
        theta = th_rows[starts]
    act_rows = np.column_stack([numeric_column(table, c) for c in acols])
    for j, c in enumerate(acols):
        _check_constant(table, c, act_rows[:, j], starts, ends, ids)
    groups = None
    if group_col and group_col in table.columns:
        g = _text_column(table, group_col)
        _check_constant(table, group_col, np.array(g, dtype=object), starts, ends, ids)
        groups = _codes([g[s] for s in starts])
    if time_col and time_col in table.columns:
        _check_times(table, numeric_column(table, time_col), starts, ends, rate_hz, time_col)
    need = max(MIN_FRAMES, math.ceil(MIN_DURATION_S * rate_hz - 1e-9))
    short = np.flatnonzero(ends - starts < need)
    if short.size:
        k = int(short[0])
        n = int(ends[k] - starts[k])
        raise DataFileError(
            f"{path}: sample {ids[starts[k]]!r} ({table.where(int(starts[k]))} to {table.where(int(ends[k] - 1))}) has "
            f"{n} frame(s) = {n / rate_hz:.3g} s at {rate_hz:g} Hz; the spectrum needs at least {need} frames "
            f"({MIN_DURATION_S:g} s)")
    texels = _numeric_block(table, tcols)  # (R, K)
    feats = np.empty((starts.size, N_VISCOSITY_FEATURES))
    for k, (a, b) in enumerate(zip(starts, ends, strict=True)):
        # each sample on its own: its feature depends on its frames only, never on the rest of the file
        try:
            feats[k] = features_from_texels(texels[a:b], rate_hz)
        except BayesenseError as exc:
            why = re.sub(r"^recording\(s\) \[0\] have ", "", str(exc))  # the message names the sample instead
            raise DataFileError(f"{path}: sample {ids[a]!r} ({table.where(int(a))} to {table.where(int(b - 1))}), "
                                f"columns {tcols[0]}..{tcols[-1]}: {why}") from None
    return ViscositySamples(theta, act_rows[starts], feats, groups, "raw", rate_hz, starts,
                            None if theta_col is None else _theta_name(table, theta_col))


def read_viscosity_samples(path, *, theta_col: str | None = "log10_cst", action_cols: str = DEFAULT_ACTION_COLS,
                           feature_prefix: str = "y", texel_prefix: str = "texel", sample_col: str = "sample",
                           group_col: str | None = "grasp_id", time_col: str | None = "time_s",
                           rate_hz: float | None = None, form: str = "auto") -> ViscositySamples:
    """Read a viscosity file in either form (see the comment above :data:`FORMS`).

    Args:
        path: CSV or Parquet file.
        theta_col: column of θ = log10 cSt (``viscosity_cst`` in cSt may stand in for the default
            ``log10_cst``); None for an observation log, which has no θ.
        action_cols: "frequency column,angle column".
        feature_prefix: feature form: columns ``PREFIX0..PREFIX10``.
        texel_prefix, sample_col, time_col: raw form: texel columns ``PREFIX<k>``, the sample id,
            the optional frame time (s) checked against ``rate_hz`` within each sample.
        group_col: optional grasp id column (both forms); absent column = no groups.
        rate_hz: raw form frame rate (default: the simulated sensor's, 30 Hz).
        form: "auto" (by the columns present), "features" or "raw".

    Raises:
        DataFileError: naming the row (and file line) and column at fault.
        ConfigError: an invalid option (form, rate).
    """
    from .sim.bottle import FRAME_RATE_HZ

    rate = check_frame_rate(FRAME_RATE_HZ if rate_hz is None else rate_hz)
    if form not in FORMS:
        raise ConfigError(f"form must be one of {FORMS}, got {form!r}")
    acols = _action_names(action_cols)
    table = read_table(path)
    fcols = feature_columns(feature_prefix)
    kind = _detect_form(table, form, fcols, texel_columns(table, texel_prefix), texel_prefix)
    if kind == "raw":
        return _read_raw(table, theta_col=theta_col, acols=acols, texel_prefix=texel_prefix, sample_col=sample_col,
                         group_col=group_col, time_col=time_col, rate_hz=rate)
    if rate_hz is not None:
        raise ConfigError(f"{table.path} is in the feature form (one row per sample, {fcols[0]}..{fcols[-1]}); a frame "
                          "rate (--rate) applies to the raw form only (one row per frame, texel columns)")
    theta = _theta(table, theta_col) if theta_col is not None else None
    require_columns(table, acols + fcols, "actions and the 11 feature columns")
    actions = np.column_stack([numeric_column(table, c) for c in acols])
    feats = _numeric_block(table, fcols)
    _check_band_powers(table, feats, fcols)
    groups = _codes(_text_column(table, group_col)) if group_col and group_col in table.columns else None
    return ViscositySamples(theta, actions, feats, groups, "features", None, np.arange(table.num_rows),
                            None if theta_col is None else _theta_name(table, theta_col))


# |row sum - 1| allowed: the 11 values written with 3 decimals or more (rounded to 3, they are off by
# at most 11 × 5e-4 = 5.5e-3 in sum; bayesense writes full precision)
BAND_SUM_TOL = 6e-3


def _check_band_powers(table: Table, feats: np.ndarray, names: list[str]) -> None:
    """The feature form holds the paper's normalized spectrum (band powers summing to 1): every value
    in [0, 1] and each row summing to 1 within :data:`BAND_SUM_TOL` (an all-zero row, a recording
    without power in the band, is left to the caller: training keeps it, estimation refuses it)."""
    bad = np.argwhere((feats < 0) | (feats > 1 + 1e-9))
    if bad.size:
        i, j = bad[0]
        raise DataFileError(f"{table.path}: {table.where(int(i))} column '{names[j]}' is {float(feats[i, j])!r}; the "
                            "features are band powers normalized over 1.35–2.9 Hz (each in [0, 1], a row summing "
                            "to 1)")
    sums = feats.sum(1)
    off = np.flatnonzero((sums > 0) & ~(np.abs(sums - 1.0) <= BAND_SUM_TOL))
    if off.size:
        i = int(off[0])
        raise DataFileError(f"{table.path}: {table.where(i)} columns {names[0]}..{names[-1]} sum to "
                            f"{float(sums[i]):.6g}; the features are band powers normalized over 1.35–2.9 Hz, so "
                            f"each row sums to 1 (within {BAND_SUM_TOL:g})")


MIN_TRAINING_SAMPLES = 30


def read_viscosity_training(path, **options) -> ViscositySamples:
    """Training samples (either form, :func:`read_viscosity_samples` options); at least 30 samples."""
    s = read_viscosity_samples(path, **options)
    if s.theta is None:
        raise ConfigError("training needs a θ column (theta_col)")
    n = s.features.shape[0]
    if n < MIN_TRAINING_SAMPLES:
        unit = "samples" if s.form == "raw" else "rows"
        raise DataFileError(f"{path}: {n} {unit}; at least {MIN_TRAINING_SAMPLES} training samples are needed")
    return s


def read_viscosity_training_table(path, theta_col: str = "log10_cst", action_cols: str = DEFAULT_ACTION_COLS,
                                  feature_prefix: str = "y", **options):
    """Training samples as ``(theta (N,), actions (N, 2), features (N, 11))`` (either form).

    A column ``viscosity_cst`` may stand in for ``log10_cst`` (converted).
    """
    s = read_viscosity_training(path, theta_col=theta_col, action_cols=action_cols, feature_prefix=feature_prefix,
                                **options)
    return s.theta, s.actions, s.features


def read_viscosity_observations(path, action_cols: str = DEFAULT_ACTION_COLS, feature_prefix: str = "y", **options):
    """Logged (action, observation) steps as ``(actions (S, 2), features (S, 11))``.

    Either form: one row per step with ``PREFIX0..PREFIX10``, or one row per frame with a
    ``sample`` column naming the step (raw form; options of :func:`read_viscosity_samples`).
    """
    s = read_viscosity_samples(path, theta_col=None, action_cols=action_cols, feature_prefix=feature_prefix,
                               **options)
    return s.actions, s.features


# ------------------------------------------------------------------------------------------------
# writing
# ------------------------------------------------------------------------------------------------
def _as_cells(a: np.ndarray) -> list:
    """Python values whose ``repr`` is the cell: ints for integer/bool columns, else float64 (exact)."""
    if a.dtype.kind in "iub":
        return a.astype(np.int64).tolist()
    return a.astype(np.float64).tolist()


def write_table(path, columns: dict[str, np.ndarray], source: str = "") -> Path:
    """Write equal-length columns to CSV or Parquet (by extension), atomically.

    CSV cells are ``repr`` of float64 (round-trips exactly) or integers for integer columns. The
    file carries bayesense's marker (:func:`bayesense.outputs.table_marker`, ``source`` naming what
    wrote it), by which a later export may replace it and nothing else: a CSV's first line is the
    comment ``# bayesense <version>: <source>`` (:func:`read_table` skips leading ``#`` lines; pandas:
    ``pd.read_csv(path, comment="#")``), a Parquet file's schema metadata holds it under ``bayesense``.
    """
    from .checks import real_array, to_numpy
    from .io import atomic_file
    from .outputs import TABLE_MARK, table_marker

    path = Path(path)
    if not isinstance(columns, dict) or not columns:
        raise ConfigError(f"write_table needs a dict of one or more named columns, got {columns!r}")
    names = list(columns)

    def column(k) -> np.ndarray:  # integer and boolean columns as int64 (0/1), floats as they are
        a = np.asarray(to_numpy(columns[k]))
        if a.ndim == 2 and a.shape[1] == 1:  # a column vector (n, 1) is one column
            a = a.reshape(-1)
        if a.dtype.kind in "iub":
            return a.astype(np.int64)
        return a if a.dtype.kind == "f" else real_array(a, f"column {k!r}")  # no strings or complex values

    arrs = [column(k) for k in names]
    flat = [k for k, a in zip(names, arrs, strict=True) if a.ndim != 1]
    if flat:
        raise ShapeError(f"column {flat[0]!r} must be 1-D (one value per row), got shape "
                         f"{arrs[names.index(flat[0])].shape}")
    n = {a.size for a in arrs}
    if len(n) != 1:
        raise DataFileError(f"columns have different lengths: { {k: a.size for k, a in zip(names, arrs, strict=True)} }")
    parquet = path.suffix.lower() in (".parquet", ".pq")
    if parquet:
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError as exc:
            raise DataFileError(f"{path}: writing Parquet needs pyarrow (pip install 'bayesense[data]')") from exc
    mark = table_marker(source)
    if any(c in mark for c in '\n\r"'):  # one comment line, which a CSV reader never takes for a quoted field
        raise ConfigError(f"a table's source must be one line without double quotes, got {source!r}")
    with atomic_file(path, suffix=path.suffix) as tmp:
        if parquet:
            tab = pa.table({k: a for k, a in zip(names, arrs, strict=True)})
            pq.write_table(tab.replace_schema_metadata({**(tab.schema.metadata or {}), TABLE_MARK: mark}), tmp)
        else:
            with open(tmp, "w", encoding="utf-8", newline="") as f:
                f.write(f"# {mark}\n")
                csv.writer(f, lineterminator="\n").writerow(names)  # quotes names holding commas or quotes
                for row in zip(*(_as_cells(a) for a in arrs), strict=True):
                    f.write(",".join(map(repr, row)) + "\n")
    return path


def write_csv(path, columns: dict[str, np.ndarray], source: str = "") -> Path:
    """Write equal-length columns to a CSV (atomic, with bayesense's marker line); see :func:`write_table`."""
    if Path(path).suffix.lower() in (".parquet", ".pq"):
        raise DataFileError(f"{path}: write_csv writes CSV; use write_table for Parquet")
    return write_table(path, columns, source=source)


def viscosity_training_columns(data, *, raw: bool = False, frame_times=None) -> dict[str, np.ndarray]:
    """The columns of a viscosity training file for simulated ``data`` (:class:`~bayesense.sim.bottle_data.TrainingData`).

    Feature form: ``log10_cst, frequency_hz, angle_deg, grasp_id, y0..y10`` (one row per sample).
    Raw form (needs ``data.texels``): ``sample, grasp_id, log10_cst, frequency_hz, angle_deg,
    time_s, texel0..texelK`` (one row per frame; ``frame_times`` (T,) gives ``time_s``).
    """
    cols: dict[str, np.ndarray] = {}
    N = data.theta.shape[0]
    if not raw:
        cols.update({"log10_cst": data.theta, "frequency_hz": data.actions[:, 0], "angle_deg": data.actions[:, 1],
                     "grasp_id": data.grasp_id})
        cols.update({f"y{k}": data.features[:, k] for k in range(data.features.shape[1])})
        return cols
    x = getattr(data, "texels", None)
    if x is None:
        raise ConfigError("the raw form needs the recordings: collect_training_data(..., keep_texels=True)")
    _, T, K = x.shape
    rep = lambda v: np.repeat(v, T)  # noqa: E731
    cols.update({"sample": np.repeat(np.arange(N), T), "grasp_id": rep(data.grasp_id), "log10_cst": rep(data.theta),
                 "frequency_hz": rep(data.actions[:, 0]), "angle_deg": rep(data.actions[:, 1])})
    if frame_times is not None:
        cols["time_s"] = np.tile(np.asarray(frame_times, dtype=np.float64), N)
    flat = x.reshape(N * T, K) + 0.0  # + 0.0 turns the simulator's -0.0 counts into 0.0 (written "0.0")
    cols.update({f"texel{k}": flat[:, k] for k in range(K)})
    return cols


def _is_viscosity_training_header(names: list[str]) -> bool:
    """The header of either form :func:`viscosity_training_columns` writes."""
    feats = ["log10_cst", "frequency_hz", "angle_deg", "grasp_id"] + [f"y{k}" for k in range(11)]
    raw = ["sample", "grasp_id", "log10_cst", "frequency_hz", "angle_deg", "time_s"]
    return names == feats or (names[:6] == raw and len(names) > 6
                              and names[6:] == [f"texel{k}" for k in range(len(names) - 6)])


def check_viscosity_export(out, n_points, raw: bool = False) -> Path:
    """Validate ``export-data``'s options before any recording: returns the path to write.

    The file must end in .csv or .parquet, and may replace only an earlier export (a table with
    bayesense's marker and a viscosity training header), never another file (:mod:`bayesense.outputs`).
    """
    from .experiments.viscosity import check_points
    from .outputs import check_table_output, check_table_suffix

    out = Path(out)
    if out.is_dir():
        raise ConfigError(f"--out {out} is a folder; give a file name ending in .csv or .parquet")
    check_table_suffix(out, "--out")
    check_points(n_points)
    return check_table_output(out, "--out", _is_viscosity_training_header, "a training-data export")


def export_viscosity_training_data(out, *, n_points: int = 5070, seed: int = 0, raw: bool = False,
                                   progress=None) -> Path:
    """Record the simulated training set (as ``train_sensor_model(seed, n_points)`` does) and write it.

    ``raw`` writes one row per frame with the rig's 54 simulated texels per recording (3×3 around each
    of the 6 pads' contact centres; the other 432 texels read 0 and do not change the features).
    CSV or Parquet by the extension of ``out``. Training from the file with ``--data`` gives the
    model that training on the simulator with the same seed gives.
    """
    from .sim.bottle import BottleRig
    from .sim.bottle_data import collect_training_data

    out = check_viscosity_export(out, n_points, raw)
    rig = BottleRig()
    data = collect_training_data(n_points=n_points, seed=seed, progress=progress, rig=rig, keep_texels=raw)
    return write_table(out, viscosity_training_columns(data, raw=raw, frame_times=rig.frame_times()),
                       source=f"viscosity export-data{' --raw' if raw else ''} --points {n_points} --seed {seed}")
