"""CAPTURE/contact_sheet.png: a few views per state, each as RGB, depth (colour-mapped) and mask."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

CELL = 160  # pixels per image in the sheet
LABEL_H = 18


def depth_to_rgb(depth: np.ndarray) -> np.ndarray:
    """(H, W) depth (0 = none) -> (H, W, 3) uint8, near = yellow, far = purple, none = black."""
    from matplotlib import colormaps

    valid = depth > 0
    out = np.zeros((*depth.shape, 3), dtype=np.uint8)
    if valid.any():
        lo, hi = np.percentile(depth[valid], [1, 99])
        t = np.clip((depth - lo) / max(hi - lo, 1e-9), 0, 1)
        rgb = (colormaps["viridis"](1.0 - t)[..., :3] * 255).astype(np.uint8)
        out[valid] = rgb[valid]
    return out


def _cell(img: np.ndarray) -> Image.Image:
    im = Image.fromarray(img if img.ndim == 3 else np.repeat(img[..., None], 3, axis=2))
    return im.resize((CELL, CELL), Image.NEAREST if img.dtype == np.bool_ else Image.BILINEAR)


def write_contact_sheet(path: Path, rows: dict[str, list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]]) -> None:
    """rows: state name -> [(view index, rgb (H, W, 3) uint8, depth (H, W) float, mask (H, W) bool)]."""
    n_cols = max(len(v) for v in rows.values()) * 3
    n_rows = len(rows)
    sheet = Image.new("RGB", (n_cols * CELL, n_rows * (CELL + LABEL_H)), (40, 40, 40))
    draw = ImageDraw.Draw(sheet)
    for r, (state, views) in enumerate(rows.items()):
        y = r * (CELL + LABEL_H)
        for c, (idx, rgb, depth, mask) in enumerate(views):
            x = c * 3 * CELL
            for k, (img, what) in enumerate(((rgb, "rgb"), (depth_to_rgb(depth), "depth"),
                                             ((mask * 255).astype(np.uint8), "mask"))):
                sheet.paste(_cell(img), (x + k * CELL, y + LABEL_H))
                draw.text((x + k * CELL + 4, y + 3), f"{state} {idx:04d} {what}", fill=(230, 230, 230))
    sheet.save(path)
