"""Benchmark reports: the one-line description of a result's settings, Markdown tables, PNG plots."""

from __future__ import annotations

import numpy as np


def describe(settings: dict) -> str:
    """One line naming what produced a result: matcher, weights, input protocol, thresholds, RANSAC."""
    m, pr = settings["matcher"], settings.get("protocol", {})
    if m.get("matcher") == "adamatcher-jax":
        c = m.get("model", {})
        resize = "none (pad only)" if m.get("resize") is None else m.get("resize")
        what = (
            f"adamatcher-jax, weights {m.get('weights')} (sha256 {m.get('weights_sha256')}), resize {resize}, "
            f"square padding {'on' if m.get('square') else 'off'}, {m.get('assignment')} assignment, "
            f"proposal threshold {c.get('inference_conf_threshold')}, co-visibility threshold {c.get('cas_threshold')}, "
            f"<= {c.get('max_matches')} matches, {c.get('compute_dtype')}"
        )
    else:
        what = ", ".join(f"{k} {v}" for k, v in m.items())
    if settings.get("benchmark") in ("homography", "hpatches"):
        proto = f"RANSAC homography {pr.get('ransac_homography_px')} px, corner error"
    else:
        proto = (
            f"RANSAC essential {pr.get('ransac_pose_px')} px / mean focal, "
            f"confidence {pr.get('ransac_conf')}, {pr.get('ransac_runs')} run(s)"
        )
    return f"{settings.get('benchmark')}: {what}; {proto}"


def markdown_table(summaries: dict, keys) -> str:
    """{label: summary} -> Markdown table of the chosen metric keys."""
    lines = ["| method | pairs | " + " | ".join(keys) + " |", "|---|---|" + "---|" * len(keys)]
    for label, s in summaries.items():
        m = s["metrics"]
        cells = [f"{m[k]:.3f}" if isinstance(m.get(k), float) else str(m.get(k, "-")) for k in keys]
        lines.append(f"| {label} | {s['pairs']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_accuracy(summaries: dict, path, *, kind: str = "homography", max_t: float = 10.0):
    """Accuracy (fraction of pairs with error <= t) against the threshold t, one curve per method, as PNG."""
    from ..viz import line_plot, save_rgb

    key = "corner_error" if kind == "homography" else "pose_error"
    ts = np.linspace(0, max_t, 101)
    series = {}
    for label, s in summaries.items():
        e = np.array([r.get(key, np.inf) for r in s["per_pair"]], np.float64)
        series[label] = (ts, [float(np.mean(e <= t)) for t in ts])
    unit = "corner error [px]" if kind == "homography" else "pose error [deg]"
    save_rgb(path, line_plot(series, xlabel=f"threshold: {unit}", ylabel="accuracy", ylim=(0, 1)))
