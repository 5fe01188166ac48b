"""Reconstructions against ground-truth poses: a similarity alignment of the camera centres, centre
errors as a fraction of the scene's extent, and relative-rotation errors over all image pairs.

Poses are world-to-camera: x_cam = R x_world + t; the centre is -R^T t.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def poses_from_relative(pairs_json: str | Path, scene: str) -> dict[str, np.ndarray]:
    """Absolute 4x4 world-to-camera poses of one scene of a pose pairs file
    (`shared/data/pose/strecha/pairs.json`: `T_0to1` maps camera-0 coordinates to camera 1) by chaining
    the consecutive pairs (frame_gap 1) from the scene's first image, which becomes the world frame."""
    rows = [r for r in json.loads(Path(pairs_json).read_text()) if r["scene"] == scene]
    if not rows:
        raise ValueError(f"{pairs_json}: no pairs of scene {scene!r}")
    step = {Path(r["image0"]).name: (Path(r["image1"]).name, np.asarray(r["T_0to1"], float)) for r in rows if r.get("frame_gap", 1) == 1}
    firsts = set(step) - {v[0] for v in step.values()}
    if len(firsts) != 1:
        raise ValueError(f"{pairs_json}: the consecutive pairs of {scene} do not form one chain")
    name = firsts.pop()
    poses = {name: np.eye(4)}
    while name in step:
        nxt, T = step[name]
        poses[nxt] = T @ poses[name]
        name = nxt
    return poses


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Scale s, rotation R, translation t minimising |s R src + t - dst|^2 (Umeyama 1991)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var = (a**2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var) if var > 0 else 1.0
    return s, R, mu_d - s * R @ mu_s


def rotation_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def pose_errors(cams: dict[str, dict], gt: dict[str, np.ndarray]) -> dict:
    """`cams`: name -> {R, t, centre} of the reconstruction (`colmap.cameras`); `gt`: name -> 4x4.
    Centre errors after aligning the registered centres to the truth (needs >= 3 registered),
    as a fraction of the ground-truth extent (the largest distance between two true centres)."""
    names = sorted(set(cams) & set(gt))
    out = {"registered": len(names), "of": len(gt)}
    if len(names) < 2:
        return out
    Cg = np.array([-gt[n][:3, :3].T @ gt[n][:3, 3] for n in names])
    Cr = np.array([cams[n]["centre"] for n in names])
    rot = []
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            Rg = gt[names[j]][:3, :3] @ gt[names[i]][:3, :3].T
            Rr = cams[names[j]]["R"] @ cams[names[i]]["R"].T
            rot.append(rotation_angle_deg(Rr @ Rg.T))
    out["rotation_error_deg"] = {"median": float(np.median(rot)), "max": float(np.max(rot))}
    all_c = np.array([-g[:3, :3].T @ g[:3, 3] for g in gt.values()])
    extent = max(float(np.linalg.norm(all_c[:, None] - all_c[None], axis=-1).max()), 1e-12)
    if len(names) >= 3:
        s, R, t = umeyama(Cr, Cg)
        err = np.linalg.norm((s * (R @ Cr.T)).T + t - Cg, axis=1) / extent
        out["centre_error_fraction"] = {"median": float(np.median(err)), "max": float(np.max(err))}
    return out


def localization_errors(cams: dict[str, dict], queries: dict[str, dict], gt: dict[str, np.ndarray]) -> dict[str, dict]:
    """Errors of localised query poses against the truth: the model is aligned to the ground truth
    by the similarity of its registered database cameras' centres (`umeyama`, >= 3 of them), the
    query's pose carried through it. `cams`: the database cameras (`colmap.cameras`); `queries`:
    name -> {"R", "t"} (world to camera in the model's frame); `gt`: name -> 4x4 world-to-camera.
    Returns name -> {rotation_deg, position (ground-truth units), position_fraction (of the extent
    of the true centres)}."""
    names = sorted(set(cams) & set(gt))
    if len(names) < 3:
        raise ValueError(f"aligning the model to the ground truth needs 3 registered cameras with known poses, got {len(names)}")
    Cg = np.array([-gt[n][:3, :3].T @ gt[n][:3, 3] for n in names])
    s, Ra, ta = umeyama(np.array([cams[n]["centre"] for n in names]), Cg)
    all_c = np.array([-g[:3, :3].T @ g[:3, 3] for g in gt.values()])
    extent = max(float(np.linalg.norm(all_c[:, None] - all_c[None], axis=-1).max()), 1e-12)
    out = {}
    for q, p in queries.items():
        R, t = np.asarray(p["R"], float), np.asarray(p["t"], float)
        c = s * Ra @ (-R.T @ t) + ta  # the query's centre in the ground truth's frame
        c_true = -gt[q][:3, :3].T @ gt[q][:3, 3]
        rot = rotation_angle_deg((R @ Ra.T) @ gt[q][:3, :3].T)  # x_model = Ra^T (x_gt - ta) / s
        d = float(np.linalg.norm(c - c_true))
        out[q] = {"rotation_deg": rot, "position": d, "position_fraction": d / extent}
    return out
