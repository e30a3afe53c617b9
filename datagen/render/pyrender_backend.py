"""Fast silhouette backend: pyrender on OSMesa (CPU), depth-only pass, mask = depth > 0.

pyrender's ``IntrinsicsCamera`` is half a pixel off OpenCV's pixel-centre convention, so it
gets ``cx + 0.5, cy + 0.5``; OSMesa has no MSAA (EGL forces 4x MSAA, which moves mask edges), so the mask
is the pixel-centre coverage like Blender's. One ``OffscreenRenderer`` per image size is kept and reused:
creating contexts is slow and leaks under OSMesa. ``PYOPENGL_PLATFORM`` must be "osmesa" before
PyOpenGL is first imported; this module sets it if unset and refuses a conflicting value.

Leak fix: under PyOpenGL 3.1.10 + OSMesa the current-context handle is a fresh ctypes pointer object on
every call, and those compare by identity, so pyrender's shader cache (keyed by that handle) missed on
every render: it recompiled the shaders each time and never freed them (~0.4 MB per view). Each of our
``OffscreenRenderer`` objects gets a cache keyed by the context's address instead (:func:`_fix_cache`).
"""

from __future__ import annotations

import os

import numpy as np

from datagen.render.base import check_mesh, gl_camera_pose


def _pyrender():
    plat = os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    if plat != "osmesa":
        raise RuntimeError(f"pyrender backend needs PYOPENGL_PLATFORM=osmesa, environment has {plat!r}")
    import pyrender

    return pyrender


def _fix_cache(offscreen) -> None:
    """Give ``offscreen``'s renderer a shader cache keyed by the context address (see module docstring)."""
    import ctypes

    import OpenGL.contextdata
    from pyrender.shader_program import ShaderProgramCache

    class _AddressKeyedCache(ShaderProgramCache):
        def __init__(self, shader_dir=None):
            super().__init__(shader_dir=shader_dir)
            self._by_address = {}

        def get_program(self, vertex_shader, fragment_shader, geometry_shader=None, defines=None):
            ctx = ctypes.cast(OpenGL.contextdata.getContext(), ctypes.c_void_p).value
            key = (ctx, vertex_shader, fragment_shader, geometry_shader, tuple(sorted((defines or {}).items())))
            prog = self._by_address.get(key)
            if prog is None:
                prog = super().get_program(vertex_shader, fragment_shader, geometry_shader, defines)
                self._by_address[key] = prog
            return prog

        def clear(self):
            super().clear()
            self._by_address = {}

    old = offscreen._renderer._program_cache
    offscreen._renderer._program_cache = _AddressKeyedCache(shader_dir=old.shader_dir)
    old.clear()


class PyrenderRenderer:
    """``Renderer`` backed by pyrender/OSMesa. ``znear``/``zfar`` in metres."""

    def __init__(self, znear: float = 0.01, zfar: float = 100.0):
        self.znear, self.zfar = znear, zfar
        self._renderers: dict[tuple[int, int], object] = {}

    def _renderer(self, w: int, h: int):
        pr = _pyrender()
        key = (w, h)
        if key not in self._renderers:
            r = pr.OffscreenRenderer(w, h)
            _fix_cache(r)
            self._renderers[key] = r
        return self._renderers[key]

    def _camera(self, cam):
        pr = _pyrender()
        K = cam.K
        return pr.IntrinsicsCamera(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2] + 0.5, cy=K[1, 2] + 0.5,
                                   znear=self.znear, zfar=self.zfar)

    def _scene(self, v, f, material=None):
        pr = _pyrender()
        prim = pr.Primitive(positions=v.astype(np.float32), indices=f.astype(np.uint32), material=material)
        scene = pr.Scene(bg_color=np.zeros(4), ambient_light=np.full(3, 0.25))
        scene.add(pr.Mesh([prim]))
        return scene

    def render(self, vertices, faces, cameras) -> list[np.ndarray]:
        """See ``Renderer.render``: (H, W) bool masks, one per camera."""
        pr = _pyrender()
        v, f = check_mesh(vertices, faces)
        scenes: dict = {}  # one scene per image size: a mesh binds to the one GL context it is drawn in
        out = []
        for cam in cameras:
            scene = scenes.get(cam.size) or scenes.setdefault(cam.size, self._scene(v, f))
            node = scene.add(self._camera(cam), pose=gl_camera_pose(cam))
            depth = self._renderer(cam.width, cam.height).render(scene, flags=pr.RenderFlags.DEPTH_ONLY)
            scene.remove_node(node)
            out.append(np.asarray(depth) > 0)
        return out

    def render_shaded(self, vertices, faces, camera) -> np.ndarray:
        """(H, W, 3) uint8 grey-shaded image of the mesh (a headlight at the camera), for previews."""
        pr = _pyrender()
        v, f = check_mesh(vertices, faces)
        import trimesh

        mat = pr.MetallicRoughnessMaterial(baseColorFactor=(0.75, 0.72, 0.68, 1.0), metallicFactor=0.0,
                                           roughnessFactor=0.8)
        scene = pr.Scene(bg_color=np.ones(4), ambient_light=np.full(3, 0.25))
        tm = trimesh.Trimesh(v, f, process=False)
        scene.add(pr.Mesh.from_trimesh(tm, material=mat, smooth=True))
        pose = gl_camera_pose(camera)
        scene.add(self._camera(camera), pose=pose)
        scene.add(pr.DirectionalLight(color=np.ones(3), intensity=3.0), pose=pose)
        color, _ = self._renderer(camera.width, camera.height).render(scene)
        return np.asarray(color)[..., :3].copy()

    def close(self) -> None:
        for r in self._renderers.values():
            r.delete()
        self._renderers.clear()
