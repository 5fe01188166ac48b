import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
# Persistent compilation cache: training steps take ~1 min to compile on 2 CPU cores; the tests
# (and the subprocesses they start) compile the same step several times.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax"))
# every executable, also the many small ones of eager model initialisation (~10 s per fresh process)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("ADAMATCHER_SHARED", REPO.parent / "shared"))
REFERENCE = SHARED / "reference"
DATA = SHARED / "data"

PAIRS = ["tiny_full_128x160", "padded_masked_320", "scannet_shift_480x640", "mixed_480x640_384x512"]


# Module order for `-n 2 --dist loadfile` (pytest's options in pyproject.toml): the heavy modules
# first, so each worker starts on a long one and the short ones fill the gaps -- except the data-
# parallel tests, which start several training processes at once: they come last, when the other
# worker runs out of modules, so that they do not compete with another heavy module for the cores.
HEAVY_FIRST = ["test_training.py", "test_transforms.py", "test_notebooks.py", "test_cli.py", "test_bf16.py", "test_datasets.py"]
LAST = ["test_parallel.py"]


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    rank.update({name: len(HEAVY_FIRST) + 1 + i for i, name in enumerate(LAST)})
    items.sort(key=lambda item: rank.get(item.path.name, len(HEAVY_FIRST)))  # stable: module order kept


def require(path: Path):
    if not path.exists():
        pytest.skip(f"{path} not present (shared fixtures live beside the repository)")
    return path


@pytest.fixture(scope="session")
def official_model():
    from adamatcher_jax.convert import load_official

    return load_official(require(REFERENCE / "weights.npz"))


def load_pair(name):
    z = np.load(require(REFERENCE / f"pair_{name}.npz"))
    return {k: z[k] for k in z.files}


def pair_inputs(z):
    im0 = z["input.image0_rgb_u8"].astype(np.float32) / 255
    im1 = z["input.image1_rgb_u8"].astype(np.float32) / 255
    kw = {}
    if "input.mask0" in z:
        kw = dict(mask0=z["input.mask0"], mask1=z["input.mask1"], scale0=z["input.scale0"][0], scale1=z["input.scale1"][0])
    return im0, im1, kw


def assert_same_matches(k0, k1, r0, r1, atol=1e-3):
    """The same set of matches (slots with equal confidence may come in another order)."""

    def order(a, b):
        return np.lexsort(np.round(np.concatenate([a, b], 1), 1).T[::-1])

    i, j = order(k0, k1), order(r0, r1)
    np.testing.assert_allclose(k0[i], r0[j], atol=atol)
    np.testing.assert_allclose(k1[i], r1[j], atol=atol)
