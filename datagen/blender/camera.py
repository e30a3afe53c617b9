"""The one place that turns a ``models.hull.camera.Camera`` into a Blender camera.

Blender cameras look down -Z with +Y up and describe intrinsics as lens / sensor / shift, so:
``sensor_fit='HORIZONTAL'``, ``lens = fx * sensor_width / W``; the principal point becomes a shift in
units of the image width, ``shift_x = (W/2 - (cx + 0.5)) / W``, ``shift_y = ((cy + 0.5) - H/2) / W``
(the 0.5: our pixel centres are integers, Blender's image plane starts at the pixel's corner).
fx != fy is expressed through the render pixel aspect. The object pose is
``inv([R|t]) @ diag(1, -1, -1, 1)``. Distortion is not representable and is ignored (see
``datagen.render``). Tested against ``Camera.project`` on known points in ``tests/datagen/render/test_render.py``.
"""

from __future__ import annotations

import numpy as np

from datagen.render.base import gl_camera_pose

SENSOR_WIDTH_MM = 36.0


def apply_camera(camera, cam_object, scene, clip=(0.01, 100.0)) -> None:
    """Set ``cam_object`` (a Blender camera object) and ``scene``'s resolution to match ``camera``."""
    from mathutils import Matrix

    K = camera.K
    if abs(K[0, 1]) > 1e-9 * K[0, 0]:
        raise ValueError(f"camera {camera.name!r}: skew K[0,1]={K[0, 1]} cannot be rendered by Blender")
    W, H = camera.width, camera.height
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = W, H, 100
    # Non-square pixels: Blender scales the pixel height by aspect_y / aspect_x.
    if fx >= fy:
        r.pixel_aspect_x, r.pixel_aspect_y = 1.0, fx / fy
    else:
        r.pixel_aspect_x, r.pixel_aspect_y = fy / fx, 1.0
    cd = cam_object.data
    cd.type = "PERSP"
    cd.sensor_fit = "HORIZONTAL"
    cd.sensor_width = SENSOR_WIDTH_MM
    cd.lens = fx * SENSOR_WIDTH_MM / W
    cd.shift_x = (W / 2.0 - (cx + 0.5)) / W
    cd.shift_y = ((cy + 0.5) - H / 2.0) / W * (fx / fy)
    cd.clip_start, cd.clip_end = clip
    cam_object.matrix_world = Matrix(np.asarray(gl_camera_pose(camera)).tolist())
