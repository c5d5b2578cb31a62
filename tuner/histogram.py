"""The cost histogram, drawn with Pillow: the Monte Carlo command's picture.

matplotlib's import alone (0.3 s here) is a third of the one-second budget of
``lcv montecarlo antipodal --trials 10000``; Pillow (matplotlib's own image library, 17 ms to
import) draws the same chart: bars, axes with round ticks, marker lines with a legend, labels.
Drawn at twice the size and scaled down, so lines and text are smooth.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

SIZE = (770, 440)  # pixels (7 x 4 inches at 110 dpi, as the other pictures)
S = 2  # drawn at S x the size, then scaled down
MARK_COLOURS = [(214, 39, 40), (31, 119, 180), (44, 160, 44)]  # red, blue, green
BAR = (127, 127, 127)
INK = (38, 38, 38)
GRID = (225, 225, 225)


def nice_ticks(lo: float, hi: float, most: int = 7) -> list[float]:
    """Round tick values (1, 2, 2.5 or 5 x 10^k apart) covering [lo, hi], at most ``most``."""
    span = hi - lo if hi > lo else abs(hi) or 1.0
    for step in sorted(
        m * 10.0**e
        for e in range(math.floor(math.log10(span / most)) - 1, math.floor(math.log10(span)) + 2)
        for m in (1.0, 2.0, 2.5, 5.0)
    ):
        first = math.ceil(lo / step - 1e-9) * step
        ticks = [first + k * step for k in range(int((hi - first) / step + 1e-9) + 1)]
        if len(ticks) <= most:
            return [0.0 if abs(t) < step * 1e-9 else t for t in ticks]
    return [lo, hi]


def _label(v: float) -> str:
    return f"{v:,.0f}" if abs(v) >= 100 or v == int(v) else f"{v:.3g}"


def histogram_png(
    costs: np.ndarray, path: str | Path, title: str = "", marks: dict[str, float] | None = None, bins: int = 80
) -> Path:
    """Histogram of episode costs with vertical markers (e.g. {"hand-tuned": 265.4}). The axis
    ends at three times the median or the 99th percentile, whichever is lower (near-collisions
    reach 10^8); the trials beyond are counted in the axis label."""
    path = Path(path)
    costs = np.asarray(costs, dtype=float)
    marks = marks or {}
    lo = float(min([costs.min(), *marks.values()]))
    hi = float(max(min(np.percentile(costs, 99), 3 * np.median(costs)), *marks.values(), lo))
    if hi <= lo:
        hi = lo + 1.0
    beyond = int((costs > hi).sum())
    counts, edges = np.histogram(costs[costs <= hi], bins=bins, range=(lo, hi))

    W, H = SIZE[0] * S, SIZE[1] * S
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    font = ImageFont.load_default(size=11 * S)
    small = ImageFont.load_default(size=10 * S)
    left, right, top, bottom = 70 * S, W - 20 * S, 34 * S, H - 52 * S

    ymax = max(1, int(counts.max()))
    yticks = [t for t in nice_ticks(0, ymax * 1.05, 6) if t >= 0]
    ytop = max(ymax * 1.05, yticks[-1])
    xticks = [t for t in nice_ticks(lo, hi, 7) if lo <= t <= hi]

    def x_px(v: float) -> float:
        return left + (v - lo) / (hi - lo) * (right - left)

    def y_px(n: float) -> float:
        return bottom - n / ytop * (bottom - top)

    for t in yticks:  # grid and y ticks
        y = y_px(t)
        d.line([(left, y), (right, y)], fill=GRID, width=S)
        d.text((left - 6 * S, y), _label(t), font=small, fill=INK, anchor="rm")
    for n, a, b in zip(counts, edges[:-1], edges[1:]):
        if n:
            d.rectangle([x_px(a), y_px(n), max(x_px(b) - S, x_px(a) + S), bottom], fill=BAR)
    d.rectangle([left, top, right, bottom], outline=INK, width=S)
    for t in xticks:
        x = x_px(t)
        d.line([(x, bottom), (x, bottom + 5 * S)], fill=INK, width=S)
        d.text((x, bottom + 7 * S), _label(t), font=small, fill=INK, anchor="ma")
    for value, colour in zip(marks.values(), MARK_COLOURS):
        x = x_px(value)
        for y in range(top, bottom, 12 * S):  # dashed
            d.line([(x, y), (x, min(y + 7 * S, bottom))], fill=colour, width=2 * S)
        _star(d, x, bottom, 9 * S, colour)
    if marks:  # the legend, top right
        rows = [f"{label}: {value:.1f}" for label, value in marks.items()]
        wide = max(d.textlength(r, font=small) for r in rows)
        x0, y0 = right - wide - 40 * S, top + 8 * S
        d.rectangle([x0, y0, right - 8 * S, y0 + (len(rows) * 16 + 8) * S], fill="white", outline=GRID, width=S)
        for k, (row, colour) in enumerate(zip(rows, MARK_COLOURS)):
            cy = y0 + (12 + 16 * k) * S
            _star(d, x0 + 14 * S, cy, 6 * S, colour)
            d.text((x0 + 26 * S, cy), row, font=small, fill=INK, anchor="lm")
    xlabel = "episode cost" + (f"  ({beyond} trials above {hi:.0f} not shown)" if beyond else "")
    d.text(((left + right) / 2, H - 12 * S), xlabel, font=font, fill=INK, anchor="md")
    ylabel = Image.new("RGBA", (int(d.textlength("trials", font=font)) + 4 * S, 16 * S), (255, 255, 255, 0))
    ImageDraw.Draw(ylabel).text((2 * S, 0), "trials", font=font, fill=INK)
    ylabel = ylabel.rotate(90, expand=True)
    img.paste(ylabel, (14 * S, int((top + bottom - ylabel.height) / 2)), ylabel)
    d.text((W / 2, 12 * S), title, font=font, fill=INK, anchor="ma")
    img.resize(SIZE, Image.Resampling.LANCZOS).save(path, optimize=False)
    return path


def _star(d: ImageDraw.ImageDraw, x: float, y: float, r: float, colour) -> None:
    """A five-pointed star of outer radius r centred at (x, y) [pixels]."""
    pts = [
        (
            x + (r if k % 2 == 0 else 0.45 * r) * math.sin(k * math.pi / 5),
            y - (r if k % 2 == 0 else 0.45 * r) * math.cos(k * math.pi / 5),
        )
        for k in range(10)
    ]
    d.polygon(pts, fill=colour)
