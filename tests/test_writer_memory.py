"""The batched writer keeps memory bounded: a long episode is flushed to fragments as it goes."""

from __future__ import annotations

import json
import subprocess
import sys

SCRIPT = r"""
import json, resource, sys
import numpy as np
import datasets4d as d4d
from datasets4d.format.records import EpisodeData, FrameData

path, n = sys.argv[1], int(sys.argv[2])
ds = d4d.create_dataset(path, columns={"rgb": {"codec": "png", "level": 1}})
rng = np.random.default_rng(0)
noise = [rng.integers(0, 255, (120, 160, 3), dtype=np.uint8) for _ in range(8)]  # incompressible: ~58 KB per PNG
frames = (FrameData(timestamp=i / 30, rgb={"cam0": noise[i % 8]}, depth={"cam0": np.full((120, 160), 1.5, np.float32)})
          for i in range(n))
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
with ds.writer(flush_bytes=8 << 20) as w:
    w.add(EpisodeData(name="long", cameras=["cam0"], frames=frames, fps=30, source="test", source_uri="memory"))
after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"grew_mb": (after - before) / 1024, "frames": d4d.open_dataset(path).num_frames}))
"""


def test_long_episode_memory_is_bounded(tmp_path):
    runs = {}
    for n in (300, 3000):  # ~17 MB and ~170 MB of encoded frames
        out = subprocess.run(
            [sys.executable, "-c", SCRIPT, str(tmp_path / f"ds{n}"), str(n)],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert out.returncode == 0, out.stderr
        runs[n] = json.loads(out.stdout.strip().splitlines()[-1])
        assert runs[n]["frames"] == n
    # 10x the data must not cost anywhere near 10x the memory: growth stays within a few flush buffers
    assert runs[3000]["grew_mb"] < runs[300]["grew_mb"] + 60, runs
    print(runs)
