"""Printable ArUco markers for the operator's block, and the markers found in a photo.

* :func:`write_marker` -- a marker as a PNG at a given DPI or a true-size PDF with a scale bar;
* :func:`photo_markers` -- the markers of a dictionary in an image file, with their in-plane angles;
* :data:`SHARED_PHOTOS_DIR` -- real photos of ArUco boards to try them on (absent in a clean clone).

Raises ``ValueError`` on bad arguments (``python -m efold_lib marker`` / ``aruco-angle`` turn it into one line).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from efold_lib.paths import SHARED_DIR

__all__ = ["MM_PER_INCH", "SHARED_PHOTOS_DIR", "photo_markers", "write_marker"]

SHARED_PHOTOS_DIR = SHARED_DIR / "data" / "aruco-photos"
"""Real photos of ArUco boards (OpenCV tutorial material, Apache-2.0; see the NOTICE.md there)."""

MM_PER_INCH = 25.4


def write_marker(
    path: str | Path,
    marker_id: int = 0,
    size_mm: float = 40.0,
    dictionary: str = "DICT_4X4_50",
    dpi: float = 300.0,
    margin_mm: float | None = None,
) -> dict[str, Any]:
    """Write a printable marker: ``.png`` (pixels at ``dpi``, the DPI stored in the file) or ``.pdf`` (vector,
    true physical size on an A4 page, with a scale bar to check the print).

    ``size_mm`` is the side of the black square (what :class:`ArucoExtractor` calls the marker length);
    ``margin_mm`` the white quiet zone around it (default ``size_mm / 8``, at least 3 mm). Returns a dict
    describing what was written. Raises ``ValueError`` on bad arguments, ``OSError`` if it cannot write.
    """
    import cv2
    import numpy as np

    from efold_lib.sensors.aruco import get_dictionary

    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in (".png", ".pdf"):
        raise ValueError(f"marker output must end in .png or .pdf, got {str(p)!r}")
    if not (math.isfinite(size_mm) and 1.0 <= size_mm <= 1000.0):
        raise ValueError(f"--size-mm must be between 1 and 1000 mm, got {size_mm!r}")
    margin = max(3.0, size_mm / 8.0) if margin_mm is None else float(margin_mm)
    if not (math.isfinite(margin) and 0 <= margin <= 500):
        raise ValueError(f"margin must be between 0 and 500 mm, got {margin_mm!r}")
    d = get_dictionary(dictionary)
    n_ids = int(d.bytesList.shape[0])
    if not (0 <= int(marker_id) < n_ids):
        raise ValueError(f"marker id {marker_id} is outside 0..{n_ids - 1} of {dictionary}")
    n = int(d.markerSize) + 2  # cells per side incl. the black border
    cells = cv2.aruco.generateImageMarker(d, int(marker_id), n, borderBits=1)  # one pixel per cell
    info: dict[str, Any] = {
        "path": str(p),
        "id": int(marker_id),
        "dictionary": dictionary,
        "size_mm": float(size_mm),
        "margin_mm": margin,
        "cells": n,
    }
    p.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".png":
        from PIL import Image

        if not (math.isfinite(dpi) and 50 <= dpi <= 2400):
            raise ValueError(f"--dpi must be between 50 and 2400, got {dpi!r}")
        cell_px = max(1, round(size_mm / MM_PER_INCH * dpi / n))
        side = cell_px * n
        true_dpi = side / (size_mm / MM_PER_INCH)  # exact for the rounded cell size
        pad = round(margin / MM_PER_INCH * true_dpi)
        img = np.full((side + 2 * pad, side + 2 * pad), 255, np.uint8)
        img[pad : pad + side, pad : pad + side] = np.kron(cells, np.ones((cell_px, cell_px), np.uint8))
        Image.fromarray(img).save(p, dpi=(true_dpi, true_dpi))
        info.update(pixels=int(img.shape[0]), marker_px=side, dpi=round(true_dpi, 3))
        return info
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    block = size_mm + 2 * margin
    page_w, page_h = (210.0, 297.0) if block <= 180 else (block + 30.0, block + 60.0)
    fig = Figure(figsize=(page_w / MM_PER_INCH, page_h / MM_PER_INCH))
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(0, page_w)
    ax.set_ylim(page_h, 0)
    ax.set_axis_off()
    x0, y0 = (page_w - size_mm) / 2, 30.0 + margin
    cell = size_mm / n
    for r in range(n):
        for c in range(n):
            if cells[r, c] < 128:
                ax.add_patch(
                    Rectangle(
                        (x0 + c * cell, y0 + r * cell), cell, cell, facecolor="black", edgecolor="black", linewidth=0.1
                    )
                )
    ax.add_patch(
        Rectangle(
            (x0 - margin, y0 - margin), block, block, fill=False, edgecolor="0.6", linewidth=0.4, linestyle=(0, (4, 4))
        )
    )
    ty = y0 + size_mm + margin + 10
    bar = 50.0 if page_w >= 80 else 20.0
    ax.add_patch(Rectangle(((page_w - bar) / 2, ty), bar, 2.0, facecolor="black"))
    ax.text(page_w / 2, ty + 7, f"this bar is {bar:g} mm long", ha="center", va="top", fontsize=8)
    ax.text(
        page_w / 2,
        ty + 14,
        f"ArUco {dictionary}, id {int(marker_id)}: black square {size_mm:g} mm, "
        f"white margin {margin:g} mm (cut on the dashed line)",
        ha="center",
        va="top",
        fontsize=8,
    )
    ax.text(
        page_w / 2,
        ty + 20,
        'Print at 100 % scale ("actual size", not "fit to page"), then measure the bar.',
        ha="center",
        va="top",
        fontsize=8,
    )
    fig.savefig(p, format="pdf")
    info.update(page_mm=[page_w, page_h])
    return info


def photo_markers(path: str | Path, dictionary: str = "DICT_4X4_50") -> dict[str, Any]:
    """Detect the markers of ``dictionary`` in an image file: ``{"image", "dictionary", "width", "height",
    "markers": [{"id", "angle_deg", "corners"}]}`` sorted by id. ``ValueError`` if the file cannot be read."""
    import cv2

    from efold_lib.sensors.aruco import detect_markers, get_dictionary

    p = Path(path)
    get_dictionary(dictionary)
    if not p.is_file():
        raise ValueError(f"cannot read image {str(p)!r}: no such file")
    img = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"cannot read image {str(p)!r}: not an image OpenCV can decode")
    dets = sorted(detect_markers(img, dictionary), key=lambda d: d.id)
    return {
        "image": str(p),
        "dictionary": dictionary,
        "width": int(img.shape[1]),
        "height": int(img.shape[0]),
        "markers": [d.to_dict() for d in dets],
    }
