"""Small procedural texture images (wood grain, checker, keyboard, screen, labels), seeded and deterministic.

Each function returns an image as (h, w, 3) uint8. They give the reconstruction colour cues that plain
colours lack (texture for matching, labels that mark one side of a part).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

SIZE = 128


def _rgb(c: tuple[float, float, float]) -> np.ndarray:
    return np.asarray(c, float).reshape(1, 1, 3)


def _to_u8(img: np.ndarray) -> np.ndarray:
    return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)


def wood(seed: int, light: tuple[float, float, float], dark: tuple[float, float, float],
         size: int = SIZE) -> np.ndarray:
    """Wood grain: wavy bands along v with fine noise. (size, size, 3) uint8."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:size, 0:size] / size
    phase = rng.uniform(0, 2 * np.pi, 3)
    # Rings: a few sinusoids in u bent by a slow wave in v; tiles seamlessly since all periods divide 1.
    bend = 0.06 * np.sin(2 * np.pi * v + phase[0]) + 0.03 * np.sin(4 * np.pi * v + phase[1])
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * 9 * (u + bend) + phase[2])
    grain = rng.normal(0.0, 0.08, (size, 1)) * np.ones((1, size))  # streaks along u
    t = np.clip(0.55 * rings ** 3 + grain + 0.15, 0, 1)[..., None]
    return _to_u8((1 - t) * _rgb(light) + t * _rgb(dark))


def checker(c1: tuple[float, float, float], c2: tuple[float, float, float], n: int = 8,
            size: int = SIZE) -> np.ndarray:
    """An n x n checkerboard. (size, size, 3) uint8."""
    v, u = np.mgrid[0:size, 0:size] * n // size
    t = ((u + v) % 2)[..., None].astype(float)
    return _to_u8((1 - t) * _rgb(c1) + t * _rgb(c2))


def keyboard(size: int = SIZE) -> np.ndarray:
    """Rows of light keys on a dark deck, a wide space bar near the front (bottom of the image)."""
    img = np.ones((size, size, 3)) * _rgb((0.12, 0.12, 0.14))
    rows, cols, m = 5, 12, size // 64 + 1
    kh, kw = size // (rows + 2), size // cols
    for r in range(rows):
        y0 = kh // 2 + r * kh
        ncols = cols if r < rows - 1 else 1
        for c in range(ncols):
            x0, x1 = (c * kw, (c + 1) * kw) if r < rows - 1 else (3 * kw, 9 * kw)
            img[y0 + m:y0 + kh - m, x0 + m:x1 - m] = (0.82, 0.82, 0.85)
    img[size - kh:size - m, size // 2 - kw:size // 2 + kw] = (0.35, 0.35, 0.4)  # touchpad
    return _to_u8(img)


def screen(seed: int, size: int = SIZE) -> np.ndarray:
    """A desktop: blue gradient with a few coloured windows."""
    rng = np.random.default_rng(seed)
    v = np.linspace(0, 1, size)[:, None, None]
    img = (1 - v) * _rgb((0.1, 0.3, 0.7)) + v * _rgb((0.05, 0.1, 0.3))
    img = np.broadcast_to(img, (size, size, 3)).copy()
    for _ in range(3):
        x0, y0 = rng.integers(0, size // 2, 2)
        w, h = rng.integers(size // 5, size // 2, 2)
        img[y0:y0 + h, x0:x0 + w] = rng.uniform(0.5, 1.0, 3)
        img[y0:y0 + max(2, h // 8), x0:x0 + w] = (0.2, 0.2, 0.25)  # title bar
    return _to_u8(img)


def label(bg: tuple[float, float, float], fg: tuple[float, float, float], stripes: int = 3,
          size: int = SIZE) -> np.ndarray:
    """A badge: horizontal stripes of different lengths on a background (marks one side of a part)."""
    img = np.ones((size, size, 3)) * _rgb(bg)
    h = size // (2 * stripes + 1)
    for k in range(stripes):
        y0 = h * (2 * k + 1)
        x1 = int(size * (0.9 - 0.2 * k))
        img[y0:y0 + h, size // 10:x1] = fg
    return _to_u8(img)


def dials(bg: tuple[float, float, float], fg: tuple[float, float, float], n: int = 4,
          size: int = SIZE) -> np.ndarray:
    """A control strip: n round dials with a pointer each (for oven fronts)."""
    img = np.ones((size, size, 3)) * _rgb(bg)
    v, u = np.mgrid[0:size, 0:size] + 0.5
    r = size / (2.5 * n)
    for k in range(n):
        cu, cv = size * (k + 0.5) / n, size / 2
        d2 = (u - cu) ** 2 + (v - cv) ** 2
        img[d2 < r * r] = fg
        pointer = (np.abs(u - cu) < r / 5) & (v < cv) & (v > cv - r)
        img[pointer] = bg
    return _to_u8(img)


def save_png(img: np.ndarray, path: Path) -> None:
    """Write `img` ((h, w, 3) uint8) as PNG; same bytes for the same image."""
    Image.fromarray(img, "RGB").save(path, format="PNG", optimize=False, compress_level=9)
