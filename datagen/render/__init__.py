"""Silhouette rendering backends behind one interface (mesh + cameras -> boolean masks).

``make_renderer("blender")`` is the reference (Cycles, CPU); ``make_renderer("pyrender")`` the fast one
(OSMesa). Both render undistorted pinhole images: a camera's ``dist`` is ignored here, and any lens
distortion or silhouette noise is applied to the masks afterwards (``datagen.silhouette_noise``).
"""

from datagen.render.base import Renderer, gl_camera_pose, make_renderer

__all__ = ["Renderer", "gl_camera_pose", "make_renderer"]
