"""Export: `adamatcher-jax export` writes a jax.export artifact that a fresh process with only jax
(no flax, no adamatcher_jax) loads and runs, giving the matches of the library."""

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from adamatcher_jax import io
from adamatcher_jax.bundled import DEFAULT_MODEL
from adamatcher_jax.cli import main

from .conftest import REPO, assert_same_matches

SIZE = (192, 256)
SLOTS = 512


@pytest.fixture(scope="module")
def pair():
    a = io.read_image(REPO / "adamatcher_jax" / "assets" / "st_pauls_0.jpg")
    b = io.read_image(REPO / "adamatcher_jax" / "assets" / "st_pauls_1.jpg")
    return io.prepare_to(a, SIZE), io.prepare_to(b, SIZE)


@pytest.fixture(scope="module")
def artifact(tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "bundled.jaxexport"
    # lowered for CPU and CUDA in one artifact (possible without a GPU); it runs here on the CPU
    args = ["export", str(out), "--size", f"{SIZE[0]}x{SIZE[1]}", "--max-matches", str(SLOTS), "--platform", "cpu", "--platform", "cuda"]
    assert main(args) == 0
    return out


@pytest.fixture(scope="module")
def library(pair):
    from dataclasses import replace

    from adamatcher_jax.config import AdaMatcherConfig
    from adamatcher_jax.matcher import Matcher

    m = Matcher.from_weights(DEFAULT_MODEL, replace(AdaMatcherConfig(), max_matches=SLOTS), compilation_cache=False)
    p0, p1 = pair
    return m, m.match_prepared(p0, p1)


ONLY_JAX = """
import sys, json
import numpy as np, jax
exp = jax.export.deserialize(bytearray(open(sys.argv[1], "rb").read()))
z = np.load(sys.argv[2])
out = exp.call(*(z[k] for k in ["image0", "image1", "mask0", "mask1", "scale0", "scale1"]))
np.savez(sys.argv[3], **{k: np.asarray(v) for k, v in out.items()})
print(json.dumps({"modules": sorted(m for m in ("flax", "adamatcher_jax", "cv2", "optax") if m in sys.modules)}))
"""


@pytest.mark.slow
def test_artifact_runs_with_only_jax_and_equals_the_library(artifact, pair, library, tmp_path):
    meta = json.loads((artifact.parent / (artifact.name + ".json")).read_text())
    assert meta["inputs"]["image0"] == {"shape": [*SIZE, 3], "dtype": "float32"}
    assert meta["weights"] == "embedded" and meta["platforms"] == ["cpu", "cuda"]
    assert meta["outputs"]["keypoints0"]["shape"] == [SLOTS, 2]
    p0, p1 = pair
    inputs = tmp_path / "inputs.npz"
    np.savez(inputs, image0=p0.image, image1=p1.image, mask0=p0.mask, mask1=p1.mask, scale0=p0.scale, scale1=p1.scale)
    script = tmp_path / "only_jax.py"
    script.write_text(textwrap.dedent(ONLY_JAX))
    # -I: isolated mode, neither the repository nor the current directory on sys.path
    p = subprocess.run(
        [sys.executable, "-I", str(script), str(artifact), str(inputs), str(tmp_path / "out.npz")], capture_output=True, text=True
    )
    assert p.returncode == 0, p.stderr[-3000:]
    assert json.loads(p.stdout.strip().splitlines()[-1]) == {"modules": []}
    _, ref = library
    with np.load(tmp_path / "out.npz") as z:
        v = z["valid"]
        assert v.sum() == len(ref) > 20
        assert_same_matches(z["keypoints0"][v], z["keypoints1"][v], ref.keypoints0, ref.keypoints1)
        np.testing.assert_allclose(np.sort(z["confidence"][v]), np.sort(ref.confidence), atol=1e-5)
        assert int(z["direction"]) == ref.direction


@pytest.mark.slow
def test_batched_export_with_weights_as_argument(library, pair, tmp_path):
    """batch=2, weights as the first argument (saved next to the artifact): each pair of the batch
    gives the single-pair matches."""
    from adamatcher_jax import export

    m, ref = library
    exp = export.export_matcher(m.model, SIZE, batch=2, weights_as_argument=True)
    path = export.save(exp, tmp_path / "batched.jaxexport", model=m.model)
    assert (tmp_path / "batched.jaxexport.weights.npz").is_file()
    fn = export.load(path)
    p0, p1 = pair
    stack = lambda a, b: np.stack([a, b])
    out = fn(
        stack(p0.image, p1.image),
        stack(p1.image, p0.image),
        stack(p0.mask, p1.mask),
        stack(p1.mask, p0.mask),
        stack(p0.scale, p1.scale),
        stack(p1.scale, p0.scale),
    )
    v = np.asarray(out["valid"][0])
    assert v.sum() == len(ref)
    assert_same_matches(np.asarray(out["keypoints0"][0])[v], np.asarray(out["keypoints1"][0])[v], ref.keypoints0, ref.keypoints1)
    # the swapped pair finds matches too (its own, not a copy of the first)
    assert np.asarray(out["valid"][1]).sum() > 20


@pytest.mark.slow
def test_match_batch_equals_single_matches(library):
    m, _ = library
    a = REPO / "adamatcher_jax" / "assets" / "st_pauls_0.jpg"
    b = REPO / "adamatcher_jax" / "assets" / "st_pauls_1.jpg"
    batch = m.match_batch([(a, b), (b, a)], resize=256)
    for got, (x, y) in zip(batch, [(a, b), (b, a)]):
        ref = m.match(x, y, resize=256)
        assert len(got) == len(ref) > 20 and got.direction == ref.direction
        assert_same_matches(got.keypoints0, got.keypoints1, ref.keypoints0, ref.keypoints1)
    with pytest.raises(ValueError, match="equal sizes"):
        m.match_batch([(a, b), (np.zeros((64, 64, 3), np.uint8), np.zeros((64, 96, 3), np.uint8))], resize=None, square=False)
    with pytest.raises(ValueError, match="at least one pair"):
        m.match_batch([])


def test_export_errors(tmp_path, capsys):
    from adamatcher_jax import export

    with pytest.raises(SystemExit):
        main(["export", str(tmp_path / "x"), "--size", "100x160"])
    assert "multiples of 32" in capsys.readouterr().err
    assert main(["export", str(tmp_path / "no" / "x"), "--size", "64x64"]) == 2
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="not found"):
        export.load(tmp_path / "missing.jaxexport")
    (tmp_path / "junk.jaxexport").write_bytes(b"not an export")
    with pytest.raises(ValueError, match="not a jax.export artifact"):
        export.load(tmp_path / "junk.jaxexport")
