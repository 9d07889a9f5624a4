"""Tests of bayesense.report: self-contained HTML reports written atomically.

Reference answers: the embedded base64 images decode to the exact bytes of the figures, the
copies beside index.html are byte-identical, config.json equals the config (and the version), the versions are the
imported packages' own; a failure at any point leaves the previous report (or nothing) and no
temporary folders. A headless Chromium renders the page (skipped where Chromium is absent) and the
figure's colour appears in the screenshot.
"""

from __future__ import annotations

import base64
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from bayesense import report as R
from bayesense.experiments.viscosity import RunResult, StepRecord

CHROMIUM = Path("/usr/bin/chromium")


def red_png(path: Path, size=(4, 3)) -> Path:
    """A figure that is one pure-red square (easy to find in a screenshot)."""
    from bayesense.plots import _plt

    plt = _plt()
    fig, ax = plt.subplots(figsize=size)
    ax.add_patch(plt.Rectangle((0, 0), 1, 1, color=(1.0, 0.0, 0.0)))
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("x [a.u.]")
    ax.set_ylabel("y [a.u.]")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=60)
    plt.close(fig)
    return path


def leftovers(parent: Path):
    return sorted(p.name for p in parent.iterdir() if p.name.startswith((".tmp-", ".old-")))


def embedded_images(html: str) -> list[bytes]:
    return [base64.b64decode(m) for m in re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', html)]


@pytest.fixture
def figs(tmp_path):
    a = red_png(tmp_path / "figs" / "a.png")
    b = red_png(tmp_path / "figs" / "b.png", size=(3, 3))
    return a, b


def sections(a, b, missing=None):
    return [
        R.Section("First <section> & co", "Paragraph one.\n\nParagraph <two>.",
                  table=(["name", "value"], [["pi", 3.14159265], ["n", 7], ["<b>", "x&y"]]),
                  images=[("Caption A", a)]),
        R.Section("Second", images=[("Caption B", b)] + ([("Missing", missing)] if missing else [])),
    ]


def test_write_report_contents(tmp_path, figs):
    a, b = figs
    out = tmp_path / "reports" / "r1"
    cfg = {"seed": 3, "strategy": "active", "path": Path("/x/y"), "nested": {"k": [1, 2]}}
    idx = R.write_report(out, "Title <1>", sections(a, b, missing=tmp_path / "figs" / "nope.png"), cfg,
                         summary="All good & done.")
    assert idx == out / "index.html"
    html = idx.read_text(encoding="utf-8")
    # both figures embedded byte-for-byte, the missing one skipped
    assert embedded_images(html) == [a.read_bytes(), b.read_bytes()]
    assert "Missing" not in html and "nope.png" not in html
    assert (out / "a.png").read_bytes() == a.read_bytes() and (out / "b.png").read_bytes() == b.read_bytes()
    assert sorted(p.name for p in out.iterdir()) == ["a.png", "b.png", "config.json", "index.html"]
    # text is escaped, tables formatted
    assert "Title &lt;1&gt;" in html and "First &lt;section&gt; &amp; co" in html
    assert "<p>Paragraph one.</p><p>Paragraph &lt;two&gt;.</p>" in html
    assert "<td>3.142</td>" in html and "<td>&lt;b&gt;</td><td>x&amp;y</td>" in html
    assert "All good &amp; done." in html
    # the configuration and the versions
    assert json.loads((out / "config.json").read_text()) == {**json.loads(json.dumps(cfg, default=str)),
                                                             "result": "report config",
                                                             "bayesense_version": R.__version__}
    assert "&quot;strategy&quot;: &quot;active&quot;" in html
    assert f"<td>torch</td><td>{torch.__version__}</td>" in html
    assert f"<td>numpy</td><td>{np.__version__}</td>" in html
    assert leftovers(out.parent) == []


def test_figures_with_the_same_name_are_both_kept(tmp_path):
    a = red_png(tmp_path / "one" / "fig.png")
    b = red_png(tmp_path / "two" / "fig.png", size=(2, 2))
    out = tmp_path / "rep"
    html = R.write_report(out, "t", [R.Section("s", images=[("A", a), ("B", b)])], {}).read_text()
    assert embedded_images(html) == [a.read_bytes(), b.read_bytes()]
    files = sorted(p.name for p in out.glob("*.png"))
    assert len(files) == 2
    assert {(out / f).read_bytes() for f in files} == {a.read_bytes(), b.read_bytes()}
    for f in files:
        assert f"(file: {f})" in html


def test_replacing_a_report(tmp_path, figs):
    """The old report's files go (its figures that the new report lacks included); a file another
    program put in the folder stays, byte for byte."""
    a, b = figs
    out = tmp_path / "rep"
    R.write_report(out, "old", sections(a, b), {"v": 1})
    (out / "notes.txt").write_text("the user's own file")
    R.write_report(out, "new", [R.Section("only", "text")], {"v": 2})
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "index.html", "notes.txt"]
    assert "<h1>new</h1>" in (out / "index.html").read_text()
    assert (out / "notes.txt").read_text() == "the user's own file"
    assert leftovers(tmp_path) == []


def test_a_report_never_overwrites_what_bayesense_did_not_write(tmp_path, figs):
    from bayesense.errors import OutputPathError

    a, b = figs
    # a folder with another program's index.html (or config.json) is refused, untouched
    for name in ("index.html", "config.json"):
        d = tmp_path / f"site-{name}"
        d.mkdir()
        (d / name).write_text("<html>my site</html>")
        article = "an" if name == "index.html" else "a"
        with pytest.raises(OutputPathError, match=f"holds {article} {name} that bayesense did not write"):
            R.write_report(d, "t", sections(a, b), {})
        assert sorted(p.name for p in d.iterdir()) == [name]
        assert (d / name).read_text() == "<html>my site</html>"
    # a file where the folder should be
    f = tmp_path / "notes.txt"
    f.write_text("notes")
    with pytest.raises(OutputPathError, match="is a file, not a folder"):
        R.write_report(f, "t", sections(a, b), {})
    assert f.read_text() == "notes"
    # a figure whose name another program's file holds is written under another name
    d = tmp_path / "mixed"
    d.mkdir()
    (d / "a.png").write_bytes(b"someone else's picture")
    html = R.write_report(d, "t", sections(a, b), {}).read_text()
    assert (d / "a.png").read_bytes() == b"someone else's picture"
    assert (d / "a-2.png").read_bytes() == a.read_bytes() and "(file: a-2.png)" in html
    # ... and a second report into the same folder replaces its own a-2.png, not the other file
    R.write_report(d, "t2", sections(a, b), {})
    assert (d / "a.png").read_bytes() == b"someone else's picture"
    assert sorted(p.name for p in d.iterdir()) == ["a-2.png", "a.png", "b.png", "config.json", "index.html"]


@pytest.mark.parametrize("where", ["versions", "copy", "config"])
def test_failure_leaves_no_partial_output(tmp_path, figs, monkeypatch, where):
    a, b = figs
    out = tmp_path / "rep"

    def boom(*args, **kw):
        raise OSError("disk full (simulated)")

    if where == "versions":
        monkeypatch.setattr(R, "versions", boom)
    elif where == "copy":
        monkeypatch.setattr(R.shutil, "copy2", boom)
    else:
        real_dumps = R.json.dumps
        calls = {"n": 0}

        def dumps_then_fail(*args, **kw):  # the second dump is config.json, after index.html was written
            calls["n"] += 1
            if calls["n"] == 2:
                raise OSError("disk full (simulated)")
            return real_dumps(*args, **kw)

        monkeypatch.setattr(R.json, "dumps", dumps_then_fail)
    with pytest.raises(OSError, match="simulated"):
        R.write_report(out, "t", sections(a, b), {"seed": 1})
    assert not out.exists()
    assert leftovers(tmp_path) == []
    monkeypatch.undo()
    # ... and a failure while replacing keeps the previous report intact
    R.write_report(out, "previous", sections(a, b), {"seed": 0})
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    monkeypatch.setattr(R, "versions", boom)
    with pytest.raises(OSError):
        R.write_report(out, "t", sections(a, b), {"seed": 1})
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert leftovers(tmp_path) == []


def test_atomic_write_text(tmp_path, monkeypatch):
    p = tmp_path / "sub" / "x.json"
    R.atomic_write_text(p, "one")
    R.atomic_write_text(p, "two")
    assert p.read_text() == "two"
    real_replace = R.os.replace

    def fail(*a):
        raise OSError("simulated")

    monkeypatch.setattr(R.os, "replace", fail)
    with pytest.raises(OSError):
        R.atomic_write_text(p, "three")
    monkeypatch.setattr(R.os, "replace", real_replace)
    assert p.read_text() == "two"
    assert sorted(q.name for q in p.parent.iterdir()) == ["x.json"]


def _run(with_signals=False):
    steps = []
    for t, (m, v) in enumerate([(1.4, 0.8), (1.2, 0.5), (1.45, 0.3)], start=1):
        s = StepRecord(t, 0.5 + 0.1 * t, -5.0 * t, m, v, 12.5 * t, 1.0)
        if with_signals:
            s.times = np.linspace(0, 8, 50)
            s.commanded_angle = np.sin(s.times)
            s.tactile = np.cos(s.times)
        steps.append(s)
    return RunResult("active", 1.47, (1.5, 1.0), steps, 0)


@pytest.mark.parametrize("with_signals", [False, True])
def test_viscosity_run_report(tmp_path, with_signals):
    idx = R.viscosity_run_report(tmp_path / "run", _run(with_signals), {"viscosity_cst": 30.0, "steps": 3})
    html = idx.read_text()
    assert len(embedded_images(html)) == (2 if with_signals else 1)
    assert "<td>3</td><td>0.8</td><td>-15</td><td>1.45</td><td>0.5477</td>" in html  # step 3 row
    assert "true 1.470" in html
    assert json.loads((tmp_path / "run" / "config.json").read_text()) == {"viscosity_cst": 30.0, "steps": 3,
                                                                        "result": "report config",
                                                                        "bayesense_version": R.__version__}
    assert leftovers(tmp_path) == []


def test_viscosity_benchmark_report(tmp_path):
    fig = red_png(tmp_path / "bench" / "fig4_variance.png")
    res = {"paper": {"mse_final": {"active": 0.48}},
           "strategies": {"active": {"trials": 2, "mse_final": 0.4, "variance_per_step": [0.9, 0.2],
                                     "coverage_95": 1.0, "select_ms_median": 30.0}},
           "speed": {"active_select_ms_median": 30.0, "belief_update_ms_median": 0.5, "ours_ratio_min": 0.999,
                     "ours_ms_median": 40.0},
           "landscape": {"broad": {"max_mi": 0.1, "median_mi": 0.02, "max_over_median": 5.0, "argmax": [0.4, -1.0]}},
           "figures": {"fig4_variance": "fig4_variance.png", "fig5_landscapes": "fig5_landscapes.png"},
           "steps_to_match": 7, "config": {"steps": 2}}
    html = R.viscosity_benchmark_report(tmp_path / "rep", res, tmp_path / "bench").read_text()
    assert embedded_images(html) == [fig.read_bytes()]  # fig5 is missing on disk: skipped
    assert "steps_to_match = 7" in html and "Fig. 4" in html
    assert "Landscape argmax" not in html  # no sweep in the result: no section
    res["landscape_sweep"] = {"grid": 5, "variances": [0.2], "gp": [
        {"mean": m, "variance": 0.2, "argmax": [f, a]} for m, f, a in ((0.0, 0.93, 2.0), (1.0, 0.95, 4.0), (3.0, 1.1, 22.0))]}
    html = R.viscosity_benchmark_report(tmp_path / "rep2", res, tmp_path / "bench").read_text()
    assert "Landscape argmax over beliefs" in html
    assert "0.930 … 0.950" in html and "+2.0 … +4.0" in html  # one value where the span is one
    assert "<td>1.100</td>" in html and "<td>+22.0</td>" in html


# ------------------------------------------------------------------------------------------------
# the page in a browser
# ------------------------------------------------------------------------------------------------
@pytest.mark.skipif(not CHROMIUM.exists(), reason="needs /usr/bin/chromium")
def test_report_renders_in_headless_chromium(tmp_path, figs):
    from matplotlib.image import imread

    a, b = figs
    idx = R.write_report(tmp_path / "rep", "Rendered report", sections(a, b), {"seed": 0})
    shot = tmp_path / "shot.png"
    cmd = [str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
           "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-dev-shm-usage",
           f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}", "--window-size=1200,2000",
           idx.resolve().as_uri()]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert shot.exists(), p.stderr[-2000:]
    img = imread(shot)[..., :3]
    assert img.shape[:2] == (2000, 1200)
    assert img.std() > 0.05  # not blank
    dark = (img.max(-1) < 0.3).mean()  # text and rules
    red = ((img[..., 0] > 0.9) & (img[..., 1] < 0.1) & (img[..., 2] < 0.1)).mean()  # the embedded figures
    assert dark > 1e-4 and red > 1e-3, (dark, red)
    shutil.rmtree(tmp_path / "profile", ignore_errors=True)


def test_write_report_checks_its_arguments_and_writes_strict_json(tmp_path):
    import json as _json

    from bayesense.errors import ConfigError
    from bayesense.report import Section, write_report

    sec = [Section("s", "text")]
    for args in ((None, sec, {}), ("t", None, {}), ("t", sec, [1, 2]), ("t", [1], {})):
        with pytest.raises(ConfigError):
            write_report(tmp_path / "r", *args)
    assert not (tmp_path / "r").exists()  # refused before any folder is made
    write_report(tmp_path / "r", "t", sec, {"a": float("nan"), "b": [1.0, float("inf")], "c": 2.5})
    text = (tmp_path / "r" / "config.json").read_text()
    cfg = _json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))
    assert (cfg["a"], cfg["b"], cfg["c"]) == (None, [1.0, None], 2.5)
