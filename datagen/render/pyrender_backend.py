"""Fast silhouette backend: pyrender on OSMesa (CPU), depth-only pass, mask = depth > 0.

pyrender's ``IntrinsicsCamera`` is half a pixel off OpenCV's pixel-centre convention, so it
gets ``cx + 0.5, cy + 0.5``; OSMesa has no MSAA (EGL forces 4x MSAA, which moves mask edges), so the mask
is the pixel-centre coverage like Blender's. One ``OffscreenRenderer`` per image size and process is
kept and shared by every ``PyrenderRenderer`` (a dataset worker makes one per subject): creating a
context is slow (0.1-0.3 s) and leaks under OSMesa. ``PYOPENGL_PLATFORM`` must be "osmesa" before
PyOpenGL is first imported; this module sets it if unset and refuses a conflicting value.

Leak fix: under PyOpenGL 3.1.10 + OSMesa the current-context handle is a fresh ctypes pointer object on
every call, and those compare by identity, so pyrender's shader cache (keyed by that handle) missed on
every render: it recompiled the shaders each time and never freed them (~0.4 MB per view). Each of our
``OffscreenRenderer`` objects gets a cache keyed by the context's address instead (:func:`_fix_cache`).

Between frames only the vertex positions change, so each image size keeps one scene: its mesh's vertex
buffer is rewritten in place (the faces are uploaded once per subject) and one camera node is set to each
view in turn through the setters a new node goes through, so every matrix, and so every mask, is that
of a scene built afresh.
"""

from __future__ import annotations

import atexit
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


#: (width, height) -> the process's ``OffscreenRenderer`` of that size (see module docstring)
_OFFSCREEN: dict[tuple[int, int], object] = {}


def _release_contexts() -> None:
    """Delete the shared contexts while the interpreter is whole (registered with ``atexit``): left to
    garbage collection at shutdown, OSMesa's context and pyrender's GL objects are torn down in arbitrary
    order, and glibc aborts the process on the heap corruption ("corrupted double-linked list")."""
    while _OFFSCREEN:
        _, r = _OFFSCREEN.popitem()
        try:
            r.delete()
        except Exception:  # noqa: BLE001 -- exiting: a context that cannot be deleted is dropped
            pass


atexit.register(_release_contexts)


class _Stage:
    """One image size's scene: the body mesh (its vertex buffer rewritten per frame) and a camera node."""

    def __init__(self, pr, faces: np.ndarray, positions: np.ndarray):
        self.faces = faces
        self.primitive = pr.Primitive(positions=positions, indices=faces.astype(np.uint32))
        self.scene = pr.Scene(bg_color=np.zeros(4), ambient_light=np.full(3, 0.25))
        self.scene.add(pr.Mesh([self.primitive]))
        self.camera = pr.IntrinsicsCamera(fx=1.0, fy=1.0, cx=0.0, cy=0.0)
        self.camera_node = self.scene.add(self.camera)

    def set_positions(self, offscreen, positions: np.ndarray) -> None:
        """New vertex positions: into the bound vertex buffer (positions are its only attribute), or,
        when the mesh is not bound to this context (first frame, or after another scene was drawn in it),
        left for pyrender to upload from ``primitive.positions``."""
        self.primitive.positions = positions
        if self.primitive._vaid is None:
            return
        from OpenGL.GL import GL_ARRAY_BUFFER, glBindBuffer, glBufferSubData

        data = self.primitive.positions
        offscreen._platform.make_current()
        glBindBuffer(GL_ARRAY_BUFFER, self.primitive._buffers[0])
        glBufferSubData(GL_ARRAY_BUFFER, 0, data.nbytes, data)
        glBindBuffer(GL_ARRAY_BUFFER, 0)


class PyrenderRenderer:
    """``Renderer`` backed by pyrender/OSMesa. ``znear``/``zfar`` in metres."""

    def __init__(self, znear: float = 0.01, zfar: float = 100.0):
        self.znear, self.zfar = znear, zfar
        self._stages: dict[tuple[int, int], _Stage] = {}

    def _renderer(self, w: int, h: int):
        pr = _pyrender()
        key = (w, h)
        if key not in _OFFSCREEN:
            r = pr.OffscreenRenderer(w, h)
            _fix_cache(r)
            _OFFSCREEN[key] = r
        return _OFFSCREEN[key]

    def _camera(self, cam):
        pr = _pyrender()
        K = cam.K
        return pr.IntrinsicsCamera(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2] + 0.5, cy=K[1, 2] + 0.5,
                                   znear=self.znear, zfar=self.zfar)

    def _aim(self, stage: _Stage, cam) -> None:
        """Point the stage's camera node at ``cam``: the values and setters ``_camera`` and a new node use."""
        K = cam.K
        c = stage.camera
        c.fx, c.fy, c.cx, c.cy = K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5
        c.znear, c.zfar = self.znear, self.zfar
        stage.camera_node.matrix = gl_camera_pose(cam)

    def _stage(self, size, v32: np.ndarray, f: np.ndarray) -> _Stage:
        """The scene of one image size holding this mesh: the faces re-uploaded only when they change."""
        st = self._stages.get(size)
        if st is not None and len(st.primitive.positions) == len(v32) and np.array_equal(st.faces, f):
            st.set_positions(self._renderer(*size), v32)
            return st
        if st is not None:
            st.scene.remove_node(next(iter(st.scene.mesh_nodes)))  # pyrender frees its buffers at next render
        st = self._stages[size] = _Stage(_pyrender(), f, v32)
        return st

    def render(self, vertices, faces, cameras) -> list[np.ndarray]:
        """See ``Renderer.render``: (H, W) bool masks, one per camera."""
        pr = _pyrender()
        v, f = check_mesh(vertices, faces)
        v32 = v.astype(np.float32)
        stages: dict = {}  # one scene per image size: a mesh binds to the one GL context it is drawn in
        out = []
        for cam in cameras:
            st = stages.get(cam.size) or stages.setdefault(cam.size, self._stage(cam.size, v32, f))
            self._aim(st, cam)
            st.scene.main_camera_node = st.camera_node
            depth = self._renderer(cam.width, cam.height).render(st.scene, flags=pr.RenderFlags.DEPTH_ONLY)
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
        """Drop this renderer's scenes; the next scene drawn in a shared context frees their buffers."""
        self._stages.clear()
