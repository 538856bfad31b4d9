"""Third-party plugins: a package's entry points add a source, an exporter and a codec that `d4d` lists and uses.

The package is a folder plus its ``NAME-0.1.dist-info/`` (METADATA, entry_points.txt) on the
PYTHONPATH of the `d4d` subprocesses; nothing is installed. Beside it sits a broken plugin whose
import fails: it is listed as failed and breaks nothing else.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from conftest import one_line_error, run_d4d

TOY_PLUGIN = '''
"""A third-party datasets4d plugin package: a source of .toy files, an exporter and a codec."""

import dataclasses
import json
from typing import ClassVar

import numpy as np

from datasets4d.codecs.base import FrameCodec
from datasets4d.export.base import Exporter
from datasets4d.format.records import EpisodeData, FrameData
from datasets4d.sources.base import Option, Source


class ToySource(Source):
    kind = "toy"
    description = "toy scenes: a .toy file holds the frame count"
    OPTIONS = (Option("brightness", int, "pixel value of every frame", metavar="V", flag=True),)

    @classmethod
    def can_read(cls, uri):
        return uri.endswith(".toy")

    def episodes(self):
        n = int(open(self.uri).read())
        value = self.options.get("brightness", 128)
        frames = (FrameData(timestamp=t / 10, rgb={"cam0": np.full((24, 32, 3), value, np.uint8)}) for t in range(n))
        yield EpisodeData(name="toy", cameras=["cam0"], frames=frames, fps=10.0, source="toy", source_uri=self.uri)


class ToyExporter(Exporter):
    name = "toyexport"
    description = "one JSON file: episode, frames and first pixel value of each episode"

    def export(self, ds, out, episodes, **options):
        rows = []
        for r in episodes:
            first = ds.read_window(r["episode"], "cam0", 0, 1, ["rgb"])["rgb"][0]
            rows.append([r["episode"], r["num_frames"], int(first[0, 0, 0])])
        (out / "episodes.json").write_text(json.dumps(rows))
        return {"files": 1}


@dataclasses.dataclass(frozen=True)
class InvertCodec(FrameCodec):
    """Lossless toy codec: uint8 HxWx3 frames stored inverted, behind a 4-byte height/width header."""

    name: ClassVar[str] = "invert8"
    max_error: ClassVar[float] = 0.0

    def encode(self, arr):
        h, w = arr.shape[:2]
        return h.to_bytes(2, "little") + w.to_bytes(2, "little") + (255 - arr).tobytes()

    def decode(self, data):
        data = bytes(data)
        h, w = int.from_bytes(data[:2], "little"), int.from_bytes(data[2:4], "little")
        return 255 - np.frombuffer(data[4:], np.uint8).reshape(h, w, 3)
'''


def _package(root, name: str, code: str, entry_points: str) -> None:
    (root / name).mkdir()
    (root / name / "__init__.py").write_text(code)
    info = root / f"{name}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(entry_points)


@pytest.fixture
def plugins_on_path(tmp_path, monkeypatch):
    """A good plugin package (toy source, toyexport exporter) and a broken one, on the subprocesses' path."""
    root = tmp_path / "site"
    root.mkdir()
    _package(
        root,
        "toyplug",
        TOY_PLUGIN,
        "[datasets4d.sources]\ntoy = toyplug:ToySource\n\n[datasets4d.exporters]\ntoyexport = toyplug:ToyExporter\n"
        "\n[datasets4d.codecs]\ninvert8 = toyplug:InvertCodec\n",
    )
    _package(
        root, "brokenplug", "import no_such_module_d4d  # noqa: F401\n", "[datasets4d.sources]\nbroken = brokenplug:X\n"
    )
    monkeypatch.setenv("PYTHONPATH", str(root))
    return tmp_path


def test_plugins_lists_the_third_party_and_the_broken_plugin(plugins_on_path):
    r = run_d4d("plugins", "--json")
    assert r.returncode == 0, r.stderr
    listed = json.loads(r.stdout)
    assert listed["sources"]["toy"] == "toy scenes: a .toy file holds the frame count"
    assert listed["exporters"]["toyexport"].startswith("one JSON file")
    assert listed["codecs"]["invert8"].startswith("Lossless toy codec") and "h264" in listed["codecs"]
    assert listed["sources"]["broken"].startswith("(failed to load: ModuleNotFoundError")
    assert {"video", "synthetic"} <= set(listed["sources"]) and "lerobot" in listed["exporters"]
    text = run_d4d("plugins")
    assert text.returncode == 0, text.stderr
    assert "toy " in text.stdout and "(failed to load:" in text.stdout


def test_third_party_source_and_exporter_work_from_the_cli(plugins_on_path):
    tmp = plugins_on_path
    (tmp / "a.toy").write_text("5")
    (tmp / "b.toy").write_text("3")
    ds = str(tmp / "ds")
    r = run_d4d("ingest", str(tmp / "a.toy"), "--into", ds, "--kind", "toy", "--brightness", "77", "--rgb-codec", "png")
    assert r.returncode == 0, r.stderr
    r = run_d4d("ingest", str(tmp / "b.toy"), "--into", ds)  # auto-detected by ToySource.can_read
    assert r.returncode == 0, r.stderr
    info = json.loads(run_d4d("info", ds, "--json").stdout)
    assert info["sources"]["toy"] == {"episodes": 2, "frames": 8}
    r = run_d4d("export", ds, "--format", "toyexport", "--out", str(tmp / "out"))
    assert r.returncode == 0, r.stderr
    assert "exported 2 episode(s) as toyexport" in r.stdout
    assert json.loads((tmp / "out" / "episodes.json").read_text()) == [[0, 5, 77], [1, 3, 128]]


def test_using_the_broken_plugin_is_one_line_error(plugins_on_path):
    (plugins_on_path / "a.toy").write_text("2")
    r = run_d4d("ingest", str(plugins_on_path / "a.toy"), "--into", str(plugins_on_path / "ds"), "--kind", "broken")
    one_line_error(r, "plugin 'broken'", "cannot be used", "No module named 'no_such_module_d4d'")


def test_third_party_codec_stores_a_column(plugins_on_path):
    tmp = plugins_on_path
    ds = str(tmp / "ds")
    make = f"import datasets4d as d4d; d4d.create_dataset({ds!r}, columns={{'rgb': {{'codec': 'invert8'}}}})"
    r = subprocess.run([sys.executable, "-c", make], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    (tmp / "a.toy").write_text("4")
    r = run_d4d("ingest", str(tmp / "a.toy"), "--into", ds, "--brightness", "40")
    assert r.returncode == 0, r.stderr
    assert json.loads(run_d4d("info", ds, "--json").stdout)["columns"]["rgb"]["codec"] == "invert8"
    r = run_d4d("verify", ds, "--full")
    assert r.returncode == 0, r.stdout + r.stderr
    r = run_d4d("export", ds, "--format", "toyexport", "--out", str(tmp / "out"))
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp / "out" / "episodes.json").read_text()) == [[0, 4, 40]]
