"""Pairs that do not overlap: co-visibility screening (`sfm.screening`, `AdaMatcher.covisibility_features`,
`CollectionMatcher.overlap`) and the verification's inlier-ratio floor (`colmap.screen_verified`),
down to a folder that mixes two Strecha scenes."""

import json
import shutil

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from adamatcher_jax import io, xla_options
from adamatcher_jax.config import tiny
from adamatcher_jax.nn.model import AdaMatcher
from adamatcher_jax.sfm.screening import Screen, parse_screen, select

from .conftest import DATA, require

STRECHA = DATA / "pose" / "strecha" / "images"


# ------------------------------------------------------------------ selection
def _two_places():
    """Images a0..a3 of one place, b0..b2 of another: high predicted overlap within a place
    (decreasing with the distance in the sequence), low across."""
    names = [f"a{i}" for i in range(4)] + [f"b{i}" for i in range(3)]
    ov = {}
    for i, x in enumerate(names):
        for y in names[i + 1 :]:
            if x[0] == y[0]:
                s = 0.8 - 0.15 * abs(int(x[1]) - int(y[1]))
            else:
                s = 0.02 + 0.01 * int(x[1])
            ov[(x, y)] = (s, s + 0.01)
    return names, ov


def test_screening_keeps_each_images_best_partners_and_no_pair_below_the_threshold():
    names, ov = _two_places()
    kept, report = select(names, ov, Screen(k=1, threshold=0.1))
    assert all(p[0][0] == p[1][0] for p in kept), kept  # nothing across the places, not even to connect them
    assert ("a0", "a1") in kept and ("b0", "b1") in kept
    assert report["a0 b0"] == {"overlap": [0.02, 0.03], "kept": False, "why": "predicted overlap 0.020 below the threshold 0.1"}
    # k=1 alone links a0-a1, a1-a2 (or a2-a1), a2-a3 ...; the spanning forest connects each place
    parts = {n: {n} for n in names}
    for a, b in kept:
        parts[a] |= parts[b]
        for n in parts[a]:
            parts[n] = parts[a]
    assert parts["a0"] == {"a0", "a1", "a2", "a3"} and parts["b0"] == {"b0", "b1", "b2"}
    assert all(report[f"{a} {b}"]["kept"] for a, b in kept) and sum(r["kept"] for r in report.values()) == len(kept)


def test_screening_spanning_forest_joins_what_top_k_leaves_apart():
    # a chain x0 - x1 - x2 - x3 where x0, x1 prefer each other and x2, x3 prefer each other: with
    # k=1 the two halves would stay apart; the maximum spanning forest adds the best link x1-x2
    names = ["x0", "x1", "x2", "x3"]
    ov = {p: (0.0, 0.0) for p in [("x0", "x2"), ("x0", "x3"), ("x1", "x3")]}
    ov.update({("x0", "x1"): (0.9, 0.9), ("x2", "x3"): (0.9, 0.9), ("x1", "x2"): (0.5, 0.5)})
    kept, report = select(names, ov, Screen(k=1, threshold=0.1))
    assert set(kept) == {("x0", "x1"), ("x2", "x3"), ("x1", "x2")}
    assert "spanning forest" in report["x1 x2"]["why"]
    # below the threshold the link is not made: two parts, as the scores say
    kept, _ = select(names, ov, Screen(k=1, threshold=0.6))
    assert set(kept) == {("x0", "x1"), ("x2", "x3")}


@pytest.mark.parametrize(
    "spec, msg",
    [
        ("0", "K must be at least 1"),
        ("7", "needs more than 7 images"),
        ("x", "K must be a whole number"),
        ("3:1.5", "threshold T must be in [0, 1]"),
        ("3:-0.1", "threshold T must be in [0, 1]"),
        ("3:abc", "threshold T must be a number"),
    ],
)
def test_screen_spec_errors_name_the_option(spec, msg):
    with pytest.raises(ValueError) as e:
        parse_screen(spec, 7, f"--pairs covisible:{spec}")
    assert str(e.value).startswith(f"--pairs covisible:{spec}: ") and msg in str(e.value)
    assert parse_screen("3:0.25", 7) == Screen(3, 0.25) and parse_screen("6", 7).threshold == 0.1


# ------------------------------------------------------------------ the model's co-visibility
@pytest.fixture(scope="module")
def tiny_model():
    return AdaMatcher(tiny(max_matches=64, fine_chunk=32), rngs=nnx.Rngs(3))


@pytest.mark.slow
def test_covisibility_features_equal_the_full_forward(tiny_model):
    """The screen runs only the interaction's first two stages: its maps must be the forward's
    `cas0` / `cas1`, also for a padded image (mask) and images of different sizes."""
    rng = np.random.default_rng(0)
    im0 = jnp.asarray(rng.random((96, 128, 3)), jnp.float32)
    im1 = jnp.asarray(rng.random((128, 96, 3)), jnp.float32)
    mask1 = np.zeros((128, 96), bool)
    mask1[:100, :80] = True
    m = tiny_model
    _, stages = xla_options.jit(lambda a, b, mb: m(a, b, None, mb, return_intermediates=True))(im0, im1, mask1)
    f8_0, _ = m.image_features(im0)
    f8_1, _ = m.image_features(im1)
    cas0, cas1 = xla_options.jit(m.covisibility_features)(f8_0, f8_1, None, mask1)
    np.testing.assert_allclose(np.asarray(cas0), np.asarray(stages.interaction.cas0), atol=1e-6)
    np.testing.assert_allclose(np.asarray(cas1), np.asarray(stages.interaction.cas1), atol=1e-6)
    assert np.all(np.asarray(cas1)[~mask1[::8, ::8]] == 0) and np.asarray(cas1)[mask1[::8, ::8]].min() > 0


@pytest.mark.slow
def test_overlap_is_the_mean_over_valid_cells_and_a_loftr_model_is_refused(tiny_model):
    from adamatcher_jax.sfm.matching import CollectionMatcher

    rng = np.random.default_rng(1)
    imgs = {n: (rng.random((h, w, 3)) * 255).astype(np.uint8) for n, (h, w) in {"a": (64, 96), "b": (96, 64), "c": (80, 96)}.items()}
    cm = CollectionMatcher(tiny_model, lambda n: io.prepare(imgs[n], 96, square=True), compilation_cache=False)
    maps = {}
    pairs = [("a", "b"), ("a", "c"), ("b", "c")]
    logs = []
    ov = cm.overlap(pairs, batch=2, maps=maps, log=logs.append)  # one full batch and one padded batch
    assert logs == ["compiling the co-visibility screen for 96x96 + 96x96 pairs, batches of 2 ..."]  # one program
    assert set(ov) == set(pairs) and cm.stats.screened == 3 and cm.stats.backbone_runs == 3
    for a, b in pairs:
        pa, pb = cm._prep(a), cm._prep(b)
        c0, c1 = maps[(a, b)]
        f0, f1 = cm.features(a)[0], cm.features(b)[0]
        r0, r1 = tiny_model.covisibility_features(f0, f1, pa.mask, pb.mask)
        np.testing.assert_allclose(c0, np.asarray(r0), atol=1e-6)
        v0, v1 = pa.mask[::8, ::8], pb.mask[::8, ::8]
        assert v0.sum() < v0.size or v1.sum() < v1.size  # padding excluded from the mean
        np.testing.assert_allclose(ov[(a, b)], (np.asarray(r0)[v0].mean(), np.asarray(r1)[v1].mean()), rtol=1e-5)
    loftr = AdaMatcher(tiny(interaction="loftr"), rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="co-visibility decoder"):
        loftr.covisibility_features(jnp.zeros((4, 4, loftr.cfg.d_model)), jnp.zeros((4, 4, loftr.cfg.d_model)))


# ------------------------------------------------------------------ verification
pycolmap = pytest.importorskip("pycolmap")


def test_verification_floor_drops_low_inlier_ratios_and_says_why(tmp_path):
    from adamatcher_jax.sfm import colmap

    db_path = tmp_path / "database.db"
    rng = np.random.default_rng(0)
    with pycolmap.Database.open(db_path) as db:
        cam = db.write_camera(pycolmap.Camera(model="SIMPLE_RADIAL", width=100, height=100, params=[100, 50, 50, 0]))
        ids = [db.write_image(pycolmap.Image(name=f"{i}.jpg", camera_id=cam)) for i in range(4)]
        for i in ids:
            db.write_keypoints(i, rng.random((200, 2)).astype(np.float32) * 100)
        m = np.stack([np.arange(200), np.arange(200)], 1).astype(np.uint32)
        for (i, j), k in zip([(0, 1), (0, 2), (1, 2)], [100, 20, 0]):
            db.write_matches(ids[i], ids[j], m)
            if k:
                g = pycolmap.TwoViewGeometry()
                g.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
                g.inlier_matches = m[:k]
                db.write_two_view_geometry(ids[i], ids[j], g)
    rep = colmap.screen_verified(db_path, min_inlier_ratio=0.15)
    assert rep["0.jpg 1.jpg"] == {"matches": 200, "inliers": 100, "verified": True, "why": "inlier ratio 0.500"}
    assert rep["0.jpg 2.jpg"]["verified"] is False and rep["0.jpg 2.jpg"]["why"] == "inlier ratio 0.100 below 0.15 (20 of 200 matches)"
    assert rep["1.jpg 2.jpg"]["why"] == "COLMAP's two-view verification found no geometry"
    with pycolmap.Database.open(db_path) as db:  # the dropped geometry is gone from what the mapper reads
        assert db.num_verified_image_pairs() == 1 and not db.exists_two_view_geometry(ids[0], ids[2])


def _mixed(tmp_path):
    """Three views of fountain-P11 and three of Herz-Jesus-P8 in one folder."""
    d = tmp_path / "mixed"
    d.mkdir()
    for scene, tag, frames in (("fountain-P11", "F", ("0002", "0004", "0006")), ("Herz-Jesus-P8", "H", ("0001", "0003", "0005"))):
        for f in frames:
            shutil.copy(require(STRECHA / scene / f"{f}.jpg"), d / f"{tag}_{f}.jpg")
    return d


@pytest.mark.slow
def test_mixed_folder_verifies_no_cross_scene_pair(tmp_path):
    """Two scenes in one folder, every pair matched: no pair across the scenes may stay verified,
    and summary.json says why each was dropped. The same database verified with the old floor
    (0.1, COLMAP's verification alone) keeps cross-scene pairs: the floor is what removes them."""
    from adamatcher_jax.sfm import colmap
    from adamatcher_jax.sfm.pipeline import Settings, reconstruct

    folder, out = _mixed(tmp_path), tmp_path / "out"
    # square inputs: at this small size they reconstruct more reliably than the default (the
    # three frames of each scene are two apart; without padding the mapper once registered none)
    s = reconstruct(folder, out, Settings(resize=256, square=True, ply=False), log=lambda m: None, progress=False)
    cross = {k: v for k, v in s["verification"]["pairs"].items() if k.split()[0][0] != k.split()[1][0]}
    assert len(cross) == 9 and not any(v["verified"] for v in cross.values()), cross
    assert s["pairs_verified"] == sum(v["verified"] for v in s["verification"]["pairs"].values()) >= 5
    assert json.loads((out / "summary.json").read_text())["verification"]["min_inlier_ratio"] == 0.15
    with pycolmap.Database.open(out / "database.db") as db:
        db.clear_two_view_geometries()
    colmap.verify(out / "database.db", out / "pairs.txt", seed=0)
    old = colmap.screen_verified(out / "database.db", min_inlier_ratio=0.1)
    assert any(old[k]["verified"] for k in cross), "COLMAP alone rejected every cross-scene pair: the floor is untested here"
    # the floor removes them: directly, or as the pre-check (half the floor) before COLMAP's RANSAC
    assert any(cross[k]["why"].startswith(("inlier ratio", "pre-check")) for k in cross if old[k]["verified"])
    # the pre-check removes nothing the floor would keep: each pair it skipped, verified by COLMAP
    # alone, stays below the floor
    pre = [k for k, v in s["verification"]["pairs"].items() if v["why"].startswith("pre-check")]
    assert pre and s["verification"]["skipped_by_precheck"] == len(pre), "the pre-check skipped no pair here"
    assert all(old[k]["inliers"] < 0.15 * old[k]["matches"] for k in pre), [(k, old[k]) for k in pre]


def test_cameras_that_disagree_with_their_verified_pairs_are_reported(tmp_path):
    """`colmap.pair_support` on a database and a model: a camera whose verified pairs the model
    does not triangulate (no common 3D point among their inliers) is suspicious; one whose pairs
    it does is not."""
    from types import SimpleNamespace

    from adamatcher_jax.sfm import colmap

    db_path = tmp_path / "database.db"
    # inlier k of a pair: keypoint k of the first image, keypoint k + 1 (mod 50) of the second
    n_kp, m = 50, np.stack([np.arange(50), (np.arange(50) + 1) % 50], 1).astype(np.uint32)
    with pycolmap.Database.open(db_path) as db:
        cam = db.write_camera(pycolmap.Camera(model="SIMPLE_RADIAL", width=100, height=100, params=[100, 50, 50, 0]))
        ids = [db.write_image(pycolmap.Image(name=f"{i}.jpg", camera_id=cam)) for i in range(5)]
        for i, j in [(0, 1), (0, 2), (1, 2), (3, 0), (3, 1), (3, 2), (4, 0)]:
            g = pycolmap.TwoViewGeometry()
            g.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            g.inlier_matches = m
            db.write_two_view_geometry(ids[i], ids[j], g)

    def image(k, point_ids, has_pose=True):
        pts = [SimpleNamespace(has_point3D=lambda p=p: p >= 0, point3D_id=p) for p in point_ids]
        return SimpleNamespace(image_id=ids[k], name=f"{k}.jpg", points2D=pts, has_pose=has_pose)

    # image 0 sees point k at keypoint k, images 1 and 2 at keypoint k + 1: the pairs 0-1 and 0-2
    # agree with the model (read in the stored column order: swapped, they would not), 1-2 does
    # not; image 3 is registered with its keypoints on other points (1000..); image 4 is in the
    # model without a pose. (3, 0), (3, 1), (3, 2) are written with the larger id first: COLMAP
    # stores them inverted.
    rec = SimpleNamespace(images={ids[0]: image(0, range(n_kp))})
    for k in (1, 2):
        rec.images[ids[k]] = image(k, [(q - 1) % n_kp for q in range(n_kp)])
    rec.images[ids[3]] = image(3, range(1000, 1000 + n_kp))
    rec.images[ids[4]] = image(4, range(n_kp), has_pose=False)
    support = colmap.pair_support(rec, db_path)
    assert support["0.jpg"] == {"pairs": 3, "supported": 2} and support["3.jpg"] == {"pairs": 3, "supported": 0}
    assert support["1.jpg"] == {"pairs": 3, "supported": 1} and support["2.jpg"] == {"pairs": 3, "supported": 1}
    assert "4.jpg" not in support  # no pose: not registered
    assert colmap.suspicious_cameras(support) == ["1.jpg", "2.jpg", "3.jpg"]
    assert colmap.suspicious_cameras({"a": {"pairs": 2, "supported": 0}}) == []  # too few pairs to judge


def test_the_precheck_keeps_one_geometry_and_flags_unrelated_matches(tmp_path):
    """`colmap.precheck`: matches that follow one two-view geometry (points of a plane seen by two
    cameras, 20 % outliers) keep most of them as inliers, matches between unrelated point sets
    fewer than half the floor, and a pair of under 8 matches is left to COLMAP; `screen_verified`
    gives the pre-check's reason to the pairs below its floor and COLMAP's to the others."""
    from adamatcher_jax.sfm import colmap

    rng = np.random.default_rng(0)
    n = 400
    x0 = rng.uniform(0, 1600, (n, 2))
    h = np.c_[x0, np.ones(n)] @ np.array([[0.9, 0.05, 30], [-0.04, 1.1, 10], [1e-4, 2e-5, 1]]).T
    x1 = h[:, :2] / h[:, 2:]
    wrong = rng.random(n) < 0.2
    x1[wrong] = rng.uniform(0, 1600, (int(wrong.sum()), 2))
    x2 = rng.uniform(0, 1600, (n, 2))
    m = np.stack([np.arange(n)] * 2, 1).astype(np.uint32)
    db_path = tmp_path / "database.db"
    with pycolmap.Database.open(db_path) as db:
        cam = db.write_camera(pycolmap.Camera(model="SIMPLE_RADIAL", width=1600, height=1600, params=[1600, 800, 800, 0]))
        ids = [db.write_image(pycolmap.Image(name=f"{i}.jpg", camera_id=cam)) for i in range(4)]
        for i, x in enumerate((x0, x1, x2, x2[:5])):
            db.write_keypoints(ids[i], x.astype(np.float32))
        db.write_matches(ids[0], ids[1], m)
        db.write_matches(ids[0], ids[2], m)
        db.write_matches(ids[0], ids[3], m[:5])
    r = colmap.precheck(db_path)
    assert set(r) == {"0.jpg 1.jpg", "0.jpg 2.jpg"}, r
    floor = colmap.PRECHECK_FRACTION * colmap.MIN_INLIER_RATIO
    assert r["0.jpg 1.jpg"] > 0.7 and r["0.jpg 2.jpg"] < floor, r
    assert colmap.precheck(db_path) == r, "seeded: the same ratios again"
    out = colmap.screen_verified(db_path, prechecked=r, precheck_floor=floor)
    assert out["0.jpg 2.jpg"]["why"].startswith("pre-check: inlier ratio") and out["0.jpg 2.jpg"]["precheck_ratio"] < floor
    assert out["0.jpg 1.jpg"]["why"] == "COLMAP's two-view verification found no geometry"  # not verified here, not pre-checked out


@pytest.mark.slow
def test_an_interrupted_screened_run_resumes_with_the_pairs_it_screened(tmp_path):
    """`--pairs covisible:K` writes screening.json; a resumed run reads its pairs back instead of
    screening again (which, on another machine, could choose others and waste the matches)."""
    from adamatcher_jax.sfm.pipeline import ReconstructionError, Settings, reconstruct

    d = tmp_path / "three"
    d.mkdir()
    for f in ("0003", "0004", "0005"):
        shutil.copy(require(STRECHA / "fountain-P11" / f"{f}.jpg"), d / f"{f}.jpg")
    out, logs = tmp_path / "out", []
    s = Settings(resize=256, pairs="covisible:1", ply=False)
    first = reconstruct(d, out, s, log=logs.append, progress=False)
    rep = json.loads((out / "screening.json").read_text())
    assert rep == first["screening"] and rep["candidates"] == 3 and first["pairs"] == rep["kept"] >= 2
    # the run "was interrupted" after screening: keep a different set of pairs in the file
    for k in rep["pairs"]:
        rep["pairs"][k]["kept"] = k == "0003.jpg 0005.jpg"
    (out / "screening.json").write_text(json.dumps(rep))
    (out / "summary.json").unlink()
    shutil.rmtree(out / "matches")
    logs.clear()
    try:
        reconstruct(d, out, s, log=logs.append, progress=False)
    except ReconstructionError:  # one pair may register nothing: the pairs matched are what is checked
        pass
    assert (out / "pairs.txt").read_text() == "0003.jpg 0005.jpg\n"
    assert any("read from" in m for m in logs) and sorted(p.name for p in (out / "matches").iterdir()) == ["0003.jpg__0005.jpg.npz"]
