#!/usr/bin/env python3
"""Per-pair table of several `adamatcher-jax eval` runs side by side -> Markdown (and JSON).

    python benchmarks/compare_pairs.py shipped=/tmp/ev_ship sift=/tmp/ev_sift [--md OUT.md] [--json OUT.json]

Each RUN is an eval output directory (its summary.json), optionally named NAME=DIR. Homography
runs: matches / corner error (px) / MMA@3 / localisation error (median reprojection error of the
matches within 5 px, `metrics.localisation_error`) per pair, with the dataset's pair type, and the
pairs each run solves at 3 px; pose runs: matches / pose error (deg). Pairs are listed in the first
run's order; a pair missing from a run is marked '-'.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _load(spec: str) -> tuple[str, dict]:
    name, _, path = spec.rpartition("=")
    f = Path(path) / "summary.json"
    if not f.exists():
        raise SystemExit(f"compare_pairs: no summary.json in {path} (an `adamatcher-jax eval ... --out DIR` directory)")
    s = json.loads(f.read_text())
    if "per_pair" not in s:
        raise SystemExit(f"compare_pairs: {f} has no per_pair results")
    return name or Path(path).name, s


def _types(data_root: Path) -> dict:
    """Pair id -> pair type of the shared/data homography index (empty without one)."""
    if not (data_root / "homography" / "index.json").exists():
        return {}
    from adamatcher_jax.evaluation.readers import homography_index

    return {p.id: p.meta.get("type") or "" for p in homography_index(data_root)}


def _fmt(x: float, d: int = 2) -> str:
    return "nan" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{d}f}"


def table(runs: list[tuple[str, dict]], types: dict | None = None) -> tuple[str, dict]:
    types = types or {}
    per = [{r["id"]: r for r in s["per_pair"]} for _, s in runs]
    homography = all("corner_error" in r for r in runs[0][1]["per_pair"])
    head = "matches / corner err / MMA@3 / loc. err" if homography else "matches / pose err (deg)"
    lines = ["| pair | type | " + " | ".join(f"{n}: {head}" for n, _ in runs) + " |", "|---|---|" + "---|" * len(runs)]
    for pid in per[0]:
        cells = []
        for p in per:
            r = p.get(pid)
            if r is None:
                cells.append("-")
            elif homography:
                cells.append(f"{r['matches']} / {_fmt(r['corner_error'])} / {_fmt(r['mma@3'])} / {_fmt(r.get('loc_err@5', float('nan')))}")
            else:
                cells.append(f"{r['matches']} / {_fmt(r['pose_error'])}")
        lines.append(f"| {pid} | {types.get(pid, '')} | " + " | ".join(cells) + " |")
    summary = {}
    for (n, s), p in zip(runs, per):
        rec = {"pairs": len(p), "metrics": s.get("metrics", {})}
        if homography:
            rec["solved@3px"] = sorted(k for k, r in p.items() if r["corner_error"] <= 3)
            loc = [r["loc_err@5"] for r in p.values() if not math.isnan(r.get("loc_err@5", float("nan")))]
            rec["median_loc_err@5"] = statistics.median(loc) if loc else float("nan")
        summary[n] = rec
    if homography:
        lines.append("")
        for n, r in summary.items():
            err = _fmt(r["median_loc_err@5"])
            lines.append(f"{n}: {len(r['solved@3px'])} of {r['pairs']} pairs within 3 px, median localisation error {err} px")
    return "\n".join(lines) + "\n", summary


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", metavar="[NAME=]DIR")
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"), help="shared/data (pair types)")
    ap.add_argument("--md", help="write the table here too")
    ap.add_argument("--json", help="per-run summary (pairs solved at 3 px, median localisation error)")
    a = ap.parse_args(argv)
    md, summary = table([_load(r) for r in a.runs], _types(Path(a.data)))
    print(md, end="")
    if a.md:
        Path(a.md).write_text(md)
    if a.json:
        Path(a.json).write_text(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
