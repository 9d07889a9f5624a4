"""Tests of bayesense.outputs and the atomic writers: what may be written over, and what is refused.

Reference answers are the rules of the module docstring: a file bayesense wrote (recognized by its
content) may be replaced; a folder, a device, another program's file or an input is refused with
OutputPathError and left byte for byte as it was; a link is written through; a replaced file keeps
its permissions; model files carry a checksum of their tensors that a changed byte fails.
"""

from __future__ import annotations

import json
import os
import shutil
import stat
from pathlib import Path

import pytest
import torch

from bayesense import outputs as O
from bayesense.errors import ModelFileError, OutputPathError
from bayesense.io import atomic_file, read_bundle, write_bundle
from bayesense.report import atomic_write_text

EST = O.VISCOSITY_ESTIMATE


def ours_json(path, kind=EST, **extra):
    path.write_text(json.dumps({"result": kind, "bayesense_version": "0", **extra}))
    return path


def test_json_outputs(tmp_path):
    new = tmp_path / "sub" / "new.json"
    assert O.check_json_output(new, kind=EST) == new and not new.parent.exists()  # nothing is created by the check
    ours = ours_json(tmp_path / "ours.json")
    assert O.check_json_output(ours, kind=EST) == ours
    empty = tmp_path / "empty.json"
    empty.write_text("")
    assert O.check_json_output(empty, kind=EST) == empty
    for name, text in (("notes.txt", "my notes"), ("other.json", json.dumps({"a": 1})), ("list.json", "[1, 2]")):
        f = tmp_path / name
        f.write_text(text)
        with pytest.raises(OutputPathError, match="is not a viscosity estimate result written by bayesense"):
            O.check_json_output(f, kind=EST)
        assert f.read_text() == text
    with pytest.raises(OutputPathError, match="is a folder"):
        O.check_json_output(tmp_path, kind=EST)
    with pytest.raises(OutputPathError, match="not a regular file"):
        O.check_json_output("/dev/null", kind=EST)
    with pytest.raises(OutputPathError, match="empty one"):
        O.check_json_output("", kind=EST)
    with pytest.raises(OutputPathError, match="is an input of this command"):
        O.check_json_output(ours, inputs=[tmp_path / "x", ours], kind=EST)
    models = tmp_path / "models"
    models.mkdir()
    manifest = ours_json(models / "models.json")  # even a file bayesense wrote, inside an input folder
    with pytest.raises(OutputPathError, match="is inside an input of this command"):
        O.check_json_output(manifest, inputs=[models], kind=EST)
    with pytest.raises(OutputPathError, match="is inside an input"):
        O.check_json_output(models / "new.json", inputs=[models], kind=EST)
    f = tmp_path / "plain"
    f.write_text("x")
    with pytest.raises(OutputPathError, match="is a file, so the folder"):
        O.check_json_output(f / "y.json", kind=EST)


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs /proc")
def test_unwritable_place_is_refused_at_the_check():
    """/proc takes no new files, even for root: the check fails at once, naming the place."""
    with pytest.raises(OutputPathError, match="cannot write into /proc"):
        O.check_json_output("/proc/no-such-folder/x.json", kind=EST)
    with pytest.raises(OutputPathError, match="cannot write into /proc"):
        O.check_report_output("/proc/no-such-folder/report")


def test_links_are_written_through_and_modes_kept(tmp_path):
    real = ours_json(tmp_path / "real.json")
    real.chmod(0o600)
    link = tmp_path / "link.json"
    link.symlink_to(real)
    assert O.check_json_output(link, kind=EST) == real
    atomic_write_text(link, json.dumps({"bayesense_version": "1"}))
    assert link.is_symlink() and json.loads(real.read_text())["bayesense_version"] == "1"
    assert stat.S_IMODE(real.stat().st_mode) == 0o600
    fresh = tmp_path / "fresh.json"
    atomic_write_text(fresh, "{}")
    assert stat.S_IMODE(fresh.stat().st_mode) == 0o644


def test_atomic_file_refuses_folders_and_devices(tmp_path):
    for p in (tmp_path, "/dev/null"):
        with pytest.raises(OutputPathError):
            with atomic_file(p):
                pass
    assert os.path.exists("/dev/null") and not os.path.isfile("/dev/null")


def test_results_and_report_folders(tmp_path):
    d = tmp_path / "bench"
    d.mkdir()
    (d / "thesis.tex").write_text("my thesis")
    assert O.check_results_output(d, "viscosity.json", ["fig.png"], kind=O.VISCOSITY_BENCHMARK) == d  # other files: fine
    (d / "fig.png").write_bytes(b"someone's figure")
    with pytest.raises(OutputPathError, match="holds a fig.png that bayesense did not write"):
        O.check_results_output(d, "viscosity.json", ["fig.png"], kind=O.VISCOSITY_BENCHMARK)
    ours_json(d / "viscosity.json", O.VISCOSITY_BENCHMARK)  # beside bayesense's result, the figure is bayesense's
    assert O.check_results_output(d, "viscosity.json", ["fig.png"], kind=O.VISCOSITY_BENCHMARK) == d
    (d / "viscosity.json").write_text("{}")
    with pytest.raises(OutputPathError, match="holds a viscosity.json"):
        O.check_results_output(d, "viscosity.json", ["fig.png"], kind=O.VISCOSITY_BENCHMARK)
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(OutputPathError, match="is a file, not a folder"):
        O.check_report_output(f)
    site = tmp_path / "site"
    site.mkdir()
    (site / "index.html").write_text("<html>mine</html>")
    with pytest.raises(OutputPathError, match="index.html that bayesense did not write"):
        O.check_report_output(site)
    with pytest.raises(OutputPathError, match="would overwrite index.html, an input of this command"):
        O.check_report_output(site, inputs=[site / "index.html"])


def test_tables_are_ours_by_marker_and_header(tmp_path):
    """A table is bayesense's by its first line, the marker every bayesense table is written with,
    and then its header; the header alone (a user's file in the documented layout, or an export of a
    version before the marker) is not enough."""
    pred = O.table_with_header(lambda n: n == ["a", "b"])
    f = tmp_path / "t.csv"
    f.write_text("a,b\n1,2\n")
    assert not pred(f)  # the right header, no marker: someone's own file
    f.write_text(f"# {O.table_marker('x')}\na,b\n1,2\n")
    assert pred(f)
    f.write_text(f"# {O.table_marker('x')}\na,c\n1,2\n")
    assert not pred(f)  # bayesense's, but another kind of table
    for comment in ("# my notes", "# bayesense notes", "# bayesense: x"):  # a comment, not the marker
        f.write_text(f"{comment}\na,b\n1,2\n")
        assert not pred(f), comment
    f.write_bytes(b"\x00\xff\xfe binary")
    assert not pred(f)
    f.write_text("")
    assert pred(f)


def test_written_tables_carry_the_marker_and_read_back(tmp_path):
    import numpy as np

    from bayesense.tables import read_table, write_table

    cols = {"a": np.array([0.1, 2.0]), "b": np.array([3, 4])}
    pred = O.table_with_header(lambda n: n == ["a", "b"])
    for name in ("t.csv", "t.parquet"):
        if name.endswith(".parquet"):
            pytest.importorskip("pyarrow")
        p = write_table(tmp_path / name, cols, source="a test")
        assert pred(p) and O.table_mark(p) == (O.table_marker("a test"), ["a", "b"])
        t = read_table(p)
        assert t.columns == ["a", "b"] and t.num_rows == 2
    text = (tmp_path / "t.csv").read_text()
    assert text.startswith("# bayesense ") and text.splitlines()[0].endswith(": a test")
    assert text.splitlines()[1:] == ["a,b", "0.1,3", "2.0,4"]


def test_model_bundles_carry_a_checksum_of_their_tensors(tmp_path):
    p = tmp_path / "m.safetensors"
    t = {"a": torch.randn(5, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)),
         "s": torch.tensor(2.0, dtype=torch.float64), "flag": torch.tensor([True, False]), "none": torch.zeros(0)}
    write_bundle(p, t, {"format": "x", "format_version": 1})
    got, meta = read_bundle(p, "x", 1)
    assert meta == {"format": "x", "format_version": 1}
    assert all(torch.equal(got[k], t[k]) for k in t)
    assert O.is_bayesense_model(p)
    raw = bytearray(p.read_bytes())
    raw[-5] ^= 0x01  # one bit of a tensor value (the data follow the header)
    p.write_bytes(bytes(raw))
    with pytest.raises(ModelFileError, match="corrupt: its tensors do not match the checksum"):
        read_bundle(p, "x", 1)
    other = tmp_path / "other.safetensors"
    other.write_bytes(b"not a model")
    assert not O.is_bayesense_model(other)


def test_the_shipped_viscosity_model_carries_its_checksum():
    from safetensors import safe_open

    from bayesense.experiments import viscosity as V
    from bayesense.io import CHECKSUM_KEY, META_KEY

    with safe_open(str(V.packaged_model_path()), "pt") as f:
        assert CHECKSUM_KEY in json.loads(f.metadata()[META_KEY])
    V.load_sensor_model(V.packaged_model_path())  # and it verifies


def test_reports_written_before_the_generator_tag_are_recognized(tmp_path):
    old = tmp_path / "index.html"
    old.write_text("<!doctype html><html><head><title>t</title></head><body><h1>t</h1>\n"
                   "<p>Generated 2026-12-01T10:00:00 by bayesense 0.1.0.</p></body></html>")
    assert O.is_bayesense_report(old)
    old.write_text("<html><p>Generated by hand, mentioning bayesense</p></html>")
    assert not O.is_bayesense_report(old)


def test_legacy_results_are_ours_and_lookalikes_are_not(tmp_path):
    old_estimate = tmp_path / "run.json"  # an estimate --json of a version before bayesense_version
    old_estimate.write_text(json.dumps({"strategy": "active", "true_log10_cst": 1.5, "prior": {}, "seed": 0,
                                        "steps": []}))
    assert O.is_bayesense_json(old_estimate) and O.is_bayesense_json(old_estimate, O.VISCOSITY_ESTIMATE)
    assert not O.is_bayesense_json(old_estimate, O.SOFTROBOT_FILTER)
    mine = tmp_path / "mine.json"
    mine.write_text(json.dumps({"experiment": "viscosity", "my": "notes"}))
    assert not O.is_bayesense_json(mine)
    manifest = tmp_path / "models.json"  # a soft-robot model manifest is not a result
    manifest.write_text(json.dumps({"format": "bayesense.softrobot-models", "experiment": "softrobot",
                                    "files": {}, "info": {"bayesense_version": "0"}}))
    assert not O.is_bayesense_json(manifest)


# one result of each kind as bayesense wrote them before they recorded "result" (their top-level keys)
LEGACY = {
    O.VISCOSITY_ESTIMATE: {"strategy": "active", "true_log10_cst": 2.0, "density_kg_m3": 1000.0, "prior": {},
                           "seed": 0, "steps": [], "bayesense_version": "0.1.0"},
    O.VISCOSITY_BENCHMARK: {"config": {}, "model": {}, "strategies": {}, "steps_to_match": {}, "landscape": {},
                            "landscape_model": {}, "landscape_sweep": {}, "speed": {}, "paper": {}, "seconds": 1.0,
                            "bayesense_version": "0.1.0", "figures": {}},
    O.SOFTROBOT_FILTER: {"experiment": "softrobot", "methods": {}, "seed": 0, "model": "m", "signals": {},
                         "bayesense_version": "0.1.0"},
    O.SOFTROBOT_BENCHMARK: {"experiment": "softrobot", "bayesense_version": "0.1.0", "methods": {}, "paper": {},
                            "checks": {}, "config": {}, "robustness": None, "models": {}, "seconds": 1.0,
                            "figures": {}},
    O.REPORT_CONFIG: {"viscosity_cst": 30.0, "strategy": "active", "steps": 3, "seed": 0, "model": "default",
                      "observations": None, "bayesense_version": "0.1.0"},
}
LEGACY_LOG_FILTER = {"experiment": "softrobot", "mode": "log", "seed": 0, "model": "m", "data": {}, "time_s": [],
                     "methods": {}, "bayesense_version": "0.1.0"}


def test_a_result_replaces_only_a_result_of_its_own_kind(tmp_path):
    """Every kind written now names itself ("result"); an older one is told by its keys. A writer
    accepts only its own kind (or an empty file) and refuses another kind, naming both, leaving
    the file byte for byte as it was."""
    files = {}
    for kind in O.RESULT_KINDS:
        files[("new", kind)] = ours_json(tmp_path / f"new-{kind}.json", kind)
        files[("old", kind)] = tmp_path / f"old-{kind}.json"
        files[("old", kind)].write_text(json.dumps(LEGACY[kind]))
    files[("old", O.SOFTROBOT_FILTER + " --data")] = tmp_path / "old-log.json"
    files[("old", O.SOFTROBOT_FILTER + " --data")].write_text(json.dumps(LEGACY_LOG_FILTER))
    for (_, has), f in files.items():
        has = has.removesuffix(" --data")
        assert O.json_result_kind(f) == has, f
        for writer in O.RESULT_KINDS:
            assert O.is_bayesense_json(f, writer) == (writer == has), (f, writer)
        for writer in (O.VISCOSITY_ESTIMATE, O.SOFTROBOT_FILTER):
            before = f.read_bytes()
            if writer == has:
                assert O.check_json_output(f, kind=writer) == f
                continue
            what = "a bayesense report's config.json" if has == O.REPORT_CONFIG else f"a bayesense {has} result"
            with pytest.raises(OutputPathError, match=f"exists and is {what}, not a {writer} result; refusing"):
                O.check_json_output(f, kind=writer)
            assert f.read_bytes() == before
    empty = tmp_path / "empty.json"
    empty.write_text("")
    assert all(O.is_bayesense_json(empty, k) for k in O.RESULT_KINDS)
    with pytest.raises(ValueError, match="unknown result kind"):
        O.check_json_output(empty, kind="estimate")
    newer = ours_json(tmp_path / "newer.json", "a kind of a later version")  # named, but not this writer's
    with pytest.raises(OutputPathError, match="is a bayesense a kind of a later version result"):
        O.check_json_output(newer, kind=O.VISCOSITY_ESTIMATE)
    forged = tmp_path / "forged.json"  # a "result" key without bayesense's version is not a result
    forged.write_text(json.dumps({"result": O.VISCOSITY_ESTIMATE}))
    with pytest.raises(OutputPathError, match="is not a viscosity estimate result written by bayesense"):
        O.check_json_output(forged, kind=O.VISCOSITY_ESTIMATE)


def test_a_benchmark_folder_and_a_report_keep_another_kinds_result(tmp_path):
    d = tmp_path / "bench"
    d.mkdir()
    ours_json(d / "viscosity.json", O.VISCOSITY_ESTIMATE)  # an estimate --json saved under the benchmark's name
    with pytest.raises(OutputPathError, match="holds a viscosity.json that is a bayesense viscosity estimate result, "
                                              "not a viscosity benchmark result"):
        O.check_results_output(d, "viscosity.json", [], kind=O.VISCOSITY_BENCHMARK)
    (d / "fig.png").write_bytes(b"\x89PNG not bayesense's")  # nor is a figure beside another kind's result
    ours_json(d / "viscosity.json", O.VISCOSITY_BENCHMARK)
    assert O.check_results_output(d, "viscosity.json", ["fig.png"], kind=O.VISCOSITY_BENCHMARK) == d
    rep = tmp_path / "rep"
    rep.mkdir()
    ours_json(rep / "config.json", O.SOFTROBOT_FILTER)
    (rep / "index.html").write_text(f"<html><head>{O.REPORT_MARK}</head></html>")
    with pytest.raises(OutputPathError, match="holds a config.json that is a bayesense softrobot filter result"):
        O.check_report_output(rep)
    from bayesense import report as R

    with pytest.raises(OutputPathError, match="softrobot filter result"):
        R.write_report(rep, "t", [R.Section("s", "text")], {})
    ours_json(rep / "config.json", O.REPORT_CONFIG)
    R.write_report(rep, "t", [R.Section("s", "text")], {"seed": 1})
    assert json.loads((rep / "config.json").read_text())["result"] == O.REPORT_CONFIG
    (rep / "config.json").write_text(json.dumps(LEGACY[O.REPORT_CONFIG]))  # an older report's config
    assert O.check_report_output(rep) == rep
    (rep / "config.json").write_text("{not json")  # beside a bayesense index: a config of before the version
    assert O.check_report_output(rep) == rep


def test_links_that_cannot_be_followed_are_refused_at_the_check(tmp_path):
    loop = tmp_path / "loop.json"
    loop.symlink_to(loop)
    with pytest.raises(OutputPathError, match="symbolic link loop"):
        O.check_json_output(loop, kind=EST)
    dangling = tmp_path / "later"
    dangling.symlink_to(tmp_path / "no-such-folder")
    with pytest.raises(OutputPathError, match="which does not exist"):
        O.check_report_output(dangling)
    with pytest.raises(OutputPathError, match="which does not exist"):
        O.check_json_output(dangling / "x.json", kind=EST)
    ok = tmp_path / "to-new-file.json"  # a dangling link to a file in an existing folder: its target is made
    ok.symlink_to(tmp_path / "target.json")
    assert O.check_json_output(ok, kind=EST) == tmp_path / "target.json"


def test_outputs_of_one_command_must_not_collide(tmp_path):
    rep = tmp_path / "rep"
    for files, needle in (({"--json": rep / "config.json"}, "writes a file of that name"),
                          ({"--json": rep / "fig.png"}, "writes a file of that name"),
                          ({"--json": rep}, "name the same path"),
                          ({"--json": tmp_path / "e.csv", "--csv": tmp_path / "e.csv"}, "name the same file")):
        with pytest.raises(OutputPathError, match=needle):
            O.check_distinct(files, {"--report": (rep, O.report_uses)})
    O.check_distinct({"--json": rep / "run.json", "--csv": tmp_path / "e.csv"}, {"--report": (rep, O.report_uses)})


def test_a_report_deletes_only_its_own_old_figures(tmp_path):
    """An index.html that names files outside the folder, or files whose bytes are not the images
    it embeds (a user's edit), never makes a report delete them."""
    from bayesense import report as R

    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    rep = tmp_path / "rep"
    rep.mkdir()
    (rep / "mine.png").write_bytes(b"the user's own picture")
    b64 = "iVBORw0KGgo="
    (rep / "index.html").write_text(
        f"<html><head>{O.REPORT_MARK}</head><body>"
        f'<img src="data:image/png;base64,{b64}"><figcaption>x (file: ../victim.txt)</figcaption>'
        f'<img src="data:image/png;base64,{b64}"><figcaption>y (file: mine.png)</figcaption></body></html>')
    R.write_report(rep, "t", [R.Section("s", "text")], {})
    assert victim.read_text() == "keep me"
    assert (rep / "mine.png").read_bytes() == b"the user's own picture"


def test_files_in_output_folders_keep_links_and_modes(tmp_path):
    from bayesense import report as R

    rep = tmp_path / "rep"
    R.write_report(rep, "first", [R.Section("s", "text")], {})
    keep = tmp_path / "keep.html"
    keep.write_text((rep / "index.html").read_text())
    (rep / "index.html").unlink()
    (rep / "index.html").symlink_to(keep)
    (rep / "config.json").chmod(0o600)
    R.write_report(rep, "second", [R.Section("s", "text")], {})
    assert (rep / "index.html").is_symlink() and "<h1>second</h1>" in keep.read_text()
    assert stat.S_IMODE((rep / "config.json").stat().st_mode) == 0o600


def test_figures_are_recognized_by_their_metadata(tmp_path):
    """A benchmark folder interrupted after its figures but before its result file is still
    bayesense's (each figure names bayesense in its PNG metadata); another PNG is not."""
    from bayesense.plots import _plt, _save

    plt = _plt()
    fig, ax = plt.subplots()
    ax.plot([0, 1])
    d = tmp_path / "bench"
    _save(fig, d / "fig8_data.png")
    assert O.is_bayesense_png(d / "fig8_data.png")
    assert O.check_results_output(d, "softrobot.json", ["fig8_data.png"], kind=O.SOFTROBOT_BENCHMARK) == d
    (d / "fig10_estimates.png").write_bytes(b"\x89PNG\r\n\x1a\n someone else's")
    with pytest.raises(OutputPathError, match="fig10_estimates.png that bayesense did not write"):
        O.check_results_output(d, "softrobot.json", ["fig8_data.png", "fig10_estimates.png"],
                               kind=O.SOFTROBOT_BENCHMARK)


@pytest.mark.skipif(not os.path.isdir("/dev/shm"), reason="needs a second file system (/dev/shm)")
def test_a_report_folder_on_another_file_system(tmp_path):
    """Staged beside its files, not in the link's folder: a report into a link to a folder on
    another file system is replaced without a cross-device rename."""
    import tempfile

    from bayesense import report as R

    other = Path(tempfile.mkdtemp(dir="/dev/shm", prefix="bayesense-test-"))
    try:
        if os.stat(other).st_dev == os.stat(tmp_path).st_dev:
            pytest.skip("/dev/shm is on the same file system here")
        link = tmp_path / "rep"
        link.symlink_to(other)
        for title in ("one", "two"):
            R.write_report(link, title, [R.Section("s", "text")], {})
        assert "<h1>two</h1>" in (other / "index.html").read_text()
    finally:
        shutil.rmtree(other, ignore_errors=True)


def test_a_full_disk_is_one_error_naming_the_path(tmp_path, monkeypatch):
    """A write that fails for lack of space (simulated: conftest.fill_the_disk) raises
    OutputPathError "cannot write PATH: No space left on device"; an existing file is left byte for
    byte, no temporary file stays, and no folder the write made is left behind (empty)."""
    import numpy as np

    from bayesense import report as R
    from bayesense.tables import write_table
    from conftest import fill_the_disk

    old = ours_json(tmp_path / "old.json")
    before = old.read_bytes()
    rep = tmp_path / "rep"
    R.write_report(rep, "first", [R.Section("s", "text")], {})
    index = (rep / "index.html").read_bytes()
    fill_the_disk(monkeypatch)
    cases = [
        (old, lambda p: atomic_write_text(p, "{}")),
        (tmp_path / "a" / "b" / "new.json", lambda p: atomic_write_text(p, "{}")),
        (tmp_path / "m" / "model.safetensors",
         lambda p: write_bundle(p, {"t": torch.zeros(3)}, {"format": "x", "format_version": 1})),
        (tmp_path / "d" / "t.csv", lambda p: write_table(p, {"a": np.zeros(3)})),
        (tmp_path / "r" / "s" / "rep", lambda p: R.write_report(p, "t", [R.Section("s", "text")], {})),
        (rep, lambda p: R.write_report(p, "second", [R.Section("s", "text")], {})),
    ]
    for path, write in cases:
        with pytest.raises(OutputPathError, match=f"^cannot write {path}: No space left on device"):
            write(path)
    assert old.read_bytes() == before and (rep / "index.html").read_bytes() == index
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.json", "rep"]  # no folder, no temporary file
    assert sorted(p.name for p in rep.iterdir()) == ["config.json", "index.html"]
