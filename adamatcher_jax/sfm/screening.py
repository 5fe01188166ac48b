"""Co-visibility pair screening: match only the pairs the model predicts to overlap.

AdaMatcher's interaction module predicts, for every 1/8 cell of each image, the probability that
it is seen in the other image (the co-visibility maps). Their means over the valid cells are the
pair's predicted overlap (o0, o1) (`CollectionMatcher.overlap`: the backbone once per image, then
only the interaction's first two stages per pair, a fraction of a full match). Screening keeps:

* for each image, its K candidate partners of highest score whose score is at least the
  threshold (a pair is kept when either of its images picks it);
* then, in decreasing score (Kruskal's order), each candidate at or above the threshold that joins
  two parts the kept pairs leave apart: the joining edges of a maximum spanning forest, so that
  the kept graph is connected wherever the candidates above the threshold connect it (at most
  N - 1 more pairs for N images; an image whose K best partners all lie on one side of the
  scene still links to the rest).

The score of a pair is min(o0, o1): a pair overlaps only if each image sees part of the other.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Screen:
    """Parsed `--pairs covisible:K[:T]` / `--screen K[:T]`: each image's K best partners with a
    predicted overlap of at least T (default `DEFAULT_THRESHOLD`)."""

    k: int
    threshold: float


DEFAULT_THRESHOLD = 0.1


def parse_screen(spec: str, n_images: int, label: str | None = None) -> Screen:
    """`K` or `K:T` -> Screen, with one-line errors naming `label` (the option as given)."""
    label = label or f"--screen {spec}"
    k_txt, _, t_txt = spec.partition(":")
    try:
        k = int(k_txt)
    except ValueError:
        raise ValueError(f"{label}: K must be a whole number (K or K:T, as in 5 or 5:0.1)") from None
    if k < 1:
        raise ValueError(f"{label}: K must be at least 1")
    if k >= n_images:
        raise ValueError(f"{label}: K = {k} partners per image needs more than {n_images} images (at most {n_images - 1})")
    t = DEFAULT_THRESHOLD
    if t_txt:
        try:
            t = float(t_txt)
        except ValueError:
            raise ValueError(f"{label}: the threshold T must be a number in [0, 1], got {t_txt!r}") from None
        if not 0.0 <= t <= 1.0:
            raise ValueError(f"{label}: the threshold T must be in [0, 1], got {t}")
    return Screen(k, t)


def pair_score(o: tuple[float, float]) -> float:
    return min(o)


def select(names: list[str], overlaps: dict[tuple[str, str], tuple[float, float]], screen: Screen) -> tuple[list[tuple[str, str]], dict]:
    """The screened pairs (in the candidates' order) and, per candidate, why it was kept or
    dropped: {"a b": {"overlap": [o0, o1], "kept": bool, "why": ...}}."""
    order = {p: i for i, p in enumerate(overlaps)}  # ties: the candidates' order (deterministic in every process)
    score = {p: pair_score(o) for p, o in overlaps.items()}
    above = [p for p in overlaps if score[p] >= screen.threshold]
    kept, why = set(), {}
    for n in names:
        mine = sorted((p for p in above if n in p), key=lambda p: (-score[p], order[p]))
        for p in mine[: screen.k]:
            kept.add(p)
            why.setdefault(p, f"among the {screen.k} most co-visible partners of {n}")
    # maximum spanning forest of the candidates above the threshold (Kruskal)
    parent = {n: n for n in names}

    def root(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for a, b in kept:
        parent[root(a)] = root(b)
    for p in sorted((p for p in above if p not in kept), key=lambda p: (-score[p], order[p])):
        ra, rb = root(p[0]), root(p[1])
        if ra != rb:
            parent[ra] = rb
            kept.add(p)
            why[p] = "joins two parts of the view graph (spanning forest)"
    report = {}
    for p, o in overlaps.items():
        if p in kept:
            r = why[p]
        elif score[p] >= screen.threshold:
            r = f"not among the {screen.k} most co-visible partners of either image"
        else:
            r = f"predicted overlap {score[p]:.3f} below the threshold {screen.threshold}"
        report[f"{p[0]} {p[1]}"] = {"overlap": [round(o[0], 4), round(o[1], 4)], "kept": p in kept, "why": r}
    return [p for p in overlaps if p in kept], report
