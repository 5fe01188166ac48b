"""Matching many pairs of a photo collection: the backbone once per image, the pair stages per pair.

The backbone's features belong to one image (about two thirds of a forward pass), so
`CollectionMatcher` computes them once per image, keeps them in a cache bounded in bytes (an
image evicted and needed again is recomputed), and runs only the interaction, assignment and
refinement per pair (`AdaMatcher.match_features`). The results equal `Matcher.match` on the same
pair (tested). Pairs of the same input sizes run in vmapped batches of `batch` pairs sharing one
refinement canvas; the compiled programs go to the persistent compilation cache.
"""

from __future__ import annotations

import collections
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from .. import io, program_cache, xla_options
from ..matcher import MatchResult, _result
from ..nn.model import AdaMatcher


@dataclass
class Stats:
    backbone_runs: int = 0
    pairs: int = 0
    backbone_seconds: float = 0.0
    pair_seconds: float = 0.0
    compile_seconds: float = 0.0
    screened: int = 0
    screen_seconds: float = 0.0


class CollectionMatcher:
    """Match pairs of named images with one model.

    `prepare(name) -> io.PreparedImage` supplies each image's model input (resized and padded as
    `Matcher.prepare` does). `cache_bytes` bounds the device memory held by cached features.
    `devices`: the local devices to spread batches over (default: all local devices of the default
    backend); a batch runs on the device that holds its inputs, dispatched asynchronously.
    """

    def __init__(self, model: AdaMatcher, prepare, *, cache_bytes: int = 4 << 30, devices=None, compilation_cache: bool = True):
        from .. import compile_cache

        self._program_cache = bool(compilation_cache and compile_cache.enable())
        self.model, self.prepare = model, prepare
        graphdef, params, rest = nnx.split(model, nnx.Param, ...)
        self._graph = program_cache.graph_id(model)  # the graph the functions below take
        self.variables = (params, rest)
        self.devices = list(devices) if devices is not None else jax.local_devices()
        self._vars_on = {d: jax.device_put(self.variables, d) for d in self.devices}

        def features(variables, image):
            return nnx.merge(graphdef, *variables).image_features(image)

        def pair(variables, f8_0, f2_0, f8_1, f2_1, mask0, mask1, scale0, scale1):
            return nnx.merge(graphdef, *variables).match_features(f8_0, f2_0, f8_1, f2_1, mask0, mask1, scale0, scale1, batch_axis="pairs")

        def covisible(variables, f8_0, f8_1, mask0, mask1):
            return nnx.merge(graphdef, *variables).covisibility_features(f8_0, f8_1, mask0, mask1)

        self._features = features
        self._covisible = jax.vmap(covisible, in_axes=(None, 0, 0, 0, 0))
        self._pairs = jax.vmap(pair, in_axes=(None, 0, 0, 0, 0, 0, 0, 0, 0), axis_name="pairs")
        self._cache: collections.OrderedDict = collections.OrderedDict()
        self._cache_bytes, self._limit = 0, cache_bytes
        self._prepared: dict[str, io.PreparedImage] = {}
        self._compiled: dict = {}
        self.stats = Stats()

    # ------------------------------------------------------------ features
    def _prep(self, name: str) -> io.PreparedImage:
        if name not in self._prepared:
            self._prepared[name] = self.prepare(name)
        return self._prepared[name]

    def features(self, name: str, device=None):
        """(f8, f2) of one image on `device`, from the cache or computed now."""
        device = device or self.devices[0]
        key = (name, device)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        p = self._prep(name)
        image = jax.device_put(p.image, device)
        fn = self._program("CollectionMatcher.features", self._features, ("features", image.shape, device), (self._vars_on[device], image))
        t = time.perf_counter()
        f = fn(self._vars_on[device], image)
        jax.block_until_ready(f)
        self.stats.backbone_runs += 1
        self.stats.backbone_seconds += time.perf_counter() - t
        size = sum(x.size * x.dtype.itemsize for x in f)
        self._cache[key] = f
        self._cache_bytes += size
        while self._cache_bytes > self._limit and len(self._cache) > 1:
            _, old = self._cache.popitem(last=False)
            self._cache_bytes -= sum(x.size * x.dtype.itemsize for x in old)
        return f

    def input_sizes(self) -> dict[str, int]:
        """How many of the images prepared so far have each model input size ("HxW")."""
        return dict(collections.Counter(f"{p.image.shape[0]}x{p.image.shape[1]}" for p in self._prepared.values()))

    # ------------------------------------------------------------ pairs
    def _chunks(self, pairs: list[tuple[str, str]], batch: int) -> list[list[tuple[str, str]]]:
        """`pairs` grouped by input sizes (one compiled program per group), in chunks of `batch`."""
        if batch < 1:
            raise ValueError(f"batch must be >= 1, got {batch}")
        groups: dict = collections.OrderedDict()
        for a, b in pairs:
            groups.setdefault((self._prep(a).image.shape, self._prep(b).image.shape), []).append((a, b))
        return [g[i : i + batch] for g in groups.values() for i in range(0, len(g), batch)]

    def match(self, pairs: list[tuple[str, str]], *, batch: int = 1, log=None, on_result=None) -> dict[tuple[str, str], MatchResult]:
        """Match `pairs` [(name0, name1), ...]; `on_result(pair, result)` hears each as it is done
        (to write it at once, so an interrupted run keeps its work)."""
        out = {}
        chunks = self._chunks(pairs, batch)
        for k in range(0, len(chunks), len(self.devices)):
            launched = []
            for dev, chunk in zip(self.devices, chunks[k : k + len(self.devices)]):
                launched.append((chunk, self._launch(chunk, batch, dev, log)))
            for chunk, (t, res) in launched:
                res = jax.device_get(res)
                seconds = (time.perf_counter() - t) / len(chunk)
                self.stats.pair_seconds += seconds * len(chunk)
                for i, (a, b) in enumerate(chunk):
                    r = _result(jax.tree.map(lambda x, i=i: x[i], res), self._prep(a), self._prep(b), seconds)
                    out[(a, b)] = r
                    self.stats.pairs += 1
                    if on_result is not None:
                        on_result((a, b), r)
        return out

    def overlap(
        self, pairs: list[tuple[str, str]], *, batch: int = 8, log=None, maps: dict | None = None
    ) -> dict[tuple[str, str], tuple[float, float]]:
        """The model's predicted overlap of each pair: (o0, o1), the mean co-visibility probability
        over the valid 1/8 cells of image 0 (seen in image 1) and of image 1 (seen in image 0), from
        the cached coarse features and the interaction's first two stages only
        (`AdaMatcher.covisibility_features`); vmapped batches of `batch` pairs of equal sizes.
        `maps`: a dict that receives each pair's co-visibility maps (cas0, cas1) [H/8, W/8]."""
        out, dev = {}, self.devices[0]
        for chunk in self._chunks(pairs, batch):
            full = chunk + [chunk[-1]] * (batch - len(chunk))
            p0, p1 = [self._prep(a) for a, _ in full], [self._prep(b) for _, b in full]
            args = (
                jnp.stack([self.features(a, dev)[0] for a, _ in full]),
                jnp.stack([self.features(b, dev)[0] for _, b in full]),
                jax.device_put(np.stack([p.mask for p in p0]), dev),
                jax.device_put(np.stack([p.mask for p in p1]), dev),
            )
            key = ("overlap", tuple(a.shape for a in args), dev)
            if key not in self._compiled and log:
                (h0, w0), (h1, w1) = p0[0].image.shape[:2], p1[0].image.shape[:2]
                log(f"compiling the co-visibility screen for {h0}x{w0} + {h1}x{w1} pairs, batches of {batch} ...")
            fn = self._program("CollectionMatcher.covisible", self._covisible, key, (self._vars_on[dev], *args))
            t = time.perf_counter()
            cas0, cas1 = jax.device_get(fn(self._vars_on[dev], *args))
            self.stats.screen_seconds += time.perf_counter() - t
            for j, pair in enumerate(chunk):
                v0, v1 = p0[j].mask[::8, ::8], p1[j].mask[::8, ::8]
                out[pair] = (float(cas0[j][v0].mean()), float(cas1[j][v1].mean()))
                if maps is not None:
                    maps[pair] = (cas0[j], cas1[j])
                self.stats.screened += 1
        return out

    def _launch(self, chunk, batch, device, log):
        full = list(chunk) + [chunk[-1]] * (batch - len(chunk))  # a short last batch reuses the program
        f0 = [self.features(a, device) for a, _ in full]
        f1 = [self.features(b, device) for _, b in full]
        p0 = [self._prep(a) for a, _ in full]
        p1 = [self._prep(b) for _, b in full]
        args = (
            jnp.stack([f[0] for f in f0]),
            jnp.stack([f[1] for f in f0]),
            jnp.stack([f[0] for f in f1]),
            jnp.stack([f[1] for f in f1]),
            *(
                jax.device_put(np.stack([getattr(p, f) for p in ps]), device)
                for f, ps in (("mask", p0), ("mask", p1), ("scale", p0), ("scale", p1))
            ),
        )
        key = (tuple(a.shape for a in args), device)
        if key not in self._compiled and log:
            (h0, w0), (h1, w1) = p0[0].image.shape[:2], p1[0].image.shape[:2]
            log(f"compiling the pair stages for {h0}x{w0} + {h1}x{w1}, batches of {batch} ...")
        fn = self._program("CollectionMatcher.pairs", self._pairs, key, (self._vars_on[device], *args))
        t = time.perf_counter()
        return t, fn(self._vars_on[device], *args)

    def _program(self, name: str, fn, key, args):
        """The compiled program of `fn` for `args` (once per key; the traced program from the
        program cache where the compilation cache is on)."""
        if key not in self._compiled:
            t = time.perf_counter()
            self._compiled[key] = program_cache.compiled(
                name, fn, args, graph=self._graph, compiler_options=xla_options.compiler_options(), enabled=self._program_cache
            )
            self.stats.compile_seconds += time.perf_counter() - t
        return self._compiled[key]
