"""End to end: the CLI and the Python API on real images, and the errors users hit."""

import json
import subprocess
import sys

import numpy as np
import pytest

from adamatcher_jax import Matcher, bundled, cli, match_images
from adamatcher_jax.convert import pop_saved_config

from .conftest import DATA, REFERENCE, REPO, assert_same_matches, load_pair, require

ASSETS = REPO / "adamatcher_jax" / "assets"


@pytest.fixture(scope="module")
def weights():
    return str(require(REFERENCE / "weights.npz"))


@pytest.mark.slow
def test_cli_match_writes_files(tmp_path):
    """The README's main job in this process: the bundled model (the default weights) on the bundled
    photos at their size. (The official configuration's CLI path: the next test.)"""
    if not bundled.DEFAULT_MODEL.exists():
        pytest.skip("no bundled default model in this checkout")
    out, viz = tmp_path / "m.npz", tmp_path / "m.png"
    rc = cli.main(
        [
            "match",
            str(ASSETS / "st_pauls_0.jpg"),
            str(ASSETS / "st_pauls_1.jpg"),
            "--resize",
            "640",
            "--output",
            str(out),
            "--viz",
            str(viz),
        ]
    )
    assert rc == 0 and out.exists() and viz.exists() and viz.stat().st_size > 10_000
    z = np.load(out)
    assert z["keypoints0"].dtype == np.float32 and z["keypoints0"].shape[1] == 2
    n = len(z["confidence"])
    with np.load(bundled.DEFAULT_MODEL) as m:
        threshold = pop_saved_config(dict(m)).inference_conf_threshold
    # the bundled model's saved proposal threshold (0.2) applies, not the config's default 0.5
    assert n > 200 and (z["confidence"] > threshold).all() and (z["confidence"] <= 0.5).any()
    for k in ("keypoints0", "keypoints1"):
        # coarse points lie on cell corners inside the image; refinement moves them by <= 4 px
        assert (z[k] >= -4).all() and (z[k][:, 0] <= 640 + 4).all() and (z[k][:, 1] <= 448 + 4).all()
    # the crop is shifted by (24, 16): most matches are right to a pixel (measured 2026-12-25: 90 %
    # within 1 px, 92 % within 2 px; the rest are wrong coarse cells)
    d = np.abs(z["keypoints0"] - z["keypoints1"] - np.array([24, 16], np.float32))
    assert np.mean(d.max(axis=1) <= 1.0 + 1e-3) > 0.8
    assert z["covisibility0"].shape == (80, 80)


@pytest.mark.slow
def test_cli_equals_library_on_fixture_pair(tmp_path, weights):
    """The CLI path (files, padding protocol) gives the library's result on fixture pair (d)."""
    import cv2

    z = load_pair("tiny_full_128x160")
    p0, p1 = tmp_path / "a.png", tmp_path / "b.png"
    cv2.imwrite(str(p0), cv2.cvtColor(z["input.image0_rgb_u8"], cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(p1), cv2.cvtColor(z["input.image1_rgb_u8"], cv2.COLOR_RGB2BGR))
    out = tmp_path / "m.npz"
    assert cli.main(["match", str(p0), str(p1), "--weights", weights, "--resize", "none", "--output", str(out)]) == 0
    lib = match_images(z["input.image0_rgb_u8"], z["input.image1_rgb_u8"], weights=weights, resize=None)
    got = np.load(out)
    np.testing.assert_array_equal(got["keypoints0"], lib.keypoints0)
    np.testing.assert_array_equal(got["keypoints1"], lib.keypoints1)
    # without square padding the CLI reproduces the official matches of the (unpadded) fixture pair
    out2 = tmp_path / "m2.npz"
    assert cli.main(["match", str(p0), str(p1), "--weights", weights, "--resize", "none", "--no-square", "--output", str(out2)]) == 0
    got = np.load(out2)
    firm = ~z["out.match_in_ambiguous_row"]
    official = {tuple(k) for k in np.concatenate([z["out.mkpts0_f"], z["out.mkpts1_f"]], 1)[firm].astype(np.float32).round(2)}
    ours = {tuple(k) for k in np.concatenate([got["keypoints0"], got["keypoints1"]], 1).round(2)}
    assert len(official & ours) >= 0.97 * len(official)


def test_errors_are_one_line(tmp_path, weights, capsys):
    img = str(ASSETS / "st_pauls_0.jpg")
    empty = tmp_path / "empty.jpg"
    empty.write_bytes(b"")
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"definitely not an image")
    cases = [
        (["match", str(tmp_path / "nope.jpg"), img, "--weights", weights], "image not found"),
        (["match", str(empty), img, "--weights", weights], "image file is empty"),
        (["match", str(junk), img, "--weights", weights], "cannot read image"),
        (["match", str(tmp_path), img, "--weights", weights], "directory"),
        (["match", img, img, "--weights", weights, "--output", str(tmp_path / "no" / "dir" / "m.npz")], "does not exist"),
        (["match", img, img, "--weights", str(tmp_path / "w.npz")], "weights file not found"),
    ]
    for argv, msg in cases:
        assert cli.main(argv) == 2
        err = capsys.readouterr().err
        assert msg in err and "Traceback" not in err, (argv, err)


def test_wrong_architecture_weights_list_keys(tmp_path, capsys):
    from flax import nnx

    from adamatcher_jax.config import tiny
    from adamatcher_jax.convert import save_npz
    from adamatcher_jax.nn.model import AdaMatcher

    w = tmp_path / "tiny.npz"
    save_npz(AdaMatcher(tiny(), rngs=nnx.Rngs(0)), w, with_config=False)  # a bare state dict, as official files
    img = str(ASSETS / "st_pauls_0.jpg")
    assert cli.main(["match", img, img, "--weights", str(w)]) == 2
    err = capsys.readouterr().err
    assert "wrong shapes" in err and "backbone.conv1.weight" in err


def test_no_weights_explains(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(bundled, "DEFAULT_MODEL", tmp_path / "absent.npz")  # an installation without the bundled model
    assert cli.main(["match", "a.jpg", "b.jpg"]) == 2
    err = capsys.readouterr().err
    assert "no default model is bundled" in err and "--weights" in err and "Traceback" not in err
    with pytest.raises(FileNotFoundError, match="weights="):
        match_images(np.zeros((64, 64, 3), np.uint8), np.zeros((64, 64, 3), np.uint8))


def test_default_model_is_used_without_weights():
    if not bundled.DEFAULT_MODEL.exists():
        pytest.skip("no bundled default model in this checkout")
    p = subprocess.run([sys.executable, "-m", "adamatcher_jax.cli", "match", "a.jpg", "b.jpg"], capture_output=True, text=True, cwd=REPO)
    assert p.returncode == 2 and "image not found" in p.stderr and "Traceback" not in p.stderr


def test_bundled_model_keeps_as_many_matches_as_the_cli():
    """`match_images` / `Matcher.from_weights` on the bundled model use the match slots saved with
    it; they must equal `adamatcher-jax match`'s default, so the Python API, the command line and
    docs/RESULTS.md (measured through the CLI's evaluation) return the same matches."""
    if not bundled.DEFAULT_MODEL.exists():
        pytest.skip("no bundled default model in this checkout")
    from adamatcher_jax.convert import CONFIG_KEY

    saved = json.loads(str(np.load(bundled.DEFAULT_MODEL)[CONFIG_KEY]))
    for command in (["match", "a.jpg", "b.jpg"], ["eval", "homography", "--data", "d"]):
        assert saved["max_matches"] == cli.build_parser().parse_args(command).max_matches, command


def test_match_pairs_skips_and_reports_failures(tmp_path, weights):
    require(DATA)
    pairs = tmp_path / "pairs.txt"
    a, b = ASSETS / "st_pauls_0.jpg", ASSETS / "st_pauls_1.jpg"
    pairs.write_text(f"{a} {b}\n{a} {tmp_path / 'missing.jpg'}\n")
    out = tmp_path / "out"
    out.mkdir()
    (out / f"{a.stem}_{b.stem}.npz").write_bytes(b"existing")  # skipped unless --overwrite
    rc = cli.main(["match-pairs", str(pairs), "--output-dir", str(out), "--weights", weights, "--resize", "64"])
    assert rc == 1  # one pair failed, the other was skipped, nothing crashed
    assert (out / f"{a.stem}_{b.stem}.npz").read_bytes() == b"existing"


@pytest.mark.slow
def test_match_pairs_in_batches_equals_single_pairs(tmp_path):
    """--batch 2 over 3 readable pairs: one full batch and a short one (filled up, results
    dropped); each pair's matches are those of a single `match` call; a bad pair is reported.
    (The bundled tiny model: its programs compile in seconds.)"""
    if not bundled.DEFAULT_MODEL.exists():
        pytest.skip("no bundled default model in this checkout")
    pairs = tmp_path / "pairs.txt"
    a, b = ASSETS / "st_pauls_0.jpg", ASSETS / "st_pauls_1.jpg"
    pairs.write_text(f"{a} {b}\n{b} {a}\n{a} {tmp_path / 'missing.jpg'}\n{a} {a}\n")
    out = tmp_path / "out"
    rc = cli.main(["match-pairs", str(pairs), "--output-dir", str(out), "--resize", "128", "--batch", "2"])
    assert rc == 1 and sorted(p.name for p in out.glob("*.npz")) == sorted(f"{x.stem}_{y.stem}.npz" for x, y in ((a, b), (b, a), (a, a)))
    m = Matcher.from_weights(bundled.DEFAULT_MODEL)
    for x, y in ((a, b), (a, a)):
        ref = m.match(x, y, resize=128)
        with np.load(out / f"{x.stem}_{y.stem}.npz") as z:
            assert len(z["keypoints0"]) == len(ref)
            assert_same_matches(z["keypoints0"], z["keypoints1"], ref.keypoints0, ref.keypoints1)


def test_matcher_array_input_errors(weights):
    m = Matcher.from_weights(weights)
    with pytest.raises(ValueError, match="NaN"):
        m.match(np.full((64, 64, 3), np.nan, np.float32), np.zeros((64, 64, 3), np.float32))
    with pytest.raises(ValueError, match="RGB array"):
        m.match(np.zeros((64, 64, 4), np.uint8), np.zeros((64, 64, 3), np.uint8))


@pytest.mark.slow
def test_match_bf16_with_bundled_model(tmp_path):
    if not bundled.DEFAULT_MODEL.exists():
        pytest.skip("no bundled default model in this checkout")
    out = tmp_path / "m.npz"
    args = ["match", str(ASSETS / "st_pauls_0.jpg"), str(ASSETS / "st_pauls_1.jpg"), "--resize", "256", "--bf16"]
    rc = cli.main(args + ["--output", str(out)])
    assert rc == 0
    z = np.load(out)
    assert z["keypoints0"].dtype == np.float32 and np.isfinite(z["keypoints0"]).all()


def _bundled_pair():
    return str(ASSETS / "st_pauls_0.jpg"), str(ASSETS / "st_pauls_1.jpg")


def test_help_does_not_import_jax():
    """`--help` parses arguments before anything heavy is imported (it returns in well under a second)."""
    code = (
        "import sys\nfrom adamatcher_jax import cli\n"
        "for argv in (['--help'], ['match', '--help'], ['eval', '--help']):\n"
        "    try:\n        cli.main(argv)\n    except SystemExit as e:\n        assert e.code == 0, e.code\n"
        "print('JAX IMPORTED' if 'jax' in sys.modules else 'NO JAX')\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip().endswith("NO JAX") and "--max-matches" in p.stdout and "--no-cache" in p.stdout


FIRST_LINE = """
import json, sys
from adamatcher_jax import cli

class Spy:
    def __init__(self, f):
        self.f, self.lines = f, []
    def write(self, s):
        if s.strip():
            self.lines.append((s.strip(), "jax" in sys.modules))
        return self.f.write(s)
    def flush(self):
        self.f.flush()

spy = Spy(sys.stderr)
sys.stderr = spy
rc = cli.main(sys.argv[1:])
sys.stderr = spy.f
print(json.dumps({"rc": rc, "lines": spy.lines}))
"""


@pytest.mark.slow
def test_cli_says_what_it_does_before_importing_jax(tmp_path):
    a, b = _bundled_pair()
    argv = ["match", a, b, "--resize", "64", "--output", str(tmp_path / "m.npz"), "--viz", str(tmp_path / "m.png")]
    p = subprocess.run([sys.executable, "-c", FIRST_LINE, *argv], capture_output=True, text=True, cwd=REPO)
    assert p.returncode == 0, p.stderr[-3000:]
    import json

    r = json.loads(p.stdout.strip().splitlines()[-1])
    assert r["rc"] == 0
    lines = r["lines"]
    first, jax_loaded = lines[0]
    assert first.startswith("adamatcher-jax match: ") and "bundled model" in first and not jax_loaded
    text = "\n".join(t for t, _ in lines)
    assert "parameters" in text and "image0 448x640 -> 32x64, padded to 64x64" in text
    assert "compiling for 64x64 + 64x64" in text
    assert ("compiled in" in text) or ("loaded from the compilation cache in" in text)


@pytest.mark.parametrize(
    "flag,value,msg",
    [
        ("--max-matches", "0", "--max-matches must be at least 1, got 0"),
        ("--max-matches", "-3", "--max-matches must be at least 1, got -3"),
        ("--max-matches", "many", "--max-matches takes a whole number, got 'many'"),
        ("--resize", "16", "--resize must be at least 32"),
        ("--resize", "big", "--resize takes a longest side in pixels or 'none'"),
    ],
)
def test_cli_numbers_are_validated(flag, value, msg, capsys):
    a, b = _bundled_pair()
    with pytest.raises(SystemExit) as e:
        cli.main(["match", a, b, flag, value])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert msg in err and "Traceback" not in err and "fine_chunk" not in err


def test_eval_ransac_runs_is_validated(capsys):
    with pytest.raises(SystemExit):
        cli.main(["eval", "homography", "--data", ".", "--sift", "--ransac-runs", "0"])
    assert "--ransac-runs must be at least 1, got 0" in capsys.readouterr().err


def test_config_errors_name_the_field():
    from adamatcher_jax import tiny

    with pytest.raises(ValueError, match="max_matches must be a whole number >= 1, got 0"):
        tiny(max_matches=0)


def test_picture_scales_with_the_image_and_has_a_legend():
    from adamatcher_jax.viz import draw_matches

    rng = np.random.default_rng(0)
    pics = []
    for w in (640, 3200):
        h = w * 3 // 4
        im = np.full((h, w, 3), 128, np.uint8)
        k = rng.uniform(0, [w, h], (50, 2))
        cov = np.ones((h // 8, w // 8))
        cov[: h // 16] = 0  # top half predicted not co-visible
        pics.append((h, draw_matches(im, im, k, k, rng.uniform(0.5, 1, 50), covis0=cov, covis1=cov, title="50 matches")))
    (h_s, small), (h_l, large) = pics
    band_s, band_l = small.shape[0] - h_s, large.shape[0] - h_l
    assert band_s >= 30 and band_l >= 4 * band_s  # the legend band grows with the picture
    for h, pic, band in ((h_s, small, band_s), (h_l, large, band_l)):
        legend = pic[h:]
        assert (legend != 255).any(axis=2).mean() > 0.01  # colour bar and text drawn
        colourful = (legend.max(axis=2).astype(int) - legend.min(axis=2)) > 100
        assert colourful.sum() > 0.5 * band * band  # the confidence colour bar
        # the caption is white text with a black outline in the top-left corner, scaled with the picture
        corner = pic[: band * 1, : band * 6]
        assert (corner == 255).all(axis=2).sum() > 0.01 * corner.shape[0] * corner.shape[1]
    # darkened top half, untouched bottom half
    assert np.median(small[h_s // 4 : h_s // 2 - 8, :640]) < 60 and np.median(small[h_s // 2 + 8 :, :640]) == 128


def test_repeated_pairs_flags_accumulate():
    """`eval --pairs a b --pairs c` reads all three files (argparse's default keeps only the last)."""
    args = cli.build_parser().parse_args(["eval", "pose", "--data", "d", "--pairs", "a", "b", "--pairs", "c"])
    assert args.pairs == ["a", "b", "c"]


@pytest.mark.parametrize("flags,square", [([], False), (["--square"], True)])
def test_reconstruct_passes_the_padding_choice(monkeypatch, flags, square):
    """`reconstruct --square` reaches the pipeline's Settings (default: pad to multiples of 32 only)."""
    import adamatcher_jax.sfm as sfm

    seen = {}

    def fake(images, out, settings, **kw):
        seen["settings"] = settings
        return {"registered": 0, "images_in": 0, "status": "ok"}

    monkeypatch.setattr(sfm, "reconstruct", fake)
    cli.main(["reconstruct", "imgs", "out", *flags, "--no-progress"])
    assert seen["settings"].square is square
