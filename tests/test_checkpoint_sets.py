"""Checkpoint sets are atomic: a process killed (os._exit) before any one file operation of a save leaves
the previous set or the next one, loadable and consistent, never a mix.

One child process builds a real SB3 model; for every k it forks a grandchild that saves set 1, changes
the model, then saves set 2 with a kill injected before the k-th file operation (open for writing, fsync,
mkdir, rename/replace, symlink, unlink, rmtree); k grows until a save completes without reaching it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pvp4real.learner import checkpoint

pytestmark = pytest.mark.slow  # starts processes (the fast tier refuses that)

CHILD = r'''
import builtins, os, shutil, sys
from pathlib import Path
import torch
torch.set_num_threads(1)
from pvp4real.learner.config import LearnerConfig
from pvp4real.common.policy_net import spec_hash
from pvp4real.common.protocol import Weights
from pvp4real.learner import checkpoint
from pvp4real.learner.training import make_model

root = Path(sys.argv[1])
model = make_model(LearnerConfig(task="follow", batch_size=4, buffer_size=100, device="cpu"))

def save(run_dir, n):
    spec, params = model.export_policy()
    w = Weights(robot="learner", policy="default", version=n, spec=spec, spec_hash=spec_hash(spec), params=params)
    checkpoint.save(run_dir, model, w, {"updates": 100 * n, "transitions": 10 * n, "epoch": n, "version": n})

def arm(k):
    calls = [0]
    def wrap(fn, writing=lambda *a, **kw: True):
        def wrapped(*a, **kw):
            if writing(*a, **kw):
                calls[0] += 1
                if calls[0] == k:
                    os._exit(17)  # killed before this operation
            return fn(*a, **kw)
        return wrapped
    for name in ("fsync", "replace", "rename", "symlink", "mkdir", "unlink", "rmdir"):
        setattr(os, name, wrap(getattr(os, name)))
    shutil.rmtree = wrap(shutil.rmtree)
    builtins.open = wrap(builtins.open, lambda f, mode="r", *a, **kw: any(c in mode for c in "wax+"))

for k in range(1, 200):
    run_dir = root / f"k{k:03d}"
    pid = os.fork()
    if pid == 0:
        save(run_dir, 1)
        with torch.no_grad():
            for p in model.policy.actor.parameters():
                p.add_(1.0)
        arm(k)
        save(run_dir, 2)
        os._exit(0)
    _, status = os.waitpid(pid, 0)
    code = os.waitstatus_to_exitcode(status)
    print(k, code, flush=True)
    if code == 0:
        break
'''


@pytest.mark.timeout(300)
def test_a_kill_before_any_file_operation_leaves_one_complete_consistent_set(tmp_path: Path) -> None:
    from pvp4real.learner import PVP4Real

    out = subprocess.run([sys.executable, "-c", CHILD, str(tmp_path)], capture_output=True, text=True, timeout=280)
    assert out.returncode == 0, out.stderr
    results = [(int(a), int(b)) for a, b in zip(out.stdout.split()[::2], out.stdout.split()[1::2], strict=True)]
    assert results[-1][1] == 0 and all(code == 17 for _, code in results[:-1])
    assert len(results) >= 10  # a save is at least ten file operations: each was a kill point
    seen_sets = set()
    for k, _ in results:
        run_dir = tmp_path / f"k{k:03d}"
        meta = checkpoint.load_meta(run_dir)
        assert meta is not None, f"kill before operation {k}: no loadable set"
        n = meta["set"]
        seen_sets.add(n)
        assert n in (1, 2) and meta["updates"] == 100 * n and meta["epoch"] == n
        weights = checkpoint.load_policy_weights(run_dir)  # through the run folder's names, as eval does
        assert weights.version == n
        model = PVP4Real.load(Path(meta["dir"]) / checkpoint.MODEL, device="cpu")
        _, params = model.export_policy()
        for name, value in params.items():  # the model and the exported policy come from the same save
            np.testing.assert_allclose(value, weights.params[name], err_msg=f"k={k}: a mixed set")
        if (run_dir / checkpoint.MODEL).exists():
            assert (run_dir / checkpoint.MODEL).resolve().parent == Path(meta["dir"]).resolve()
        checkpoint.save(run_dir, model, weights, {"updates": 300, "set_after_kill": k})  # and it goes on
        assert checkpoint.load_meta(run_dir)["updates"] == 300
        assert not [p for p in (run_dir / checkpoint.SETS).iterdir() if p.name.startswith(".")]
    assert seen_sets == {1, 2}  # early kills keep the previous set, late ones the next
