"""High-level matching: paths or arrays in, matches in original-image pixels out.

    from adamatcher_jax import Matcher
    matcher = Matcher.from_weights("weights.npz")
    result = matcher.match("a.jpg", "b.jpg")          # MatchResult with numpy arrays

One jitted function per Matcher; XLA caches one executable per padded input shape, so matching
many same-size pairs compiles once.
"""

from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass

import jax
import numpy as np

from . import io
from .api import functional
from .nn.model import AdaMatcher


@dataclass
class MatchResult:
    """Valid matches only (N of them), in original-image pixel coordinates (x, y).

    keypoints0, keypoints1 [N, 2] float32; confidence [N]; std [N] refinement spread;
    covisibility0/1 [h/8, w/8] co-visibility probabilities of the (resized, padded) model input;
    scale0/1 (sx, sy) from model-input to original pixels; direction, scale, truncated as in `Matches`;
    seconds: wall time of the model call.
    """

    keypoints0: np.ndarray
    keypoints1: np.ndarray
    confidence: np.ndarray
    std: np.ndarray
    covisibility0: np.ndarray
    covisibility1: np.ndarray
    scale0: np.ndarray
    scale1: np.ndarray
    direction: int
    scale: float
    num_proposals: int
    truncated: bool
    seconds: float

    def __len__(self):
        return len(self.confidence)

    def draw(self, rgb0, rgb1, *, title: str | None = None):
        """Picture of these matches on the two original RGB images (co-visible areas shaded)."""
        from .viz import draw_matches

        return draw_matches(
            rgb0,
            rgb1,
            self.keypoints0,
            self.keypoints1,
            self.confidence,
            covis0=self.covisibility0,
            covis1=self.covisibility1,
            scale0=self.scale0,
            scale1=self.scale1,
            title=title if title is not None else f"{len(self)} matches, scale {self.scale:.2f}",
        )

    def save(self, path: str | os.PathLike) -> None:
        d = {f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)}
        d["keypoints0"] = d["keypoints0"].astype(np.float32)
        d["keypoints1"] = d["keypoints1"].astype(np.float32)
        try:
            np.savez(path, **d)
        except OSError as e:
            raise OSError(f"cannot write matches to {path}: {e.strerror or e}") from e


class Matcher:
    def __init__(self, model: AdaMatcher):
        self.model = model
        apply, self.variables = functional(model)
        self._fn = jax.jit(apply)

    @classmethod
    def from_weights(cls, path: str | os.PathLike, cfg=None) -> Matcher:
        from .convert import load_official

        return cls(load_official(path, cfg))

    def match(self, image0, image1, *, resize: int | None = 832, square: bool = True) -> MatchResult:
        rgb0 = io.as_rgb_uint8(image0, "image0")
        rgb1 = io.as_rgb_uint8(image1, "image1")
        p0 = io.prepare(rgb0, resize, square=square)
        p1 = io.prepare(rgb1, resize, square=square)
        t = time.perf_counter()
        out = self._fn(self.variables, p0.image, p1.image, p0.mask, p1.mask, p0.scale, p1.scale)
        out = jax.device_get(out)
        seconds = time.perf_counter() - t
        v = np.asarray(out.valid)
        return MatchResult(
            keypoints0=np.asarray(out.keypoints0)[v],
            keypoints1=np.asarray(out.keypoints1)[v],
            confidence=np.asarray(out.confidence)[v],
            std=np.asarray(out.std)[v],
            covisibility0=np.asarray(out.covisibility0),
            covisibility1=np.asarray(out.covisibility1),
            scale0=p0.scale,
            scale1=p1.scale,
            direction=int(out.direction),
            scale=float(out.scale),
            num_proposals=int(out.num_proposals),
            truncated=bool(out.truncated),
            seconds=seconds,
        )


_DEFAULT: dict[str, Matcher] = {}


def match_images(
    image0, image1, *, weights: str | os.PathLike | None = None, model: AdaMatcher | None = None, resize: int | None = 832
) -> MatchResult:
    """Match two images (paths or arrays) with `model`, `weights` (an official checkpoint, a converted
    .npz or a train.py model.npz) or, by default, the bundled model; the compiled function is cached
    per weights file."""
    if model is not None:
        return Matcher(model).match(image0, image1, resize=resize)
    if weights is None:
        from .cli import DEFAULT_MODEL

        if not DEFAULT_MODEL.exists():
            raise ValueError(
                "no default model is bundled in this installation: pass weights= (an official AdaMatcher .ckpt, "
                "a converted .npz such as shared/reference/weights.npz, or a train.py model.npz) or model="
            )
        weights = DEFAULT_MODEL
    key = os.path.abspath(os.fspath(weights))
    if key not in _DEFAULT:
        _DEFAULT[key] = Matcher.from_weights(key)
    return _DEFAULT[key].match(image0, image1, resize=resize)
