r"""Soft-robot records: one continuous log at a fixed rate, from the simulated rig or from a file.

A *record* is what the lab writes down, one row per sample: the nominal pressure :math:`u_t` (kPa),
the sensor voltage :math:`y_t` (V) and — for training — the angle label :math:`x_t` (deg; on the
rig, the camera). Training uses the first part of a record and validates on the rest
(:func:`split_record`, the simulator's protocol: four epochs of training, then the fifth epoch for
validation, i.e. the last :data:`VALID_FRACTION` of the samples). The simulator and a user's file go
through the same path: :func:`simulated_training_data` and :func:`read_training_log` both return a
:class:`TrainingData` that :func:`bayesense.experiments.softrobot.train_models` consumes.

Files (:func:`read_log`, :func:`write_log`) are CSV or Parquet with the columns of
:class:`LogColumns` (defaults ``pressure_kpa``, ``angle_deg``, ``sensor_v`` and an optional
``time_s``, whose spacing must match the rate). Every problem is reported as a
:class:`~bayesense.errors.DataFileError` naming the row and column at fault.

The estimators assume a record starts with the actuator at rest (deflated, angle 0), as the rig's
runs do (:mod:`bayesense.experiments.softrobot_estimators`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..checks import as_int, check_seed, is_finite_real, real_array, real_or_nan, real_scalar
from ..errors import ConfigError, DataFileError, ShapeError
from ..sim.pneunet import Run, run
from ..sim.pneunet_data import N_EPOCHS, SAMPLE_RATE_HZ, TEST_OFFSETS, collect_training_data, test_signals

__all__ = [
    "MIN_TRAIN_ROWS",
    "VALID_FRACTION",
    "LogColumns",
    "Record",
    "TrainingData",
    "check_pressure_range",
    "check_sensor_column",
    "read_log",
    "read_training_log",
    "require_rate_match",
    "simulated_log",
    "simulated_training_data",
    "split_record",
    "write_columns",
    "write_log",
]

VALID_FRACTION = 1.0 / N_EPOCHS  # the simulator's protocol: the last of five epochs is validation
MIN_TRAIN_ROWS = 1000  # 40 s at 25 Hz: 800 training and 200 validation samples
MIN_VALID_ROWS = 100
SIGNALS = ("training", "test1", "test2", "test3")


@dataclass(frozen=True)
class LogColumns:
    """Column names of a soft-robot log (defaults: the names :func:`write_log` writes).

    Attributes:
        pressure: nominal pressure u_t (kPa). angle: angle label x_t (deg; training, or a reference
        for the filter). sensor: sensor voltage y_t (V). time: optional sample times (s).
    """

    pressure: str = "pressure_kpa"
    angle: str = "angle_deg"
    sensor: str = "sensor_v"
    time: str = "time_s"

    def __post_init__(self) -> None:
        names = [self.pressure, self.angle, self.sensor, self.time]
        if not all(isinstance(n, str) and n for n in names) or len(set(names)) != len(names):
            raise ConfigError(f"LogColumns needs four distinct, non-empty column names, got {names!r}")

    def to_json(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True)
class Record:
    """One continuous record at a fixed rate. Arrays have shape ``(T,)``.

    The same visible fields as :class:`~bayesense.sim.pneunet.Run` (``pressure_kpa``,
    ``sensor_v``, ``camera_deg``, ``dt_s``, ``segment``), without the simulator's ground truth.

    Attributes:
        pressure_kpa: nominal pressure u_t (kPa). sensor_v: sensor voltage y_t (V).
        camera_deg: angle labels x_t (deg), or ``None`` (a log for filtering only).
        dt_s: sample period (s). path: the file it was read from (``None``: made in memory).
        line_numbers: CSV file line of each row (for messages), ``None`` otherwise.
    """

    pressure_kpa: np.ndarray
    sensor_v: np.ndarray
    camera_deg: np.ndarray | None
    dt_s: float
    path: Path | None = None
    line_numbers: tuple[int, ...] | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        arrays = {"pressure_kpa": self.pressure_kpa, "sensor_v": self.sensor_v, "camera_deg": self.camera_deg}
        for name, a in arrays.items():
            if a is None and name == "camera_deg":
                continue
            a = real_array(a, f"Record.{name}")  # the same array when it is float64 already
            if a.ndim != 1:
                raise ShapeError(f"Record.{name} must be 1-D (T,), got shape {a.shape}")
            object.__setattr__(self, name, a)
        n = self.pressure_kpa.size
        for name in ("sensor_v", "camera_deg"):
            a = getattr(self, name)
            if a is not None and a.size != n:
                raise ShapeError(f"Record.{name} has {a.size} samples but pressure_kpa has {n}")
        if not (is_finite_real(self.dt_s) and self.dt_s > 0):
            raise ConfigError(f"Record.dt_s must be a finite sample period > 0 s, got {self.dt_s!r}")

    def __len__(self) -> int:
        return int(self.pressure_kpa.shape[0])

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.dt_s

    @property
    def time_s(self) -> np.ndarray:
        """Sample times (s) from 0, shape ``(T,)``."""
        return np.arange(len(self)) * self.dt_s

    def where(self, i: int) -> str:
        """``row i+1`` (1-based data row) for 0-based ``i``, with the CSV file line when known."""
        line = f" (line {self.line_numbers[i]})" if self.line_numbers else ""
        return f"row {i + 1}{line}"

    def segment(self, start: int, stop: int) -> Record:
        """Samples ``start:stop`` (the rows keep their file line numbers)."""
        sl = slice(start, stop)
        cam = None if self.camera_deg is None else self.camera_deg[sl]
        lines = None if self.line_numbers is None else self.line_numbers[sl]
        return Record(self.pressure_kpa[sl], self.sensor_v[sl], cam, self.dt_s, self.path, lines)


@dataclass(frozen=True)
class TrainingData:
    """A training record and the validation record that follows it.

    Attributes:
        train, valid: :class:`Record` or :class:`~bayesense.sim.pneunet.Run` (anything with
            ``pressure_kpa``, ``sensor_v``, ``camera_deg``, ``segment``); both carry angle labels.
        source: JSON-serializable description (``{"kind": "simulator", "seed": ...}`` or
            ``{"kind": "file", "path": ..., ...}``), stored in the models' ``info["data"]``.
    """

    train: Record | Run
    valid: Record | Run
    source: dict

    @property
    def from_simulator(self) -> bool:
        return self.source.get("kind") == "simulator"


# ------------------------------------------------------------------------------------------------
# the simulator
# ------------------------------------------------------------------------------------------------
def simulated_training_data(seed: int) -> TrainingData:
    """The paper's training record on the rig (:func:`~bayesense.sim.pneunet_data.collect_training_data`)."""
    seed = check_seed(seed)
    ds = collect_training_data(int(seed))
    return TrainingData(ds.train, ds.valid, {"kind": "simulator", "seed": int(seed),
                                             "valid_fraction": len(ds.valid) / (len(ds.train) + len(ds.valid))})


def simulated_log(signal: str = "training", seed: int = 0, angle: str = "camera") -> tuple[Record, float]:
    """A record of the simulated rig as a lab would log it, e.g. to export with :func:`write_log`.

    Args:
        signal: ``"training"`` (the 28,000-sample training + validation record of
            :func:`simulated_training_data` with ``seed``, the record ``softrobot train --seed``
            uses), or a test signal ``"test1" | "test2" | "test3"`` run with its hidden offset and
            the rig seed ``[seed, index]`` that ``softrobot filter --seed`` uses for it.
        seed: the rig's seed.
        angle: which angle goes in the record: ``"camera"`` (the noisy labels a lab has) or
            ``"truth"`` (the rig's true angle, the reference of the benchmark's nRMSE).

    Returns:
        ``(record, hidden offset in kPa)`` (0 for the training record).
    """
    if angle not in ("camera", "truth"):
        raise ConfigError(f"angle must be 'camera' or 'truth', got {angle!r}")
    seed = check_seed(seed)
    if signal == "training":
        d = simulated_training_data(seed)
        parts, off = (d.train, d.valid), 0.0
    elif signal in TEST_OFFSETS:
        names = list(test_signals())
        off = TEST_OFFSETS[signal]
        parts = (run(test_signals()[signal], off, seed=np.random.default_rng([int(seed), names.index(signal)])),)
    else:
        raise ConfigError(f"unknown signal {signal!r}; choose from {', '.join(SIGNALS)}")
    x = np.concatenate([p.camera_deg if angle == "camera" else p.truth.angle_deg for p in parts])
    rec = Record(np.concatenate([p.pressure_kpa for p in parts]), np.concatenate([p.sensor_v for p in parts]),
                 x, parts[0].dt_s)
    return rec, off


# ------------------------------------------------------------------------------------------------
# files
# ------------------------------------------------------------------------------------------------
def _check_valid_fraction(valid_fraction) -> float:
    """The validation fraction as a float in (0, 0.5] (a number, or a 0-d array/tensor of one)."""
    try:
        f = real_scalar(valid_fraction, "valid_fraction", ConfigError)
    except (ShapeError, ConfigError):
        f = math.nan
    if not (math.isfinite(f) and 0.0 < f <= 0.5):
        raise ConfigError(f"the validation fraction must be in (0, 0.5], got {valid_fraction!r}")
    return f


def split_record(record: Record, valid_fraction: float = VALID_FRACTION, source: dict | None = None) -> TrainingData:
    """Train on the first samples, validate on the last ``valid_fraction`` (contiguous, in time order).

    The simulator's protocol: its record is four training epochs followed by one validation epoch
    recorded in the same session, so a 28,000-sample export splits back at sample 22,400.

    Raises:
        ConfigError: ``valid_fraction`` outside (0, 0.5]. DataFileError: no angle labels, or too
            few samples on either side.
    """
    f = _check_valid_fraction(valid_fraction)
    if not isinstance(record, Record):
        raise ConfigError(f"record must be a Record (read_log), got {type(record).__name__}")
    where = f"{record.path}: " if record.path is not None else ""
    if record.camera_deg is None:
        raise DataFileError(f"{where}training needs the angle labels; the record has no angle column")
    T = len(record)
    for name in ("pressure_kpa", "sensor_v", "camera_deg"):
        a = getattr(record, name)
        if not np.all(np.isfinite(a)):
            raise DataFileError(f"{where}{record.where(int(np.flatnonzero(~np.isfinite(a))[0]))}: {name} is NaN/inf; "
                                "training needs finite values")
    if T < MIN_TRAIN_ROWS:
        raise DataFileError(f"{where}{T} rows; training needs at least {MIN_TRAIN_ROWS} rows "
                            f"({MIN_TRAIN_ROWS / record.rate_hz:g} s at {record.rate_hz:g} Hz)")
    n_valid = int(round(T * f))
    if n_valid < MIN_VALID_ROWS:
        raise DataFileError(f"{where}{T} rows with a validation fraction of {f:g} leave {n_valid} validation rows; "
                            f"at least {MIN_VALID_ROWS} are needed (a longer log or a larger fraction)")
    n = T - n_valid
    src = dict(source or {})
    src.update(valid_fraction=f, num_rows=T, split_row=n + 1)
    return TrainingData(record.segment(0, n), record.segment(n, T), src)


def read_log(path, *, rate_hz: float = SAMPLE_RATE_HZ, columns: LogColumns | None = None, angle: str = "required",
             min_rows: int = 10) -> Record:
    """Read a soft-robot log (CSV or Parquet), one row per sample at ``rate_hz``.

    Args:
        path: the file (``.csv``/``.txt`` or ``.parquet``/``.pq``).
        rate_hz: the sample rate; a time column (``columns.time``), if present, must step by
            ``1 / rate_hz`` (2 % tolerance).
        columns: column names (default :class:`LogColumns`).
        angle: ``"required"`` (training), ``"optional"`` (read it when present) or ``"ignore"``.
        min_rows: fewest rows accepted.

    Raises:
        DataFileError: missing file or column, empty file, a non-numeric, empty or NaN/inf cell
            (naming its row and column), a time step off the rate, too few rows.
        ConfigError: a rate that is not a finite real number > 0 Hz (a bool, a numeric string, NaN,
            0 are refused), before the file is read.
    """
    from ..tables import check_rate, numeric_column, read_table, require_columns

    rate_hz = _check_rate_hz(rate_hz)  # an option error before the file is read
    cols = LogColumns() if columns is None else columns
    if not isinstance(cols, LogColumns):
        raise ConfigError(f"columns must be a LogColumns, got {columns!r}")
    if as_int(min_rows) is None or min_rows < 1:
        raise ConfigError(f"min_rows must be an integer >= 1, got {min_rows!r}")
    min_rows = as_int(min_rows)
    if not isinstance(path, str | os.PathLike):
        raise DataFileError(f"a log is a file path (str or os.PathLike), got {type(path).__name__}: {path!r}")
    if angle not in ("required", "optional", "ignore"):
        raise ConfigError(f"angle must be 'required', 'optional' or 'ignore', got {angle!r}")
    names = [cols.pressure, cols.sensor] + ([cols.angle] if angle == "required" else [])
    table = read_table(path)
    require_columns(table, names, "nominal pressure in kPa, sensor voltage in V" +
                    (", angle label in deg" if angle == "required" else ""))
    rate = check_rate(table, rate_hz, time_col=cols.time)
    u = np.array(numeric_column(table, cols.pressure), dtype=float)  # copies: Parquet columns may be read-only
    y = np.array(numeric_column(table, cols.sensor), dtype=float)
    has_angle = angle == "required" or (angle == "optional" and cols.angle in table.columns)
    x = np.array(numeric_column(table, cols.angle), dtype=float) if has_angle else None
    if table.num_rows < min_rows:
        raise DataFileError(f"{table.path}: {table.num_rows} rows; at least {min_rows} are needed "
                            f"({min_rows / rate:g} s at {rate:g} Hz)")
    lines = tuple(table.line_numbers) if table.line_numbers else None
    return Record(u, y, x, 1.0 / float(rate), Path(path), lines)


def _check_rate_hz(rate_hz) -> float:
    """The sample rate as a float: a real number of Hz (a 0-d array or a Fraction too), finite and > 0
    (not a bool, a string or an array of several values)."""
    r = real_or_nan(rate_hz)
    if not (math.isfinite(r) and r > 0):
        raise ConfigError(f"rate_hz must be a finite real number of Hz > 0 (e.g. 25.0; not a bool or a "
                          f"string), got {type(rate_hz).__name__}: {rate_hz!r}"[:300])
    return r


def read_training_log(path, *, rate_hz: float = SAMPLE_RATE_HZ, columns: LogColumns | None = None,
                      valid_fraction: float = VALID_FRACTION) -> TrainingData:
    """A user's training log (:func:`read_log` with the angle column) split by :func:`split_record`."""
    cols = columns or LogColumns()
    rate_hz = _check_rate_hz(rate_hz)
    f = _check_valid_fraction(valid_fraction)  # an option error before the file is read
    rec = read_log(path, rate_hz=rate_hz, columns=cols, angle="required", min_rows=MIN_TRAIN_ROWS)
    return split_record(rec, f, {"kind": "file", "path": str(path), "columns": cols.to_json(),
                                 "rate_hz": float(rate_hz)})


def check_pressure_range(record: Record, lo: float, hi: float, column: str = "pressure_kpa") -> None:
    """Refuse (never clip) pressures outside the models' trained range ``[lo, hi]`` kPa, naming the row."""
    if not all(is_finite_real(v) for v in (lo, hi)) or lo > hi:
        raise ConfigError(f"the trained range must be finite with low <= high, got [{lo!r}, {hi!r}] kPa")
    u = record.pressure_kpa
    bad = np.flatnonzero(~((u >= lo) & (u <= hi)))  # NaN is outside every range
    if bad.size:
        i = int(bad[0])
        where = f"{record.path}: " if record.path is not None else ""
        raise DataFileError(f"{where}{record.where(i)} column '{column}' is {u[i]:g} kPa, outside the trained range "
                            f"{lo:g}-{hi:g} kPa (refused, not clipped)")


def check_sensor_column(record: Record, domain, column: str = "sensor_v") -> None:
    """Refuse sensor voltages outside ``domain`` (``SoftRobotModels.sensor_domain_v``; ``None``: no check), naming the row."""
    from .softrobot_estimators import sensor_domain_message

    if domain is None:
        return
    y = record.sensor_v
    bad = np.flatnonzero(np.isfinite(y) & ~((y >= domain[0]) & (y <= domain[1])))  # NaN: validate_record's
    if bad.size:
        i = int(bad[0])
        where = f"{record.path}: " if record.path is not None else ""
        raise DataFileError(f"{where}{record.where(i)} column '{column}' is {sensor_domain_message(float(y[i]), domain)}")


def check_log_output(path, option: str = "--out") -> Path:
    """Validate where :func:`write_log` will write (before simulating): .csv or .parquet, new or an
    earlier log export (a time, pressure and sensor header), never another file."""
    from ..outputs import check_table_output, check_table_suffix

    path = check_table_suffix(path, option)
    d = LogColumns()
    heads = ([d.time, d.pressure, d.sensor], [d.time, d.pressure, d.sensor, d.angle])
    return check_table_output(path, option, lambda n: n in heads, "a log export")


def write_log(path, record: Record, columns: LogColumns | None = None, source: str = "") -> Path:
    """Write a record as a log :func:`read_log` reads back bit for bit (CSV: shortest round-trip
    ``repr`` of every float; Parquet: float64 columns). Atomic: a temporary file renamed into place.

    Columns: time (``i * dt_s``), pressure, sensor and, when the record has them, the angle labels.
    The file carries bayesense's marker (:func:`bayesense.tables.write_table`; ``source``: what wrote it).
    """
    if not all(hasattr(record, a) for a in ("time_s", "pressure_kpa", "sensor_v", "camera_deg")):
        raise ConfigError(f"write_log(path, record): record must be a Record (read_log, simulated_log), got "
                          f"{type(record).__name__}: {record!r}"[:300])
    if columns is not None and not isinstance(columns, LogColumns):
        raise ConfigError(f"columns must be a LogColumns, got {columns!r}"[:300])
    cols = columns or LogColumns()
    data = {cols.time: record.time_s, cols.pressure: record.pressure_kpa, cols.sensor: record.sensor_v}
    if record.camera_deg is not None:
        data[cols.angle] = record.camera_deg
    return write_columns(path, data, source=source)


def write_columns(path, data: dict[str, np.ndarray], source: str = "") -> Path:
    """Equal-length float64 columns to a .csv or .parquet file, atomically (:func:`bayesense.tables.write_table`)."""
    from ..tables import write_table

    path = Path(path)
    if path.suffix.lower() not in (".csv", ".txt", ".parquet", ".pq"):
        raise ConfigError(f"{path}: write a .csv or a .parquet file (got {path.suffix or 'no extension'!r})")
    return write_table(path, {k: np.asarray(v, dtype=np.float64) for k, v in data.items()}, source=source)


def require_rate_match(record: Record, model_rate_hz: float) -> None:
    """The models are discrete-time at their training rate: a log at another rate is refused."""
    if not (is_finite_real(model_rate_hz) and model_rate_hz > 0):
        raise ConfigError(f"the models' rate must be a finite number > 0 Hz, got {model_rate_hz!r}")
    if abs(record.rate_hz - float(model_rate_hz)) > 1e-9 * float(model_rate_hz):
        where = f"{record.path}: " if record.path is not None else ""
        raise ConfigError(f"{where}the log is at {record.rate_hz:g} Hz but the models were trained at "
                          f"{float(model_rate_hz):g} Hz; filter a log at the models' rate (--rate)")

