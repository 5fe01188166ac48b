"""Benchmark pipelines, one import for all three parts: readers for each dataset layout
(`readers`), matchers behind one interface and the cached runner (`runner`), Markdown / PNG
reports (`reports`).

Readers return `Pair` records; `evaluate(pairs, matcher, out_dir)` matches every pair once
(predictions cached as .npz per pair under out_dir/predictions), computes the metrics, and writes
`summary.json` with the matcher settings, the protocol and the software versions.
"""

from .readers import Pair, homography_index, hpatches, megadepth_scene_info, pose_pairs, scannet_test
from .reports import describe, markdown_table, plot_accuracy
from .runner import AdaMatcherMatcher, RefinedMatcher, SIFTMatcher, evaluate, versions

__all__ = [
    "AdaMatcherMatcher",
    "Pair",
    "RefinedMatcher",
    "SIFTMatcher",
    "describe",
    "evaluate",
    "homography_index",
    "hpatches",
    "markdown_table",
    "megadepth_scene_info",
    "plot_accuracy",
    "pose_pairs",
    "scannet_test",
    "versions",
]
