"""Off-screen frames of the hand: the two cameras and one MuJoCo renderer per frame size.

:meth:`efold_lib.env.EfoldBlockEnv.render` uses these. ``"side"`` is upstream's view, with the goal shown as a
ghost block beside the hand; ``"top"`` looks straight down at the block (the view a camera above the palm would
have). Rendering needs an OpenGL context: ``MUJOCO_GL=egl`` (or ``osmesa``) on a machine without a screen.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import mujoco

TOP_CAMERA = {"distance": 0.32, "azimuth": 90.0, "elevation": -90.0}
"""The top view: straight down, centred on the block (distance in m, angles in degrees)."""
SIDE_CAMERA = {"distance": 0.5, "azimuth": 55.0, "elevation": -25.0, "lookat": (1.0, 0.96, 0.14)}
"""Upstream's side view of the hand and the ghost goal block (m, degrees, world point looked at)."""
CAMERAS = ("side", "top")


def camera_view(camera: str, block_position: Sequence[float]) -> mujoco.MjvCamera:
    """The free camera of view ``camera`` (``"side"`` or ``"top"``, which centres on ``block_position``)."""
    cam = mujoco.MjvCamera()
    if camera == "top":
        cam.lookat[:] = block_position
        view = TOP_CAMERA
    elif camera == "side":
        cam.lookat[:] = SIDE_CAMERA["lookat"]
        view = SIDE_CAMERA
    else:
        raise ValueError(f"camera must be 'side' or 'top', got {camera!r}")
    cam.distance, cam.azimuth, cam.elevation = view["distance"], view["azimuth"], view["elevation"]
    return cam


def cached_renderer(
    cache: dict[tuple[int, int, bool], Any], model: Any, width: int, height: int, antialias: bool = True
) -> mujoco.Renderer:
    """The renderer of this frame size from ``cache``, made (and kept there) on first use. ``antialias=False``
    renders without multisampling, about 3x faster with a software OpenGL (the live view)."""
    key = (width, height, bool(antialias))
    renderer = cache.get(key)
    if renderer is None:
        vis = model.vis.global_
        vis.offwidth = max(vis.offwidth, width)
        vis.offheight = max(vis.offheight, height)
        quality = model.vis.quality
        samples = quality.offsamples
        if not antialias:  # the renderer reads offsamples once, when it is created
            quality.offsamples = 0
        try:
            renderer = cache[key] = mujoco.Renderer(model, height=height, width=width)
        finally:
            quality.offsamples = samples
    return renderer
