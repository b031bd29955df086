"""The live strip chart of the teleoperation app and JPEG/PNG encoding of its images.

:class:`StripChart` draws operator, goal and block angle over the last seconds into an RGB array with
NumPy (about 1 ms a frame; matplotlib would cost more than a control period). The three series are put
on **one unwrapped scale**: each is continued across the +-pi seam from its previous sample, and a series'
first sample is put on the branch nearest the block angle. A slider that jumps from +2.38 to -1.20 rad
(the short way round: +2.70 rad) is therefore drawn at +5.08 rad, where the goal and the block go, not
2 pi below them. Colours come from :data:`efold_lib.plots.PALETTE`.
"""

from __future__ import annotations

import io
import math
from collections import deque

import numpy as np

from efold_lib.goals import DT
from efold_lib.plots import PALETTE, rgb

__all__ = ["StripChart", "encode_image", "legend_html"]

_TWO_PI = 2.0 * math.pi


def encode_image(rgb_image: np.ndarray, fmt: str = "jpeg", quality: int = 80) -> bytes:
    """RGB uint8 (H, W, 3) -> JPEG or PNG bytes (Pillow)."""
    from PIL import Image

    buf = io.BytesIO()
    img = Image.fromarray(np.ascontiguousarray(rgb_image))
    if fmt == "jpeg":
        img.save(buf, format="JPEG", quality=quality)
    else:
        img.save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _near(value: float, ref: float) -> float:
    """``value`` shifted by a multiple of 2 pi to lie within pi of ``ref``."""
    return ref + math.remainder(value - ref, _TWO_PI)


def legend_html(seconds: float, y_range: tuple[float, float]) -> str:
    """The chart's legend line in the palette's colours."""
    lo, hi = y_range
    return (
        f"<span style='color:{PALETTE['block']}'><b>block angle</b></span> &nbsp; "
        f"<span style='color:{PALETTE['goal']}'><b>goal</b></span> &nbsp; "
        f"<span style='color:{PALETTE['operator']}'><b>operator</b></span> &nbsp; "
        f"<span style='background:{PALETTE['hold']}'>HOLD</span><br>"
        f"last {seconds:.0f} s, {lo:+.2f} .. {hi:+.2f} rad (grid every pi/2; one unwrapped scale)"
    )


class StripChart:
    """A scrolling chart of operator, goal and block angle drawn into an RGB array (see the module docstring).

    ``seconds`` of history, ``width`` x ``height`` pixels; the y range follows the data (at least 1 rad).
    The stored series (:attr:`goal`, :attr:`angle`, :attr:`operator`) are the unwrapped values drawn.
    """

    def __init__(self, seconds: float = 10.0, width: int = 360, height: int = 120) -> None:
        self.n = max(2, int(round(seconds / DT)))
        self.width, self.height = int(width), int(height)
        self.goal: deque[float] = deque(maxlen=self.n)
        self.angle: deque[float] = deque(maxlen=self.n)
        self.operator: deque[float] = deque(maxlen=self.n)
        self.hold: deque[bool] = deque(maxlen=self.n)
        self.y_range = (-1.0, 1.0)
        self._last: dict[str, float | None] = {"goal": None, "angle": None, "operator": None}

    def _continue(self, name: str, value: float | None, ref: float) -> float:
        """``value`` continued from the series' previous sample (or, for its first one, nearest ``ref``)."""
        if value is None or not math.isfinite(value):
            return math.nan
        last = self._last[name]
        out = _near(value, ref if last is None else last)
        self._last[name] = out
        return out

    def append(self, goal: float, angle: float, hold: bool = False, operator: float | None = None) -> None:
        """One control step: the goal sent, the block angle, HOLD, the operator's angle (``None``: unknown)."""
        a = float(angle)
        if not math.isfinite(a):
            a_un = math.nan
        else:
            a_un = self._continue("angle", a, a)
        ref = a_un if math.isfinite(a_un) else 0.0
        self.angle.append(a_un)
        self.goal.append(self._continue("goal", float(goal), ref))
        self.operator.append(self._continue("operator", None if operator is None else float(operator), ref))
        self.hold.append(bool(hold))

    def clear(self) -> None:
        for d in (self.goal, self.angle, self.operator, self.hold):
            d.clear()
        self._last = {k: None for k in self._last}

    def _trace(self, img: np.ndarray, values: np.ndarray, lo: float, hi: float, colour: np.ndarray) -> None:
        h, w = self.height, self.width
        m = values.size
        if m < 2:
            return
        x = np.linspace(0, w - 1, self.n)[-m:].round().astype(int)
        y = (h - 1) - (values - lo) / (hi - lo) * (h - 1)
        y = np.clip(np.nan_to_num(y, nan=-1e9), -1, h)
        ok = np.isfinite(values)
        rows = np.arange(h)[:, None]
        for j in range(1, m):
            if not (ok[j] and ok[j - 1]):
                continue
            x0, x1 = x[j - 1], x[j]
            y0, y1 = sorted((y[j - 1], y[j]))
            cols = slice(x0 + 1 if x1 > x0 else x0, x1 + 1)
            band = (rows >= math.floor(y0) - 0.5) & (rows <= math.ceil(y1) + 0.5)
            img[:, cols][band[:, 0]] = colour

    def row_of(self, value: float) -> int:
        """The image row (0 = top) at which ``value`` (rad) was drawn by the last :meth:`image`."""
        lo, hi = self.y_range
        return int(round((self.height - 1) - (value - lo) / (hi - lo) * (self.height - 1)))

    def image(self) -> np.ndarray:
        """The chart as RGB uint8 (height, width, 3)."""
        h, w = self.height, self.width
        img = np.full((h, w, 3), 255, np.uint8)
        g, a, o = (np.asarray(d, dtype=np.float64) for d in (self.goal, self.angle, self.operator))
        both = np.concatenate([g, a, o])
        both = both[np.isfinite(both)]
        if both.size:
            lo, hi = float(both.min()), float(both.max())
            mid, span = 0.5 * (lo + hi), max(1.0, (hi - lo) * 1.15)
            lo, hi = mid - span / 2, mid + span / 2
        else:
            lo, hi = -1.0, 1.0
        self.y_range = (lo, hi)
        m = g.size
        if m:
            x = np.linspace(0, w - 1, self.n)[-m:].round().astype(int)
            hold = np.asarray(self.hold, dtype=bool)
            for j in np.flatnonzero(hold):
                img[:, x[j] : x[j] + max(1, w // self.n + 1)] = rgb("hold")
        for level in np.arange(math.ceil(lo / (math.pi / 2)), math.floor(hi / (math.pi / 2)) + 1) * (math.pi / 2):
            r = int(round((h - 1) - (level - lo) / (hi - lo) * (h - 1)))
            if 0 <= r < h:
                img[r, ::4] = (190, 190, 190) if level else (120, 120, 120)
        self._trace(img, o, lo, hi, rgb("operator"))
        self._trace(img, g, lo, hi, rgb("goal"))
        self._trace(img, a, lo, hi, rgb("block"))
        return img
