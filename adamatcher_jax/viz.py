"""Pictures of matches: both images side by side, lines coloured by confidence, co-visible areas
shaded (the predicted non-co-visible 1/8 cells are darkened)."""

from __future__ import annotations

import cv2
import numpy as np


def draw_matches(
    image0: np.ndarray,
    image1: np.ndarray,
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    confidence: np.ndarray,
    *,
    covis0=None,
    covis1=None,
    scale0=(1.0, 1.0),
    scale1=(1.0, 1.0),
    max_lines: int = 250,
    title: str | None = None,
) -> np.ndarray:
    """Return an RGB uint8 picture. kpts in original pixels; covis maps at 1/8 of the model input,
    with scale (sx, sy) mapping model-input pixels to original pixels."""
    ims = []
    for im, cov, sc in ((image0, covis0, scale0), (image1, covis1, scale1)):
        im = im.astype(np.float32)
        if cov is not None:
            h, w = im.shape[:2]
            # pixel (x, y) of the original image lies in model-input cell (x / sx / 8, y / sy / 8)
            ys = np.clip((np.arange(h) / sc[1] / 8).astype(int), 0, cov.shape[0] - 1)
            xs = np.clip((np.arange(w) / sc[0] / 8).astype(int), 0, cov.shape[1] - 1)
            on = cov[ys][:, xs] > 0.2
            im = np.where(on[..., None], im, im * 0.35)
        ims.append(im)
    h = max(ims[0].shape[0], ims[1].shape[0])
    w0 = ims[0].shape[1]
    width = w0 + ims[1].shape[1]
    u = max(1.0, max(h, width / 2) / 640)  # drawing unit: text, dots and lines grow with the picture
    gap = int(round(8 * u))
    canvas = np.full((h, width + gap, 3), 255, np.float32)
    canvas[: ims[0].shape[0], :w0] = ims[0]
    canvas[: ims[1].shape[0], w0 + gap :] = ims[1]
    canvas = canvas.clip(0, 255).astype(np.uint8)
    n = len(confidence)
    lo, hi = (float(confidence.min()), float(confidence.max())) if n else (0.0, 1.0)
    t = np.zeros(n) if hi <= lo else (confidence - lo) / (hi - lo)
    colours = _turbo(t) if n else []
    radius, thick = max(1, int(round(1.5 * u))), max(1, int(round(u)))
    # every match as a dot in both images; lines for an even subsample (readable with thousands)
    for i in range(n):
        c = tuple(int(v) for v in colours[i])
        cv2.circle(canvas, (int(round(kpts0[i, 0])), int(round(kpts0[i, 1]))), radius, c, -1)
        cv2.circle(canvas, (int(round(kpts1[i, 0])) + w0 + gap, int(round(kpts1[i, 1]))), radius, c, -1)
    lines = np.linspace(0, n - 1, min(n, max_lines)).astype(int) if n else []
    for i in lines:
        p0 = (int(round(kpts0[i, 0])), int(round(kpts0[i, 1])))
        p1 = (int(round(kpts1[i, 0])) + w0 + gap, int(round(kpts1[i, 1])))
        cv2.line(canvas, p0, p1, tuple(int(v) for v in colours[i]), thick, cv2.LINE_AA)
    text = (title or f"{n} matches") + (f" ({len(lines)} lines drawn)" if n > max_lines else "")
    _text(canvas, text, (int(10 * u), int(28 * u)), 0.8 * u, outline=True)
    legend = _legend(canvas.shape[1], u, (lo, hi), shaded=covis0 is not None or covis1 is not None)
    return np.concatenate([canvas, legend], axis=0)


def _turbo(t: np.ndarray) -> np.ndarray:
    """[N] values in [0, 1] -> [N, 3] RGB uint8 of the turbo colour map."""
    return cv2.applyColorMap(np.uint8(np.clip(255 * np.asarray(t), 0, 255))[:, None], cv2.COLORMAP_TURBO)[:, 0, ::-1]


def _text(img, text, org, scale, *, colour=(255, 255, 255), outline=False):
    thick = max(1, int(round(2 * scale)))
    if outline:
        cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thick + 2 * max(1, thick // 2), cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thick, cv2.LINE_AA)


def _legend(width: int, u: float, conf_range, *, shaded: bool) -> np.ndarray:
    """A white band under the picture: the confidence colour bar and what the darkened areas mean."""
    bh = int(round(36 * u))
    band = np.full((bh, width, 3), 255, np.uint8)
    scale, black = 0.5 * u, (0, 0, 0)
    x, y = int(10 * u), int(24 * u)
    _text(band, "confidence", (x, y), scale, colour=black)
    x += int(95 * u)
    _text(band, f"{conf_range[0]:.2f}", (x, y), scale, colour=black)
    x += int(42 * u)
    bar_w, bar_h = int(160 * u), int(14 * u)
    band[y - bar_h : y, x : x + bar_w] = _turbo(np.linspace(0, 1, bar_w))[None]
    x += bar_w + int(6 * u)
    _text(band, f"{conf_range[1]:.2f}", (x, y), scale, colour=black)
    if shaded:
        x += int(70 * u)
        band[y - bar_h : y, x : x + bar_h] = (60, 60, 60)
        _text(band, "darkened: predicted not co-visible", (x + bar_h + int(6 * u), y), scale, colour=black)
    return band


def save_rgb(path, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"cannot write picture: {path}")


COLORS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75)]


def line_plot(series: dict, *, xlabel: str = "", ylabel: str = "", title: str = "", size=(640, 420), ylim=None) -> np.ndarray:
    """A small dependency-free line plot: {label: (x, y)} -> RGB uint8 image (matplotlib is not a
    dependency of the library)."""
    W, H = size
    left, right, top, bottom = 60, 20, 30, 50
    img = np.full((H, W, 3), 255, np.uint8)
    xs = np.concatenate([np.asarray(x, np.float64) for x, _ in series.values()]) if series else np.zeros(1)
    ys = np.concatenate([np.asarray(y, np.float64) for _, y in series.values()]) if series else np.zeros(1)
    ys = ys[np.isfinite(ys)]
    x0, x1 = float(xs.min()), float(xs.max()) if xs.max() > xs.min() else float(xs.min()) + 1
    y0, y1 = ylim if ylim is not None else (float(ys.min()) if len(ys) else 0.0, float(ys.max()) if len(ys) else 1.0)
    if y1 <= y0:
        y1 = y0 + 1

    def px(x, y):
        return int(left + (x - x0) / (x1 - x0) * (W - left - right)), int(H - bottom - (y - y0) / (y1 - y0) * (H - top - bottom))

    cv2.rectangle(img, (left, top), (W - right, H - bottom), (0, 0, 0), 1)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for k in range(5):
        yv = y0 + (y1 - y0) * k / 4
        cv2.putText(img, f"{yv:.3g}", (4, px(x0, yv)[1] + 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        xv = x0 + (x1 - x0) * k / 4
        cv2.putText(img, f"{xv:.3g}", (px(xv, y0)[0] - 12, H - bottom + 16), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for n, (label, (x, y)) in enumerate(series.items()):
        c = COLORS[n % len(COLORS)]
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        ok = np.isfinite(y)
        pts = np.array([px(a, np.clip(b, y0, y1)) for a, b in zip(x[ok], y[ok])], np.int32)
        if len(pts) > 1:
            cv2.polylines(img, [pts], False, c, 2, cv2.LINE_AA)
        elif len(pts) == 1:
            cv2.circle(img, tuple(int(v) for v in pts[0]), 3, c, -1)
        cv2.putText(img, str(label), (left + 10, top + 18 + 18 * n), font, 0.5, c, 1, cv2.LINE_AA)
    cv2.putText(img, xlabel, (W // 2 - 4 * len(xlabel), H - 12), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, ylabel, (4, 18), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    if title:
        cv2.putText(img, title, (W // 2 - 4 * len(title), 18), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return img
