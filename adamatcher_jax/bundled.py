"""The model bundled with the package: where it lives and what to say when it is missing.

Imported by the command line and by the library alike (and importing nothing heavy), so the path
and the message exist once.
"""

from __future__ import annotations

from pathlib import Path

DEFAULT_MODEL = Path(__file__).resolve().parent / "assets" / "default_model.npz"

NO_WEIGHTS = (
    "no default model is bundled in this installation: pass --weights PATH (weights= in Python), an official "
    "AdaMatcher checkpoint (.ckpt/.pth, needs torch), a converted .npz (e.g. ../shared/reference/weights.npz) "
    "or a train.py model.npz / run directory"
)


class NoBundledModel(FileNotFoundError):
    """The installation has no bundled model and no weights were given."""


def default_weights() -> Path:
    """Path of the bundled model; NoBundledModel (a FileNotFoundError) with what to pass instead."""
    if DEFAULT_MODEL.exists():
        return DEFAULT_MODEL
    raise NoBundledModel(NO_WEIGHTS)
