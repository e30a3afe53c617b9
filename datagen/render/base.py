"""The renderer interface and the camera-pose conversion shared by the OpenGL-convention backends.

Kubric-style: cameras and meshes are plain numpy (``models.hull.camera.Camera``); each backend translates
them. Masks follow the camera's pixel convention: (height, width) bool, row v, column u, pixel centres at
integer coordinates, so a world point projecting to (u, v) lights pixel (round(v), round(u)).
Backends render the undistorted pinhole image (``Camera.dist`` is not applied).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

#: OpenCV camera axes (x right, y down, z forward) -> OpenGL/Blender camera axes (x right, y up, -z forward).
CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


@runtime_checkable
class Renderer(Protocol):
    """Anything that turns a triangle mesh and cameras into silhouettes."""

    def render(self, vertices: np.ndarray, faces: np.ndarray, cameras) -> list[np.ndarray]:
        """vertices (V, 3) metres, world frame; faces (F, 3) int; cameras: sequence of ``Camera``.

        Returns one (camera.height, camera.width) bool mask per camera, True where the body is.
        """
        ...


def gl_camera_pose(camera) -> np.ndarray:
    """(4, 4) camera-to-world matrix in the OpenGL/Blender camera convention: inv([R|t]) @ diag(1,-1,-1,1)."""
    M = np.eye(4)
    M[:3, :3] = camera.R.T
    M[:3, 3] = -camera.R.T @ camera.t
    return M @ CV_TO_GL


def check_mesh(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """Validate once at the boundary: (V, 3) float vertices and (F, 3) int faces indexing them."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"render: vertices must be (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"render: faces must be (F, 3) integers, got {f.shape} {f.dtype}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"render: faces index vertices outside [0, {len(v)})")
    return v, f.astype(np.int64)
