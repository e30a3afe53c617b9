"""Silhouette rendering backends behind one interface (mesh + cameras -> boolean masks).

``make_renderer("blender")`` is the reference (Cycles, CPU; in ``datagen.blender``);
``make_renderer("pyrender")`` the fast one (OSMesa). Both render undistorted pinhole images: a camera's
``dist`` is ignored here, and any silhouette noise is applied to the masks afterwards (``datagen.frame.noise``).
"""

from datagen.render.base import Renderer, gl_camera_pose
from datagen.render.registry import BACKENDS, make_renderer

__all__ = ["BACKENDS", "Renderer", "gl_camera_pose", "make_renderer"]
