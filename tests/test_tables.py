"""Tests of bayesense.tables: reading user CSV / Parquet files, and messages naming row and column.

Reference answers: the values written (``write_csv`` uses ``repr`` of float64, which round-trips
exactly; Parquet stores float64 exactly), so a round trip must be bit-for-bit; and for bad files,
the row (1-based data row, plus the file line for CSV) and column of the first bad cell.
"""

from __future__ import annotations

import numpy as np
import pytest

from bayesense.errors import ConfigError, DataFileError
from bayesense.tables import (
    check_rate,
    numeric_column,
    read_table,
    read_viscosity_observations,
    read_viscosity_training_table,
    require_columns,
    write_csv,
)


def write(tmp_path, text, name="t.csv"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_write_csv_read_table_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    cols = {"a": rng.standard_normal(50), "b": rng.uniform(-1e-300, 1e300, 50), "c,quoted \"name\"": np.arange(50.0),
            "tiny": np.full(50, 5e-324)}
    path = write_csv(tmp_path / "x.csv", cols)
    t = read_table(path)
    assert t.columns == list(cols) and t.num_rows == 50
    for k, v in cols.items():
        got = numeric_column(t, k)
        assert got.dtype == np.float64
        np.testing.assert_array_equal(got, v)  # repr(float) round-trips exactly
    assert not list(tmp_path.glob(".tmp-*"))


def test_write_csv_refuses_ragged_columns(tmp_path):
    with pytest.raises(DataFileError, match="different lengths"):
        write_csv(tmp_path / "x.csv", {"a": np.zeros(3), "b": np.zeros(4)})


def test_missing_column_names_it_and_lists_the_file_columns(tmp_path):
    t = read_table(write(tmp_path, "a,b\n1,2\n"))
    with pytest.raises(DataFileError, match=r"missing column\(s\) 'c'.*'a', 'b'"):
        require_columns(t, ["a", "c"])
    with pytest.raises(DataFileError, match="'zz'"):
        numeric_column(t, "zz")


@pytest.mark.parametrize(("cell", "what"), [("abc", "holds 'abc', not a number"), ("", "is empty"),
                                            ("nan", "NaN/inf not allowed"), ("inf", "NaN/inf not allowed"),
                                            ("-inf", "NaN/inf not allowed"),
                                            # float() takes these; a data file holds them by mistake
                                            ("1_000", "holds '1_000', not a number"),
                                            ("\u0661\u0662", "holds '\u0661\u0662', not a number"),
                                            ("0x1A", "holds '0x1A', not a number"),
                                            ("True", "holds 'True', not a number")])
def test_bad_cells_name_row_line_and_column(tmp_path, cell, what):
    # a comment line and a blank line: data row 3 is on file line 6
    text = "# logged 2024\nx,y\n1,2\n\n3,4\n5," + cell + "\n7,8\n"
    t = read_table(write(tmp_path, text))
    np.testing.assert_array_equal(numeric_column(t, "x"), [1, 3, 5, 7])
    with pytest.raises(DataFileError) as e:
        numeric_column(t, "y")
    msg = str(e.value)
    assert "row 3 (line 6)" in msg and "column 'y'" in msg and what in msg and "t.csv" in msg


def test_nan_allowed_when_asked(tmp_path):
    t = read_table(write(tmp_path, "x\n1\nnan\n"))
    got = numeric_column(t, "x", allow_nan=True)
    assert got[0] == 1 and np.isnan(got[1])


@pytest.mark.parametrize(("text", "match"), [("", "empty"), ("\n\n   \n", "empty"), ("# only a comment\n", "empty"),
                                             ("a,b,c\n", "header .*no data rows"),
                                             ("a,b\n\n\n", "no data rows")])
def test_empty_and_header_only_files(tmp_path, text, match):
    with pytest.raises(DataFileError, match=match):
        read_table(write(tmp_path, text))


def test_ragged_row_names_row_and_line(tmp_path):
    with pytest.raises(DataFileError, match=r"row 2 \(line 3\) has 3 fields, the header has 2"):
        read_table(write(tmp_path, "a,b\n1,2\n3,4,5\n"))
    with pytest.raises(DataFileError, match=r"row 1 \(line 2\) has 1 fields"):
        read_table(write(tmp_path, "a,b\n1\n"))


def test_other_file_problems(tmp_path):
    with pytest.raises(DataFileError, match="no such file"):
        read_table(tmp_path / "missing.csv")
    with pytest.raises(DataFileError, match="directory"):
        read_table(tmp_path)
    p = tmp_path / "bin.csv"
    p.write_bytes(b"\xff\xfe\x00\x81garbage")
    with pytest.raises(DataFileError, match="UTF-8"):
        read_table(p)
    with pytest.raises(DataFileError, match="duplicate"):
        read_table(write(tmp_path, "a,a\n1,2\n"))
    # a UTF-8 byte-order mark is not part of the first column's name
    p = tmp_path / "bom.csv"
    p.write_bytes("\ufeffa,b\n1,2\n".encode())
    assert read_table(p).columns == ["a", "b"]


def test_check_rate(tmp_path):
    t = read_table(write_csv(tmp_path / "r.csv", {"time_s": np.arange(10) * 0.04, "v": np.zeros(10)}))
    assert check_rate(t, 25.0) == 25.0  # write_csv's file: line 1 the marker, line 2 the header
    with pytest.raises(DataFileError, match=r"row 2 \(line 4\) column 'time_s'.*rate 50 Hz"):
        check_rate(t, 50.0)
    t_bad = np.arange(10) * 0.04
    t_bad[6] += 0.01  # the step into data row 7 (file line 9) is off by 25 %
    t = read_table(write_csv(tmp_path / "r2.csv", {"time_s": t_bad}))
    with pytest.raises(DataFileError, match=r"row 7 \(line 9\) column 'time_s'"):
        check_rate(t, 25.0)
    t_ok = np.arange(10) * 0.04
    t_ok[6] += 0.01 * 0.04  # within the 2 % tolerance
    assert check_rate(read_table(write_csv(tmp_path / "r3.csv", {"time_s": t_ok})), 25.0) == 25.0
    # no time column: nothing to check
    assert check_rate(read_table(write(tmp_path, "v\n1\n2\n")), 25.0) == 25.0
    for bad_rate in (0.0, -25.0, float("nan"), float("inf"), "fast", "25", True, None):
        with pytest.raises(ConfigError, match="rate"):
            check_rate(t, bad_rate)
    good = read_table(write_csv(tmp_path / "r4.csv", {"time_s": np.arange(10) * 0.04}))
    assert check_rate(good, np.float32(25.0)) == 25.0 and check_rate(good, 25) == 25.0


def test_check_frame_rate_takes_numbers_only():
    from bayesense.tables import check_frame_rate

    assert check_frame_rate(30) == 30.0 and check_frame_rate(np.float64(12.5)) == 12.5
    for bad in ("30", True, None, 5.0, float("inf")):  # 5 Hz: Nyquist below the 2.9 Hz band edge
        with pytest.raises(ConfigError, match="frame rate"):
            check_frame_rate(bad)


def test_parquet_round_trip_and_errors(tmp_path):
    pa = pytest.importorskip("pyarrow")
    pq = pytest.importorskip("pyarrow.parquet")
    rng = np.random.default_rng(1)
    a, b = rng.standard_normal(20), rng.uniform(0, 1, 20)
    path = tmp_path / "d.parquet"
    pq.write_table(pa.table({"a": a, "b": b, "n": np.arange(20, dtype=np.int64)}), path)
    t = read_table(path)
    assert t.columns == ["a", "b", "n"] and t.num_rows == 20
    np.testing.assert_array_equal(numeric_column(t, "a"), a)
    np.testing.assert_array_equal(numeric_column(t, "b"), b)
    np.testing.assert_array_equal(numeric_column(t, "n"), np.arange(20.0))
    with pytest.raises(DataFileError, match="missing column"):
        numeric_column(t, "c")
    # NaN and null cells, text cells: named by row and column
    pq.write_table(pa.table({"x": [1.0, 2.0, float("nan")], "s": ["1", "two", "3"],
                             "z": pa.array([1.0, None, 3.0])}), tmp_path / "bad.pq")
    t = read_table(tmp_path / "bad.pq")
    with pytest.raises(DataFileError, match="row 3 column 'x'"):
        numeric_column(t, "x")
    with pytest.raises(DataFileError, match="row 2 column 's' holds 'two'"):
        numeric_column(t, "s")
    with pytest.raises(DataFileError, match="row 2 column 'z'"):
        numeric_column(t, "z")
    # a text column of plain numbers reads as numbers; digit grouping, non-ASCII digits and a boolean
    # column are refused, as in a CSV
    pq.write_table(pa.table({"s": [" 1.5", "-2e-3", "7"], "g": ["1", "1_0", "3"], "u": ["1", "2", "\u0663"],
                             "b": [True, False, True]}), tmp_path / "text.pq")
    t = read_table(tmp_path / "text.pq")
    np.testing.assert_array_equal(numeric_column(t, "s"), [1.5, -2e-3, 7.0])
    with pytest.raises(DataFileError, match="row 2 column 'g' holds '1_0'"):
        numeric_column(t, "g")
    with pytest.raises(DataFileError, match="row 3 column 'u'"):
        numeric_column(t, "u")
    with pytest.raises(DataFileError, match="column 'b' holds booleans"):
        numeric_column(t, "b")
    # decimal columns (Parquet from SQL or Spark) are numbers
    import decimal

    pq.write_table(pa.table({"d": pa.array([decimal.Decimal("1.25"), decimal.Decimal("-3.5")], type=pa.decimal128(6, 2))}),
                   tmp_path / "dec.pq")
    np.testing.assert_array_equal(numeric_column(read_table(tmp_path / "dec.pq"), "d"), [1.25, -3.5])
    pq.write_table(pa.table({"x": pa.array([], type=pa.float64())}), tmp_path / "empty.parquet")
    with pytest.raises(DataFileError, match="no data rows"):
        read_table(tmp_path / "empty.parquet")
    (tmp_path / "junk.parquet").write_bytes(b"PAR1 not really")
    with pytest.raises(DataFileError, match="not a readable Parquet"):
        read_table(tmp_path / "junk.parquet")


# ------------------------------------------------------------------------------------------------
# viscosity tables
# ------------------------------------------------------------------------------------------------
def _viscosity_cols(n, rng, theta=None):
    cols = {} if theta is None else {"log10_cst": theta}
    cols.update({"frequency_hz": rng.uniform(0.3, 1.1, n), "angle_deg": rng.uniform(-25, 25, n)})
    y = np.column_stack([rng.uniform(0, 0.2, n) for _ in range(11)])
    y /= y.sum(1, keepdims=True)  # band powers: each row sums to 1
    cols.update({f"y{k}": y[:, k] for k in range(11)})
    return cols


def test_viscosity_training_table(tmp_path):
    rng = np.random.default_rng(2)
    cols = _viscosity_cols(40, rng, theta=rng.choice([0.0, 2.0, 3.0], 40))
    th, act, y = read_viscosity_training_table(write_csv(tmp_path / "train.csv", cols))
    np.testing.assert_array_equal(th, cols["log10_cst"])
    np.testing.assert_array_equal(act, np.column_stack([cols["frequency_hz"], cols["angle_deg"]]))
    np.testing.assert_array_equal(y, np.column_stack([cols[f"y{k}"] for k in range(11)]))
    # viscosity in cSt stands in for log10 cSt
    cst = dict(cols)
    cst["viscosity_cst"] = 10.0 ** cst.pop("log10_cst")
    th2, _, _ = read_viscosity_training_table(write_csv(tmp_path / "cst.csv", cst))
    np.testing.assert_allclose(th2, cols["log10_cst"], rtol=0, atol=4e-16 * 3)
    cst["viscosity_cst"][4] = 0.0
    with pytest.raises(DataFileError, match=r"row 5 \(line 7\) column 'viscosity_cst'"):
        read_viscosity_training_table(write_csv(tmp_path / "cst0.csv", cst))
    few = {k: v[:10] for k, v in cols.items()}
    with pytest.raises(DataFileError, match="at least 30"):
        read_viscosity_training_table(write_csv(tmp_path / "few.csv", few))
    with pytest.raises(DataFileError, match="2 columns"):
        read_viscosity_training_table(write_csv(tmp_path / "train2.csv", cols), action_cols="frequency_hz")
    no_y = {k: v for k, v in cols.items() if k != "y10"}
    with pytest.raises(DataFileError, match="'y10'"):
        read_viscosity_training_table(write_csv(tmp_path / "noy.csv", no_y))


@pytest.mark.parametrize("cell", ["0.0_909", "\u0660.\u0669"])
def test_feature_block_refuses_what_a_single_column_refuses(tmp_path, cell):
    """The feature columns are read in one block (a fast path); a cell float() takes but a data file
    holds by mistake is refused there too, named by row and column, as in any other column."""
    rng = np.random.default_rng(4)
    cols = _viscosity_cols(40, rng, theta=rng.choice([0.0, 2.0, 3.0], 40))
    path = write_csv(tmp_path / "t.csv", cols)
    lines = path.read_text().splitlines()
    head = lines[1].split(",")
    row = lines[2 + 6].split(",")  # data row 7, file line 9
    row[head.index("y3")] = cell
    lines[2 + 6] = ",".join(row)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataFileError, match=r"row 7 \(line 9\) column 'y3' holds"):
        read_viscosity_training_table(path)


def test_viscosity_observations_custom_columns(tmp_path):
    rng = np.random.default_rng(3)
    cols = {"f": rng.uniform(0.3, 1.1, 4), "phi": rng.uniform(-25, 25, 4)}
    y = np.column_stack([rng.uniform(0, 0.2, 4) for _ in range(11)])
    cols.update({f"feat{k}": y[:, k] / y.sum(1) for k in range(11)})
    act, y = read_viscosity_observations(write_csv(tmp_path / "o.csv", cols), action_cols="f, phi",
                                         feature_prefix="feat")
    np.testing.assert_array_equal(act, np.column_stack([cols["f"], cols["phi"]]))
    assert y.shape == (4, 11)


# ------------------------------------------------------------------------------------------------
# viscosity tables, raw form (one row per frame) -- reference: features_from_texels on each sample
# ------------------------------------------------------------------------------------------------
RAW_HEADER = ["sample", "grasp_id", "log10_cst", "frequency_hz", "angle_deg", "time_s", "texel0", "texel1", "texel2"]


def raw_rows(n_samples=3, frames=60, rate=30.0, seed=0):
    """(header, rows of text cells, per-sample texels (T, 3), per-sample (θ, f, φ, grasp)) of a raw file."""
    rng = np.random.default_rng(seed)
    rows, texels, meta = [], [], []
    for k in range(n_samples):
        T = frames[k] if isinstance(frames, list | tuple) else frames
        th, f, phi, g = [0.0, 2.0, 3.0][k % 3], rng.uniform(0.3, 1.1), rng.uniform(-25, 25), k // 2
        t = np.arange(T) / rate
        x = np.round(200 + rng.uniform(20, 60, 3) * np.sin(2 * np.pi * 2 * f * t[:, None] + rng.uniform(0, 6, 3))
                     + 5 * rng.standard_normal((T, 3)))
        texels.append(x)
        meta.append((th, f, phi, g))
        for i in range(T):
            rows.append([f"s{k}", str(g), repr(th), repr(float(f)), repr(float(phi)), repr(float(t[i]))] + [repr(v) for v in x[i].tolist()])
    return list(RAW_HEADER), rows, texels, meta


def raw_text(header, rows):
    return "\n".join(",".join(r) for r in [header, *rows]) + "\n"


def test_raw_form_is_the_tactile_preprocessing_of_each_sample(tmp_path):
    from bayesense.features.tactile import features_from_texels
    from bayesense.tables import read_viscosity_samples

    header, rows, texels, meta = raw_rows(4, frames=[60, 75, 150, 61], rate=25.0)
    s = read_viscosity_samples(write(tmp_path, raw_text(header, rows)), rate_hz=25.0)
    assert s.form == "raw" and s.rate_hz == 25.0
    for k, x in enumerate(texels):
        np.testing.assert_array_equal(s.features[k], features_from_texels(x, 25.0))  # the very function, bit for bit
    np.testing.assert_array_equal(s.theta, [m[0] for m in meta])
    np.testing.assert_array_equal(s.actions, [m[1:3] for m in meta])
    np.testing.assert_array_equal(s.groups, [0, 0, 1, 1])
    np.testing.assert_array_equal(s.first_row, [0, 60, 135, 285])
    # the observation reader takes the same file (no θ needed) and a custom texel prefix / id column
    header2 = ["step" if c == "sample" else c.replace("texel", "pad_") for c in header]
    acts, y = read_viscosity_observations(write(tmp_path, raw_text(header2, rows), "o.csv"), rate_hz=25.0,
                                          texel_prefix="pad_", sample_col="step")
    np.testing.assert_array_equal(y, s.features)
    np.testing.assert_array_equal(acts, s.actions)


def test_raw_form_parquet_equals_csv(tmp_path):
    pa = pytest.importorskip("pyarrow")
    pq = pytest.importorskip("pyarrow.parquet")
    from bayesense.tables import read_viscosity_samples

    header, rows, _, _ = raw_rows(3)
    ref = read_viscosity_samples(write(tmp_path, raw_text(header, rows)))
    cols = {h: [r[j] for r in rows] for j, h in enumerate(header)}
    tab = {h: (v if h == "sample" else np.array(v, dtype=float)) for h, v in cols.items()}
    pq.write_table(pa.table(tab), tmp_path / "r.parquet")
    got = read_viscosity_samples(tmp_path / "r.parquet")
    for a in ("theta", "actions", "features", "groups"):
        np.testing.assert_array_equal(getattr(got, a), getattr(ref, a))


def test_form_detection(tmp_path):
    from bayesense.tables import read_viscosity_samples

    header, rows, _, _ = raw_rows(2)
    both = write(tmp_path, raw_text(header + ["y0"], [r + ["0.1"] for r in rows]), "both.csv")
    with pytest.raises(DataFileError, match="both feature columns.*--form"):
        read_viscosity_samples(both)
    assert read_viscosity_samples(both, form="raw").form == "raw"
    with pytest.raises(DataFileError, match=r"neither the 11 feature columns y0..y10 \(one row per sample\) nor texel columns texel0"):
        read_viscosity_samples(write(tmp_path, "log10_cst,frequency_hz,angle_deg\n0,0.5,0\n", "none.csv"))
    with pytest.raises(ConfigError, match="form"):
        read_viscosity_samples(both, form="bogus")
    with pytest.raises(ConfigError, match="frame rate"):
        read_viscosity_samples(both, rate_hz=5.0)  # Nyquist below the 2.9 Hz band edge


def _mutate(rows, row, col, value):
    rows = [list(r) for r in rows]
    rows[row][RAW_HEADER.index(col)] = value
    return rows


# (how the good file is broken, what the one-line message must say)
RAW_DEFECTS = {
    "missing sample column": (lambda h, r: ([c for c in h if c != "sample"], [x[1:] for x in r]),
                              r"missing column\(s\) 'sample'"),
    "text in a texel": (lambda h, r: (h, _mutate(r, 4, "texel1", "abc")), r"row 5 \(line 6\) column 'texel1' holds 'abc'"),
    "NaN texel": (lambda h, r: (h, _mutate(r, 70, "texel0", "nan")), r"row 71 \(line 72\) column 'texel0' is nan"),
    "empty theta": (lambda h, r: (h, _mutate(r, 2, "log10_cst", "")), r"row 3 \(line 4\) column 'log10_cst' is empty"),
    "wrong rate": (lambda h, r: (h, [x[:5] + [repr(i % 60 / 25.0)] + x[6:] for i, x in enumerate(r)]),
                   r"row 2 \(line 3\) column 'time_s'.*25 Hz.*rate 30 Hz"),
    "time jump": (lambda h, r: (h, _mutate(r, 99, "time_s", "1.5")), r"row 100 \(line 101\) column 'time_s'"),
    "angle changes within a sample": (lambda h, r: (h, _mutate(r, 69, "angle_deg", "5.0")),
                                      r"row 70 \(line 71\) column 'angle_deg' is 5.0 but sample 's1' started with"),
    "theta changes within a sample": (lambda h, r: (h, _mutate(r, 130, "log10_cst", "1.0")),
                                      r"row 131 \(line 132\) column 'log10_cst' is 1.0 but sample 's2'"),
    "grasp changes within a sample": (lambda h, r: (h, _mutate(r, 1, "grasp_id", "7")), r"row 2 \(line 3\) column 'grasp_id'"),
    "sample id reappears": (lambda h, r: (h, _mutate(r, 150, "sample", "s0")),
                            r"row 151 \(line 152\) column 'sample': sample 's0' appears again"),
    "too few frames": (lambda h, r: (h, r[:60] + r[80:]),
                       r"sample 's1' \(row 61 \(line 62\) to row 100 \(line 101\)\) has 40 frame\(s\).*at least 60"),
    "no varying texel": (lambda h, r: (h, [x[:6] + ["3.0"] * 3 if x[0] == "s2" else x for x in r]),
                         r"sample 's2' \(row 121 \(line 122\) to row 180 \(line 181\)\), columns texel0..texel2: .*varying"),
    "header only": (lambda h, r: (h, []), "no data rows"),
}


@pytest.mark.parametrize("defect", list(RAW_DEFECTS))
def test_raw_form_defects_name_row_and_column(tmp_path, defect):
    from bayesense.tables import read_viscosity_samples

    header, rows, _, _ = raw_rows(3)
    read_viscosity_samples(write(tmp_path, raw_text(header, rows), "good.csv"))  # the unbroken file is fine
    breaker, needle = RAW_DEFECTS[defect]
    h, r = breaker(header, rows)
    with pytest.raises(DataFileError, match=needle) as e:
        read_viscosity_samples(write(tmp_path, raw_text(h, r)))
    assert "\n" not in str(e.value) and "t.csv" in str(e.value)


def test_raw_training_needs_30_samples_and_grasp_ids_are_optional(tmp_path):
    from bayesense.tables import read_viscosity_training

    header, rows, _, _ = raw_rows(3)
    with pytest.raises(DataFileError, match="3 samples; at least 30"):
        read_viscosity_training(write(tmp_path, raw_text(header, rows)))
    j = header.index("grasp_id")
    header, rows, _, _ = raw_rows(30, frames=60)
    s = read_viscosity_training(write(tmp_path, raw_text(header[:j] + header[j + 1:], [x[:j] + x[j + 1:] for x in rows])))
    assert s.groups is None and s.features.shape == (30, 11)


def test_feature_form_grasp_ids_and_int_cells(tmp_path):
    from bayesense.tables import read_viscosity_training

    rng = np.random.default_rng(4)
    cols = _viscosity_cols(30, rng, theta=rng.choice([0.0, 2.0, 3.0], 30))
    cols["grasp_id"] = np.repeat(np.array([5, 2, 9]), 10)  # integers are written as integers
    path = write_csv(tmp_path / "g.csv", cols)
    assert path.read_text().splitlines()[2].split(",")[-1] == "5"  # after the marker and the header
    s = read_viscosity_training(path)
    np.testing.assert_array_equal(s.groups, np.repeat([0, 1, 2], 10))  # codes in order of first appearance
    np.testing.assert_array_equal(s.features, np.column_stack([cols[f"y{k}"] for k in range(11)]))


def test_write_table_parquet_round_trip(tmp_path):
    pytest.importorskip("pyarrow")
    from bayesense.tables import write_table

    cols = {"a": np.random.default_rng(5).standard_normal(7), "n": np.arange(7)}
    t = read_table(write_table(tmp_path / "x.parquet", cols))
    np.testing.assert_array_equal(numeric_column(t, "a"), cols["a"])
    np.testing.assert_array_equal(numeric_column(t, "n"), cols["n"])
    assert not list(tmp_path.glob(".tmp-*"))
