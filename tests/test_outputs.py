"""Tests of bayesense.outputs and the atomic writers: what may be written over, and what is refused.

Reference answers are the rules of the module docstring: a file bayesense wrote (recognized by its
content) may be replaced; a folder, a device, another program's file or an input is refused with
OutputPathError and left byte for byte as it was; a link is written through; a replaced file keeps
its permissions; model files carry a checksum of their tensors that a changed byte fails.
"""

from __future__ import annotations

import json
import os
import stat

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
    with pytest.raises(OutputPathError, match="is also an input"):
        O.check_json_output(ours, inputs=[tmp_path / "x", ours])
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
