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

from . import io, program_cache, xla_options
from .api import functional
from .nn.model import AdaMatcher


@dataclass
class MatchResult:
    """Valid matches only (N of them), in original-image pixel coordinates (x, y).

    keypoints0, keypoints1 [N, 2] float32; confidence [N]; std [N] refinement spread;
    covisibility0/1 [h/8, w/8] co-visibility probabilities of the (resized, padded) model input;
    scale0/1 (sx, sy) from model-input to original pixels; direction, scale, truncated as in `Matches`;
    seconds: wall time of the model call (after compilation).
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
    """A model with its jitted forward pass, compiled once per input size.

    compilation_cache: turn on JAX's persistent compilation cache (`adamatcher_jax.compile_cache`;
    opt out with False or ADAMATCHER_JAX_NO_CACHE=1), so that another process matching images of
    the same sizes loads the compiled function instead of compiling it again.
    """

    def __init__(self, model: AdaMatcher, *, compilation_cache: bool = True):
        from . import compile_cache

        self.cache_dir = compile_cache.enable() if compilation_cache else None
        self.model = model
        self._apply, self.variables = functional(model)
        self._graph = program_cache.graph_id(model)  # the graph the functions above took
        batched, _ = functional(model, batch_axis="pairs")
        self._apply_batch = jax.vmap(batched, in_axes=(None, 0, 0, 0, 0, 0, 0), axis_name="pairs")
        self._compiled: dict = {}

    @classmethod
    def from_weights(cls, path: str | os.PathLike, cfg=None, *, overrides=None, log=None, **kw) -> Matcher:
        """`convert.load_official(path, cfg, overrides=..., log=...)` (the caller's config fields win
        over a config saved with the weights) wrapped in a Matcher."""
        from .convert import load_official

        return cls(load_official(path, cfg, overrides=overrides, log=log), **kw)

    @property
    def num_params(self) -> int:
        return int(sum(np.size(x) for x in jax.tree.leaves(self.variables[0])))

    def prepare(self, image0, image1, *, resize: int | None = 832, square: bool = True):
        """RGB uint8 originals and the two model inputs (`io.PreparedImage`)."""
        rgb0 = io.as_rgb_uint8(image0, "image0")
        rgb1 = io.as_rgb_uint8(image1, "image1")
        return rgb0, rgb1, io.prepare(rgb0, resize, square=square), io.prepare(rgb1, resize, square=square)

    @staticmethod
    def _key(p0, p1):
        return p0.image.shape, p1.image.shape

    def compile(self, p0: io.PreparedImage, p1: io.PreparedImage, log=None, *, batch: int | None = None):
        """The executable for these input sizes (compiled, or loaded from the persistent cache);
        `batch`: for stacks of that many pairs (`match_batch`)."""
        key = self._key(p0, p1) + (batch,)
        if key not in self._compiled:
            from . import compile_cache

            (h0, w0), (h1, w1) = p0.image.shape[:2], p1.image.shape[:2]
            if log:
                where = f"cached in {self.cache_dir} for the next call" if self.cache_dir else "not cached: --no-cache"
                what = "" if batch is None else f" (batches of {batch} pairs)"
                log(f"compiling for {h0}x{w0} + {h1}x{w1}{what} ({where}) ...")
            hits0, _ = compile_cache.counts()
            t = time.perf_counter()
            args = (p0.image, p1.image, p0.mask, p1.mask, p0.scale, p1.scale)
            if batch is None:
                fn, name = self._apply, "Matcher.forward"
            else:
                args = [jax.ShapeDtypeStruct((batch, *np.shape(a)), np.asarray(a).dtype) for a in args]
                fn, name = self._apply_batch, "Matcher.forward_batch"
            opts = xla_options.compiler_options()
            prog = program_cache.compiled(
                name, fn, (self.variables, *args), graph=self._graph, compiler_options=opts, enabled=self.cache_dir is not None
            )
            self._compiled[key] = prog
            if log:
                how = "loaded from the compilation cache" if compile_cache.counts()[0] > hits0 else "compiled"
                traced = " (its traced program read from the program cache)" if prog.cached == "read" else ""
                log(f"{how} in {time.perf_counter() - t:.1f} s{traced}")
        return self._compiled[key]

    def match(self, image0, image1, *, resize: int | None = 832, square: bool = True, log=None) -> MatchResult:
        """Match two images (paths, or RGB arrays uint8 / float in [0, 1]). `resize`: longest side
        of the model input (None: pad only); `square`: pad to a square (the MegaDepth protocol).
        `log`: a callable that receives progress lines (e.g. print) when it compiles."""
        _, _, p0, p1 = self.prepare(image0, image1, resize=resize, square=square)
        return self.match_prepared(p0, p1, log=log)

    def match_prepared(self, p0: io.PreparedImage, p1: io.PreparedImage, *, log=None) -> MatchResult:
        fn = self.compile(p0, p1, log=log)
        t = time.perf_counter()
        out = fn(self.variables, p0.image, p1.image, p0.mask, p1.mask, p0.scale, p1.scale)
        out = jax.device_get(out)
        return _result(out, p0, p1, time.perf_counter() - t)

    def match_batch(self, pairs, *, resize: int | None = 832, square: bool = True, log=None) -> list[MatchResult]:
        """Match several pairs [(image0, image1), ...] in one vmapped call. The inputs of all pairs
        must have the same sizes (square padding with one `resize`, the default, gives that). The
        pairs share one refinement canvas, the largest any of them needs, which keeps every
        result equal to its single-pair `match` (up to float rounding). `seconds` of each result
        is the batch's time divided by the number of pairs."""
        return self.match_prepared_batch([self.prepare(a, b, resize=resize, square=square)[2:] for a, b in pairs], log=log)

    def match_prepared_batch(self, prepared, *, log=None, batch: int | None = None) -> list[MatchResult]:
        """`match_batch` of prepared pairs [(p0, p1), ...]. `batch`: run as a batch of this size,
        repeating the last pair to fill it (so a short last batch reuses the compiled program)."""
        if not prepared:
            raise ValueError("match_batch needs at least one pair")
        n = len(prepared)
        if batch is not None:
            if n > batch:
                raise ValueError(f"{n} pairs do not fit a batch of {batch}")
            prepared = list(prepared) + [prepared[-1]] * (batch - n)
        key = self._key(*prepared[0])
        for i, pp in enumerate(prepared):
            if self._key(*pp) != key:
                raise ValueError(
                    f"match_batch: pair {i} gives inputs {pp[0].image.shape[:2]} + {pp[1].image.shape[:2]}, pair 0 "
                    f"{key[0][:2]} + {key[1][:2]}; a batch needs equal sizes (square=True with one resize gives them)"
                )
        fn = self.compile(*prepared[0], log=log, batch=len(prepared))
        stacked = [np.stack([getattr(pp[j], f) for pp in prepared]) for f in ("image", "mask", "scale") for j in (0, 1)]
        im0, im1, m0, m1, s0, s1 = stacked
        t = time.perf_counter()
        out = jax.device_get(fn(self.variables, im0, im1, m0, m1, s0, s1))
        seconds = (time.perf_counter() - t) / len(prepared)
        return [_result(jax.tree.map(lambda x, i=i: x[i], out), p0, p1, seconds) for i, (p0, p1) in enumerate(prepared[:n])]


def _result(out, p0, p1, seconds: float) -> MatchResult:
    """MatchResult (valid slots only, original pixels) of one pair's device output."""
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
        from .bundled import default_weights

        weights = default_weights()
    key = os.path.abspath(os.fspath(weights))
    if key not in _DEFAULT:
        _DEFAULT[key] = Matcher.from_weights(key)
    return _DEFAULT[key].match(image0, image1, resize=resize)
