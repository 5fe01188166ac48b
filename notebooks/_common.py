"""Shared helpers of the notebooks: locate the repository, the shared data and a model."""

import os
from pathlib import Path


def repo_root() -> Path:
    if os.environ.get("ADAMATCHER_REPO"):
        return Path(os.environ["ADAMATCHER_REPO"]).resolve()
    p = Path.cwd().resolve()
    for q in [p, *p.parents]:
        if (q / "pyproject.toml").exists() and (q / "adamatcher_jax").is_dir():
            return q
    raise FileNotFoundError("run the notebooks from inside the adamatcher-jax checkout")


REPO = repo_root()
SHARED = Path(os.environ.get("ADAMATCHER_SHARED", REPO.parent / "shared"))
DATA = SHARED / "data"
BUNDLED = REPO / "adamatcher_jax" / "assets" / "default_model.npz"
FIXTURE_WEIGHTS = SHARED / "reference" / "weights.npz"


def default_weights() -> Path:
    """The bundled trained model if present, else the (random) parity-fixture weights."""
    if BUNDLED.exists():
        return BUNDLED
    if FIXTURE_WEIGHTS.exists():
        return FIXTURE_WEIGHTS
    raise FileNotFoundError("no model: neither the bundled default_model.npz nor shared/reference/weights.npz")


def show(rgb, path=None):
    """Display an RGB array inline (IPython) and/or write it to `path`."""
    from adamatcher_jax.viz import save_rgb

    if path is not None:
        save_rgb(path, rgb)
    try:
        import cv2
        from IPython.display import Image, display

        ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        display(Image(data=buf.tobytes()))
    except ImportError:
        pass
