"""Every write is one atomic commit: SIGKILL a writer at random moments, then verify."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time

import lance

import datasets4d as d4d

WRITER = r"""
import os, signal, sys
import lance
import datasets4d as d4d
from datasets4d.sources.synthetic.source import SyntheticSource

path, seed, kill_after = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
if kill_after:  # die inside a commit: after the k-th table commit, before the card is replaced
    real_commit = lance.LanceDataset.commit
    calls = [0]
    def dying_commit(*a, **kw):
        ds = real_commit(*a, **kw)
        calls[0] += 1
        if calls[0] == kill_after:
            os.kill(os.getpid(), signal.SIGKILL)
        return ds
    lance.LanceDataset.commit = staticmethod(dying_commit)
ds = d4d.create_dataset(path, exist_ok=True)
print("ready", flush=True)
with ds.writer(flush_bytes=20000) as w:  # tiny flushes: kills also land between fragment writes
    for i in range(1000):
        uri = f"synthetic://tabletop?episodes=1&frames=6&seed={seed * 1000 + i}&size=64x48&gt=flow"
        w.add(next(SyntheticSource(uri).episodes()))
        n = w.commit()
        print("committed", n, len(w.ds.episode_ids()), flush=True)
"""


def test_sigkill_at_random_moments_keeps_last_commit(tmp_path):
    path = str(tmp_path / "ds")
    rng = random.Random(1234)
    last_episodes = 0
    orphans_rolled_back = 0
    for trial in range(24):
        # even trials: a kill at a random time; odd trials: a kill inside a commit (between table commits)
        kill_after = 0 if trial % 2 == 0 else rng.randint(1, 8)
        proc = subprocess.Popen(
            [sys.executable, "-c", WRITER, path, str(trial), str(kill_after)], stdout=subprocess.PIPE, text=True
        )
        assert proc.stdout.readline().strip() == "ready"
        if not kill_after:
            time.sleep(rng.uniform(0.0, 2.0))
            os.kill(proc.pid, signal.SIGKILL)
        out = proc.stdout.read()
        proc.wait(timeout=60)
        assert proc.returncode == -signal.SIGKILL
        committed = [line.split() for line in out.splitlines() if line.startswith("committed")]
        ds = d4d.open_dataset(path)
        if lance.dataset(ds.table_uri("frames")).latest_version > ds.card["tables"]["frames"]:
            orphans_rolled_back += 1  # a table commit the card never pinned: invisible, rolled back next time
        rep = d4d.verify(path, full=True)
        assert rep.ok, (trial, rep.problems)
        n = len(ds.episodes())
        if committed:  # everything the writer reported as committed is there
            assert n >= int(committed[-1][2])
        assert n >= last_episodes
        last_episodes = n
    assert last_episodes > 0, "no trial ever committed: kills came too early to test anything"
    assert orphans_rolled_back > 0, "no kill landed inside a commit"
