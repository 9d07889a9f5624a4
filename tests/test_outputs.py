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


def ours_json(path, **extra):
    path.write_text(json.dumps({"bayesense_version": "0", **extra}))
    return path


def test_json_outputs(tmp_path):
    new = tmp_path / "sub" / "new.json"
    assert O.check_json_output(new) == new and not new.parent.exists()  # nothing is created by the check
    ours = ours_json(tmp_path / "ours.json")
    assert O.check_json_output(ours) == ours
    empty = tmp_path / "empty.json"
    empty.write_text("")
    assert O.check_json_output(empty) == empty
    for name, text in (("notes.txt", "my notes"), ("other.json", json.dumps({"a": 1})), ("list.json", "[1, 2]")):
        f = tmp_path / name
        f.write_text(text)
        with pytest.raises(OutputPathError, match="is not a JSON result written by bayesense"):
            O.check_json_output(f)
        assert f.read_text() == text
    with pytest.raises(OutputPathError, match="is a folder"):
        O.check_json_output(tmp_path)
    with pytest.raises(OutputPathError, match="not a regular file"):
        O.check_json_output("/dev/null")
    with pytest.raises(OutputPathError, match="empty one"):
        O.check_json_output("")
    with pytest.raises(OutputPathError, match="is an input of this command"):
        O.check_json_output(ours, inputs=[tmp_path / "x", ours])
    models = tmp_path / "models"
    models.mkdir()
    manifest = ours_json(models / "models.json")  # even a file bayesense wrote, inside an input folder
    with pytest.raises(OutputPathError, match="is inside an input of this command"):
        O.check_json_output(manifest, inputs=[models])
    with pytest.raises(OutputPathError, match="is inside an input"):
        O.check_json_output(models / "new.json", inputs=[models])
    f = tmp_path / "plain"
    f.write_text("x")
    with pytest.raises(OutputPathError, match="is a file, so the folder"):
        O.check_json_output(f / "y.json")


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs /proc")
def test_unwritable_place_is_refused_at_the_check():
    """/proc takes no new files, even for root: the check fails at once, naming the place."""
    with pytest.raises(OutputPathError, match="cannot write into /proc"):
        O.check_json_output("/proc/no-such-folder/x.json")
    with pytest.raises(OutputPathError, match="cannot write into /proc"):
        O.check_report_output("/proc/no-such-folder/report")


def test_links_are_written_through_and_modes_kept(tmp_path):
    real = ours_json(tmp_path / "real.json")
    real.chmod(0o600)
    link = tmp_path / "link.json"
    link.symlink_to(real)
    assert O.check_json_output(link) == real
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
    assert O.check_results_output(d, "viscosity.json", ["fig.png"]) == d  # other files: fine
    (d / "fig.png").write_bytes(b"someone's figure")
    with pytest.raises(OutputPathError, match="holds a fig.png that bayesense did not write"):
        O.check_results_output(d, "viscosity.json", ["fig.png"])
    ours_json(d / "viscosity.json")  # beside bayesense's result, the figure is bayesense's
    assert O.check_results_output(d, "viscosity.json", ["fig.png"]) == d
    (d / "viscosity.json").write_text("{}")
    with pytest.raises(OutputPathError, match="holds a viscosity.json"):
        O.check_results_output(d, "viscosity.json", ["fig.png"])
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


def test_tables_are_ours_by_header(tmp_path):
    pred = O.table_with_header(lambda n: n == ["a", "b"])
    f = tmp_path / "t.csv"
    f.write_text("a,b\n1,2\n")
    assert pred(f)
    f.write_text("a,c\n1,2\n")
    assert not pred(f)
    f.write_bytes(b"\x00\xff\xfe binary")
    assert not pred(f)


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
    assert O.is_bayesense_json(old_estimate)
    mine = tmp_path / "mine.json"
    mine.write_text(json.dumps({"experiment": "viscosity", "my": "notes"}))
    assert not O.is_bayesense_json(mine)
    manifest = tmp_path / "models.json"  # a soft-robot model manifest is not a result
    manifest.write_text(json.dumps({"format": "bayesense.softrobot-models", "experiment": "softrobot",
                                    "files": {}, "info": {"bayesense_version": "0"}}))
    assert not O.is_bayesense_json(manifest)


def test_links_that_cannot_be_followed_are_refused_at_the_check(tmp_path):
    loop = tmp_path / "loop.json"
    loop.symlink_to(loop)
    with pytest.raises(OutputPathError, match="symbolic link loop"):
        O.check_json_output(loop)
    dangling = tmp_path / "later"
    dangling.symlink_to(tmp_path / "no-such-folder")
    with pytest.raises(OutputPathError, match="which does not exist"):
        O.check_report_output(dangling)
    with pytest.raises(OutputPathError, match="which does not exist"):
        O.check_json_output(dangling / "x.json")
    ok = tmp_path / "to-new-file.json"  # a dangling link to a file in an existing folder: its target is made
    ok.symlink_to(tmp_path / "target.json")
    assert O.check_json_output(ok) == tmp_path / "target.json"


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
    assert O.check_results_output(d, "softrobot.json", ["fig8_data.png"]) == d
    (d / "fig10_estimates.png").write_bytes(b"\x89PNG\r\n\x1a\n someone else's")
    with pytest.raises(OutputPathError, match="fig10_estimates.png that bayesense did not write"):
        O.check_results_output(d, "softrobot.json", ["fig8_data.png", "fig10_estimates.png"])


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
