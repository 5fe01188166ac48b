"""The benchmark scripts run and report what they promise (their timings are not asserted)."""

import importlib.util
import json

import pytest

from .conftest import REFERENCE, REPO, require


def _load(name):
    spec = importlib.util.spec_from_file_location(name, REPO / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_inference_profile_script_reports_every_stage(tmp_path):
    """benchmarks/profile_inference.py (tiny preset, a small case): every stage timed, with the
    cost model's FLOPs and the fraction of the measured matmul rate."""
    require(REFERENCE / "pair_scannet_shift_480x640.npz")
    mod = _load("profile_inference")
    out = tmp_path / "p.json"
    assert mod.main(["--preset", "tiny", "--cases", "128x160", "--repeats", "1", "--output", str(out)]) == 0
    res = json.loads(out.read_text())
    (r,) = res["results"]
    assert r["hw0"] == [128, 160] and res["meta"]["matmul_rate_gflops"] > 0
    assert set(r["stages"]) == {"backbone", "interaction", "coarse", "fine", "assembly", "whole"}
    for name, s in r["stages"].items():
        assert s["ms"] > 0 and s["compile_s"] > 0, name
    for name in ("backbone", "interaction", "fine", "whole"):
        assert r["stages"][name]["flops"] > 0 and 0 < r["stages"][name]["fraction_of_matmul_rate"], name
    assert r["stages"]["whole"]["flops"] >= r["stages"]["backbone"]["flops"]
