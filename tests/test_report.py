"""The HTML report, rendered in a real headless browser (Debian's chromium)."""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import numpy as np
import pytest
from conftest import run_d4d

from datasets4d import create_dataset, ingest, open_dataset
from datasets4d.analysis.report import write_report

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
needs_browser = pytest.mark.skipif(CHROMIUM is None, reason="chromium not installed (make env installs it)")
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
CHECK = """<script>window.addEventListener("load", function () {
  var imgs = Array.from(document.images);
  var ok = imgs.filter(function (i) { return i.complete && i.naturalWidth > 0; });
  var d = document.createElement("div"); d.id = "imgcheck"; d.textContent = ok.length + "/" + imgs.length;
  document.body.appendChild(d); });</script>"""


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    ds = str(root / "ds")
    ingest(["synthetic://tabletop?episodes=3&frames=12&seed=5&size=128x96&gt=flow,sceneflow"], ds, progress=False)
    r = run_d4d("stats", ds, "--report", str(root / "rep"))
    assert r.returncode == 0, r.stderr
    return root / "rep"


def _browser(tmp_path, *args, timeout=60):
    return subprocess.run(
        [CHROMIUM, *FLAGS, f"--user-data-dir={tmp_path / 'profile'}", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_report_files(report_dir):
    names = {p.name for p in report_dir.iterdir()}
    assert {
        "index.html",
        "stats.json",
        "dataset_stats.json",
        "groups.png",
        "depth.png",
        "flow.png",
        "motion.png",
        "state_action.png",
    } <= names
    assert len([n for n in names if n.startswith("thumb_")]) == 3
    page = (report_dir / "index.html").read_text()
    for src in re.findall(r'<img class="plot" src="([^"]+)"', page):
        assert (report_dir / src).stat().st_size > 1000, src
    assert json.loads((report_dir / "stats.json").read_text())["observation.state"]["count"] == [36]


@needs_browser
def test_report_renders_in_chromium(report_dir, tmp_path):
    shot = tmp_path / "shot.png"
    r = _browser(tmp_path, f"--screenshot={shot}", "--window-size=1200,2000", (report_dir / "index.html").as_uri())
    assert shot.exists(), r.stderr[-2000:]
    import cv2

    img = cv2.imread(str(shot))
    assert img.shape[:2] == (2000, 1200)
    non_white = (img < 235).any(axis=2).mean()
    colourful = (img.max(axis=2).astype(int) - img.min(axis=2) > 40).mean()  # plots and thumbnails, not just text
    assert non_white > 0.05 and colourful > 0.02, (non_white, colourful)
    # every <img> loaded (naturalWidth > 0), checked by a script in a copy of the page
    check = report_dir / "check.html"
    check.write_text((report_dir / "index.html").read_text().replace("</body>", CHECK + "</body>"))
    dom = _browser(tmp_path, "--virtual-time-budget=5000", "--dump-dom", check.as_uri()).stdout
    check.unlink()
    m = re.search(r'<div id="imgcheck">(\d+)/(\d+)</div>', dom)
    assert m, dom[-500:]
    assert m.group(1) == m.group(2) and int(m.group(2)) >= 8


@needs_browser
def test_empty_dataset_report_says_empty(tmp_path):
    ds = str(tmp_path / "empty")
    create_dataset(ds)
    index = write_report(open_dataset(ds), str(tmp_path / "rep"))
    assert "This dataset is empty" in index.read_text()
    shot = tmp_path / "empty.png"
    _browser(tmp_path, f"--screenshot={shot}", "--window-size=800,400", index.as_uri())
    import cv2

    img = cv2.imread(str(shot))
    assert (img < 235).any(axis=2).mean() > 0.005  # the heading and the notice are drawn
    dom = _browser(tmp_path, "--dump-dom", index.as_uri()).stdout
    assert 'id="empty"' in dom and "empty" in dom
    assert np.all([not p.name.endswith(".png") for p in (tmp_path / "rep").iterdir()])
