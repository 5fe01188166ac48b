"""Training that survives faults: unreadable images, a truncated checkpoint, a failed checkpoint
write, SIGTERM, non-finite steps; an evaluation past a bad pair. Each resumable case ends equal to
an uninterrupted run."""

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from adamatcher_jax.training import loop
from adamatcher_jax.training.checkpoint import Checkpointer, CheckpointWriteError, TrainCheckpointError
from adamatcher_jax.training.data import SyntheticConfig, SyntheticPairs
from adamatcher_jax.training.loop import NonFiniteError, Preempted, train
from adamatcher_jax.training.run_config import load_config

from .conftest import DATA, REPO, require


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    src = sorted(p for p in require(DATA / "natural").rglob("*") if p.suffix.lower() in (".jpg", ".png"))[:3]
    d = tmp_path_factory.mktemp("photos")
    for p in src:
        shutil.copy(p, d / p.name)
    return d


def cfg_for(photos, *sets):
    return load_config(REPO / "configs" / "tiny_smoke.json", [f'data.images=["{photos}"]', *sets])


def _params(run, step=None):
    from flax import nnx

    from adamatcher_jax import AdaMatcher, tiny
    from adamatcher_jax.training.step import init_state, make_optimizer

    cfg = load_config(REPO / "configs" / "tiny_smoke.json")
    _, like = init_state(AdaMatcher(tiny(), rngs=nnx.Rngs(0)), make_optimizer(cfg.optim))
    state, _, _ = Checkpointer(run / "checkpoints").restore(like, cfg.to_dict(), step=step)
    return jax.tree.leaves(state.params)


def _max_diff(a, b):
    return max(float(np.max(np.abs(np.asarray(x) - np.asarray(y)))) for x, y in zip(a, b))


@pytest.fixture(scope="module")
def straight(photos, tmp_path_factory):
    """The uninterrupted 4-step run every resumed run is compared with."""
    run = tmp_path_factory.mktemp("straight")
    train(cfg_for(photos), run, progress=False, log=lambda *a: None)
    return run


@pytest.mark.slow
def test_unreadable_images_are_refused_or_skipped(photos, tmp_path):
    d = tmp_path / "photos"
    shutil.copytree(photos, d)
    (d / "zz_bad.jpg").write_text("not an image")
    (d / "empty.png").write_bytes(b"")
    with pytest.raises(
        ValueError, match=r"2 of 5 image files cannot be read: .*empty.png \(empty file\).*zz_bad.jpg .*data.bad_files=skip"
    ):
        train(cfg_for(d, "train.steps=1"), tmp_path / "refused", progress=False)
    lines = []
    train(cfg_for(d, "train.steps=2", "data.bad_files=skip"), tmp_path / "skipped", progress=False, log=lines.append)
    assert any("skipping 2 unreadable image file(s)" in ln for ln in lines)
    report = json.loads((tmp_path / "skipped" / "data_check.json").read_text())
    assert (
        report["policy"] == "skip"
        and report["images"] == 5
        and {os.path.basename(s["file"]) for s in report["skipped"]} == {"zz_bad.jpg", "empty.png"}
    )


def test_a_photo_that_goes_bad_during_the_run_is_replaced_deterministically(photos, tmp_path):
    d = tmp_path / "p"
    shutil.copytree(photos, d)
    paths = sorted(d.iterdir())
    src = SyntheticPairs(paths, SyntheticConfig(size=64), seed=3)
    paths[1].write_text("gone bad")  # after the start-up check
    again = SyntheticPairs(paths, SyntheticConfig(size=64), seed=3)
    np.testing.assert_array_equal(src.photo(1), again.photo(1))  # the next readable photo, both times
    np.testing.assert_array_equal(src.photo(1), src.photo(2))
    assert src.replaced == {1: 2} and again.replaced == {1: 2}
    items = [src[i]["image0"] for i in range(6)]
    for i in range(6):  # the stream stays a function of the index
        np.testing.assert_array_equal(items[i], again[i]["image0"])


@pytest.mark.slow
def test_a_truncated_checkpoint_falls_back_to_the_newest_intact_one(photos, straight, tmp_path):
    run = tmp_path / "run"
    cfg = cfg_for(photos)
    shutil.copytree(straight, run)  # the uninterrupted run's folder: checkpoints 2 and 4
    assert Checkpointer(run / "checkpoints").all_steps() == [2, 4]
    big = max((f for f in (run / "checkpoints" / "4").rglob("*") if f.is_file()), key=lambda f: f.stat().st_size)
    big.write_bytes(big.read_bytes()[:100])
    with pytest.raises(TrainCheckpointError, match=r"checkpoint .*4 is unreadable") as e:
        train(cfg, run, progress=False, resume_step=4, log=lambda *a: None)  # asked for exactly that one: refused
    assert "\n" not in str(e.value) and len(str(e.value)) < 400  # one line, no storage-spec dump
    lines = []
    train(cfg, run, progress=False, log=lines.append)
    assert any("checkpoint" in ln and "/4 is unreadable" in ln and "trying an older one" in ln for ln in lines), lines
    assert any("resumed from" in ln and "(step 2)" in ln for ln in lines)
    assert (run / "checkpoints" / "4.unreadable").is_dir()  # kept aside, never read
    assert _max_diff(_params(run), _params(straight)) == 0.0


@pytest.mark.slow
def test_a_failed_checkpoint_write_leaves_nothing_half_written(photos, straight, tmp_path, monkeypatch):
    run = tmp_path / "run"
    cfg = cfg_for(photos)
    import orbax.checkpoint as ocp

    real = ocp.CheckpointManager.save

    def disk_full_at_4(self, step, *a, **k):
        if step == 4:  # what a full disk does to orbax: part of the checkpoint on disk, then the error
            (Path(self.directory) / "4.orbax-checkpoint-tmp-1").mkdir(parents=True)
            raise OSError(28, "No space left on device")
        return real(self, step, *a, **k)

    monkeypatch.setattr(ocp.CheckpointManager, "save", disk_full_at_4)
    with pytest.raises(CheckpointWriteError) as e:
        train(cfg, run, progress=False, log=lambda *a: None)
    msg = str(e.value)
    assert "\n" not in msg and "cannot write checkpoint 4" in msg and "No space left on device" in msg
    assert "checkpoint 2 is the newest intact one" in msg and "re-run the same command" in msg
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["2"]  # nothing half-written left
    monkeypatch.setattr(ocp.CheckpointManager, "save", real)
    train(cfg, run, progress=False, log=lambda *a: None)
    assert _max_diff(_params(run), _params(straight)) == 0.0


class _Proxy:
    """A data iterator that does something at its k-th batch (then behaves as the real one)."""

    def __init__(self, it, at, action):
        self.it, self.at, self.action, self.n = it, at, action, 0

    def __next__(self):
        b = next(self.it)
        self.n += 1
        return self.action(b, self.n)

    def get_state(self):
        return self.it.get_state()

    def set_state(self, s):
        return self.it.set_state(s)


@pytest.mark.slow
def test_sigterm_writes_a_checkpoint_and_the_resumed_run_is_exact(photos, straight, tmp_path, monkeypatch):
    run = tmp_path / "run"
    cfg = cfg_for(photos, "train.ckpt_every=4")
    real_batches = loop.batches

    def term_at_3(b, n):
        if n == 3:
            os.kill(os.getpid(), signal.SIGTERM)
        return b

    monkeypatch.setattr(loop, "batches", lambda *a, **k: _Proxy(real_batches(*a, **k), 3, term_at_3))
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(Preempted, match=r"SIGTERM: checkpoint of step 3 written") as e:
        train(cfg, run, progress=False, log=lambda *a: None)
    assert e.value.step == 3 and Checkpointer(run / "checkpoints").all_steps() == [3]
    assert signal.getsignal(signal.SIGTERM) == before  # the handlers are put back
    monkeypatch.setattr(loop, "batches", real_batches)
    train(cfg, run, progress=False, log=lambda *a: None)
    assert _max_diff(_params(run), _params(straight)) == 0.0


@pytest.mark.slow
def test_non_finite_steps_are_skipped_and_counted_then_stop_the_run(photos, tmp_path, monkeypatch):
    real_batches = loop.batches

    def nan_at(which):
        def act(b, n):
            if n in which:
                b = dict(b, image0=np.full_like(b["image0"], np.nan))
            return b

        return act

    monkeypatch.setattr(loop, "batches", lambda *a, **k: _Proxy(real_batches(*a, **k), 0, nan_at({3})))
    run = tmp_path / "one_nan"
    train(cfg_for(photos, "train.steps=4"), run, progress=False, log=lambda *a: None)
    recs = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["nonfinite"] for r in recs] == [0, 0, 1, 0] and recs[-1]["nonfinite_total"] == 1
    assert all(np.isfinite(np.asarray(x)).all() for x in _params(run))
    # every batch non-finite: the updates are skipped (the step-2 checkpoint holds the initial
    # parameters), and the third in a row stops the run before anything non-finite is written
    monkeypatch.setattr(loop, "batches", lambda *a, **k: _Proxy(real_batches(*a, **k), 0, nan_at(set(range(1, 99)))))
    run = tmp_path / "all_nan"
    with pytest.raises(NonFiniteError, match=r"3 steps in a row had a non-finite loss or gradient \(train.max_nonfinite = 3\)"):
        train(cfg_for(photos, "train.max_nonfinite=3"), run, progress=False, log=lambda *a: None)
    from flax import nnx

    from adamatcher_jax import AdaMatcher, tiny

    init = jax.tree.leaves(nnx.split(AdaMatcher(tiny(), rngs=nnx.Rngs(0)), nnx.Param, ...)[1])
    assert Checkpointer(run / "checkpoints").all_steps() == [2]
    assert _max_diff(_params(run), init) == 0.0


def test_evaluation_goes_past_a_bad_pair_and_fails_when_every_pair_fails(tmp_path):
    from adamatcher_jax.evaluation import runner
    from adamatcher_jax.evaluation.readers import Pair

    h = DATA / "homography"
    index = json.loads((require(h) / "index.json").read_text())[:2]
    pairs = [Pair(f"p{i}", DATA / r["image0"], DATA / r["image1"], H_0to1=np.loadtxt(DATA / r["H_0to1"])) for i, r in enumerate(index)]
    bad = Pair("broken", tmp_path / "missing0.png", tmp_path / "missing1.png", H_0to1=np.eye(3))
    s = runner.evaluate([bad, *pairs], runner.SIFTMatcher(max_matches=200), tmp_path / "ev", benchmark="homography", progress=False)
    assert [f["id"] for f in s["failed"]] == ["broken"] and "cannot read" in s["failed"][0]["error"] and len(s["per_pair"]) == 2
    with pytest.raises(ValueError, match="every one of the 2 pairs failed; the first: broken"):
        runner.evaluate([bad, bad], runner.SIFTMatcher(), tmp_path / "ev2", benchmark="homography", progress=False)


@contextlib.contextmanager
def _small_disk(where: Path, size: str):
    """A tmpfs of `size` at `where` (root only; skips where mounting is not allowed)."""
    where.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True, text=True)
    if r.returncode:
        pytest.skip(f"cannot mount a small tmpfs here ({r.stderr.strip() or r.returncode}): needs root")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


# where a full disk stops the run: the TensorBoard event file's first bytes (before any step), the
# second checkpoint (one ~2.3 MB checkpoint fits) and the final model.npz (after checkpoint 2)
@pytest.mark.slow
@pytest.mark.parametrize(
    "size, steps, failed, intact",
    [
        ("4k", 2, "cannot write tensorboard in", []),
        ("3000k", 4, "cannot write checkpoint 4", ["2"]),
        ("2700k", 2, "cannot write model.npz", ["2"]),
    ],
)
def test_a_full_disk_prints_one_line_and_keeps_the_previous_checkpoint(photos, tmp_path, size, steps, failed, intact):
    with _small_disk(tmp_path / "disk", size) as disk:
        run = disk / "run"
        cmd = [sys.executable, str(REPO / "train.py"), "--config", str(REPO / "configs" / "tiny_smoke.json"), "--out", str(run)]
        cmd += ["--no-progress", "--set", f'data.images=["{photos}"]', f"train.steps={steps}", "train.tensorboard=auto"]
        r = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=120)
        err = r.stderr.splitlines()
        assert r.returncode == 74, r.stderr[-3000:]
        assert len(err) == 1 and err[0].startswith("error: ") and failed in err[0], r.stderr[-3000:]
        assert "No space left on device" in err[0] or "RESOURCE_EXHAUSTED" in err[0]
        assert ("no checkpoint was written yet" if not intact else f"checkpoint {intact[-1]} is the newest intact one") in err[0]
        assert sorted(p.name for p in (run / "checkpoints").iterdir()) == intact  # nothing half-written left
        assert not list(run.glob("model.npz*"))  # no partial weights file either


def test_each_process_writes_its_own_orbax_log(tmp_path, monkeypatch):
    """The processes of a multi-process run share the run directory: each diverts orbax's stderr
    to its own file (a shared one let one process delete it while another read it, which stopped
    that process mid-run and left the other waiting in a collective), and a log that vanished
    meanwhile is nothing to pass on, not an error."""
    import jax

    from adamatcher_jax.training.checkpoint import Checkpointer

    ck = Checkpointer(tmp_path / "checkpoints")
    assert ck._log() == tmp_path / "orbax_errors.log"
    monkeypatch.setattr(jax, "process_count", lambda: 2)
    names = set()
    for i in (0, 1):
        monkeypatch.setattr(jax, "process_index", lambda i=i: i)
        names.add(ck._log().name)
    assert names == {"orbax_errors.0.log", "orbax_errors.1.log"}

    class Vanishing(type(tmp_path)):  # there when asked, gone when read: another process removed it
        def exists(self, **kw):
            return True

    Checkpointer._pass_on(Vanishing(tmp_path / "removed_meanwhile.log"), 0)
