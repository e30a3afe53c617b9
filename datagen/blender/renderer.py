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


def body_border(vertices: np.ndarray, cam, margin_px: int = 2):
    """(x0, x1, y0, y1) render border (fractions, y from the bottom) holding the projection of every
    vertex, or None for the whole image (a vertex at or behind the camera plane, or a box covering most
    of the image).

    Why it is exact: a triangle in front of the camera projects inside the convex hull of its vertices'
    projections, so no pixel centre outside their bounding box sees the body; the margin covers Blender's
    rounding of the border to whole pixels. Missed pixels cost Cycles as much as hits, so the mask of a
    ~100 px person in a 320 x 240 view costs a fraction of the full render.
    """
    pc = vertices @ cam.R.T + cam.t
    z = pc[:, 2]
    if len(z) == 0 or z.min() <= 1e-6:
        return None
    K = cam.K
    u = K[0, 0] * pc[:, 0] / z + K[0, 1] * pc[:, 1] / z + K[0, 2]
    v = K[1, 1] * pc[:, 1] / z + K[1, 2]
    W, H = cam.width, cam.height
    c0, c1 = max(np.floor(u.min()) - margin_px, 0), min(np.ceil(u.max()) + margin_px + 1, W)
    r0, r1 = max(np.floor(v.min()) - margin_px, 0), min(np.ceil(v.max()) + margin_px + 1, H)
    if c0 >= c1 or r0 >= r1:  # nothing in view: a one-pixel corner region renders an empty mask
        c0, c1, r0, r1 = 0, 1, 0, 1
    if (c1 - c0) * (r1 - r0) > 0.8 * W * H:
        return None
    return c0 / W, c1 / W, (H - r1) / H, (H - r0) / H


class BlenderRenderer:
    """``Renderer`` backed by Blender. ``threads``: 0 = all cores; ``quiet`` hides the progress lines.

    ``engine``: "CYCLES" (the reference) or "BLENDER_WORKBENCH" (rasterised, anti-aliasing off; faster
    on a loaded machine, held to the same projection test).
    ``crop``: trace only the pixels of the mesh's projected bounding box (:func:`body_border`); False
    renders every pixel (the reference, same masks).
    """

    def __init__(self, threads: int = 0, quiet: bool = True, engine: str = "CYCLES", crop: bool = True):
        if engine not in ("CYCLES", "BLENDER_WORKBENCH"):
            raise ValueError(f"BlenderRenderer: engine must be CYCLES or BLENDER_WORKBENCH, got {engine!r}")
        self.engine = engine
        self.crop = crop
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
            self._set_border(body_border(v, cam) if self.crop else None)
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

    def _set_border(self, box) -> None:
        """Render region (Blender's border, y up, fractions of the image) or the whole image (None)."""
        r = self._scene.render
        if box is None:
            r.use_border = False
            return
        x0, x1, y0, y1 = box
        r.use_border, r.use_crop_to_border = True, False  # full-size image, transparent outside
        r.border_min_x, r.border_max_x, r.border_min_y, r.border_max_y = x0, x1, y0, y1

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
