"""Reference silhouette backend: Blender Cycles on the CPU, one sample, alpha > 0.5 as the mask.

Settings: samples 1, max_bounces 0, no denoising, film_transparent, persistent data (a silhouette needs
only primary-ray coverage; every other setting costs time and changes nothing in the mask). The
pixel filter is shrunk to its minimum width so the single sample sits at the pixel centre, which makes the
mask the exact "does the ray through the pixel centre hit the body" test that the carving assumes.
Each renderer owns a private scene (``hf_render_<n>``) holding one mesh and one camera, so the skinned
subject in the main scene (``datagen.blender.scene``) is never rendered twice. In background mode the
Render Result holds no pixels, so each view is written as an uncompressed PNG in a temp dir and read back
with PIL (top row first; no Blender image data block is created, so nothing accumulates).
"""

from __future__ import annotations

import contextlib
import itertools
import os
import sys
import tempfile

import numpy as np
from PIL import Image

from datagen.blender import camera as blender_cam
from datagen.render.base import check_mesh

SCENE_NAME = "hf_render"
_IDS = itertools.count()


@contextlib.contextmanager
def _quiet_stdout():
    """Silence Cycles' per-render progress lines (written by C code straight to fd 1)."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _valid(idblock) -> bool:
    try:
        return idblock is not None and idblock.name is not None
    except ReferenceError:
        return False


class BlenderRenderer:
    """``Renderer`` backed by Blender. ``threads``: 0 = all cores; ``quiet`` hides the progress lines.

    ``engine``: "CYCLES" (the reference) or "BLENDER_WORKBENCH" (rasterised, anti-aliasing off; faster
    on a loaded machine, held to the same projection test).
    """

    def __init__(self, threads: int = 0, quiet: bool = True, engine: str = "CYCLES"):
        if engine not in ("CYCLES", "BLENDER_WORKBENCH"):
            raise ValueError(f"BlenderRenderer: engine must be CYCLES or BLENDER_WORKBENCH, got {engine!r}")
        self.engine = engine
        self.threads = threads
        self.quiet = quiet
        self._tmp = tempfile.TemporaryDirectory(prefix="hf_blender_")
        self._scene = self._mesh_obj = self._cam_obj = None
        self._faces = None
        self._scene_name = f"{SCENE_NAME}_{next(_IDS)}"  # one private scene per renderer instance

    def _ensure_scene(self):
        import bpy

        if _valid(self._scene) and _valid(self._mesh_obj) and _valid(self._cam_obj):
            return
        # Someone (``blender_scene.reset``) removed our data: rebuild from scratch.
        old = bpy.data.scenes.get(self._scene_name)
        if old is not None:
            bpy.data.scenes.remove(old)
        sc = bpy.data.scenes.new(self._scene_name)
        sc.render.engine = self.engine
        sc.display.render_aa = "OFF"  # Workbench: binary alpha
        cy = sc.cycles
        cy.device = "CPU"
        cy.samples = 1
        cy.preview_samples = 1
        cy.use_adaptive_sampling = False
        cy.max_bounces = 0
        cy.diffuse_bounces = cy.glossy_bounces = cy.transmission_bounces = 0
        cy.transparent_max_bounces = 0
        cy.use_denoising = False
        cy.filter_width = 0.01
        cy.seed = 0
        r = sc.render
        r.film_transparent = True
        r.use_compositing = r.use_sequencer = False  # nothing to post-process in a mask
        r.dither_intensity = 0.0
        sc.view_settings.view_transform = "Standard"
        r.use_persistent_data = True
        r.threads_mode = "FIXED" if self.threads else "AUTO"
        if self.threads:
            r.threads = self.threads
        im = r.image_settings
        im.file_format = "PNG"
        im.color_mode = "RGBA"
        im.color_depth = "8"
        im.compression = 0
        r.use_file_extension = True
        me = bpy.data.meshes.new("hf_render_mesh")
        self._mesh_obj = bpy.data.objects.new("hf_render_mesh", me)
        sc.collection.objects.link(self._mesh_obj)
        cam = bpy.data.cameras.new("hf_render_cam")
        self._cam_obj = bpy.data.objects.new("hf_render_cam", cam)
        sc.collection.objects.link(self._cam_obj)
        sc.camera = self._cam_obj
        self._scene, self._faces = sc, None

    def _set_mesh(self, v: np.ndarray, f: np.ndarray) -> None:
        me = self._mesh_obj.data
        if self._faces is None or self._faces.shape != f.shape or not np.array_equal(self._faces, f):
            me.clear_geometry()
            me.vertices.add(len(v))
            me.loops.add(3 * len(f))
            me.loops.foreach_set("vertex_index", f.astype(np.int32).ravel())
            me.polygons.add(len(f))
            me.polygons.foreach_set("loop_start", np.arange(0, 3 * len(f), 3, dtype=np.int32))
            self._faces = f.copy()
        me.vertices.foreach_set("co", v.astype(np.float32).ravel())
        me.update()

    def render(self, vertices, faces, cameras) -> list[np.ndarray]:
        """See ``Renderer.render``: (H, W) bool masks, one per camera."""
        import bpy

        v, f = check_mesh(vertices, faces)
        self._ensure_scene()
        self._set_mesh(v, f)
        out = []
        path = os.path.join(self._tmp.name, "view.png")
        for cam in cameras:
            blender_cam.apply_camera(cam, self._cam_obj, self._scene)
            self._scene.render.filepath = path
            with _quiet_stdout() if self.quiet else contextlib.nullcontext():
                bpy.ops.render.render(write_still=True, scene=self._scene.name)
            with Image.open(path) as img:
                alpha = np.asarray(img.getchannel("A"))
            if alpha.shape != (cam.height, cam.width):
                raise RuntimeError(f"blender render of {cam.name!r}: got {alpha.shape}, "
                                   f"expected {(cam.height, cam.width)}")
            out.append(alpha > 127)
        return out

    def close(self) -> None:
        import bpy

        if _valid(self._scene):
            for obj in (self._mesh_obj, self._cam_obj):
                if _valid(obj):
                    data = obj.data
                    bpy.data.objects.remove(obj)
                    if isinstance(data, bpy.types.Mesh):
                        bpy.data.meshes.remove(data)
                    else:
                        bpy.data.cameras.remove(data)
            bpy.data.scenes.remove(self._scene)
        self._scene = self._mesh_obj = self._cam_obj = None
        self._tmp.cleanup()
