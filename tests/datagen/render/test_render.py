"""Render backends: known points land where Camera.project says; Blender and pyrender agree; noise model."""

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from scipy import ndimage  # noqa: E402

from datagen.frame.noise import NoiseConfig, apply_noise  # noqa: E402
from models.hull.camera import Camera, look_at  # noqa: E402

W, H = 160, 120
POINTS = np.array([[0.0, 0.0, 1.0], [0.45, 0.1, 1.35], [-0.5, 0.2, 0.6], [0.3, -0.35, 0.45],
                   [-0.3, -0.2, 1.5]])


def _have(mod: str) -> bool:
    """Both renderers are part of `make setup`; CI sets HULLFORGE_STRICT=1 so a broken import fails loudly."""
    if os.environ.get("HULLFORGE_STRICT") == "1":
        __import__(mod)
        return True
    try:
        __import__(mod)
        return True
    except Exception:
        return False


_BL = [pytest.mark.blender, pytest.mark.skipif(not _have("bpy"), reason="no bpy")]
BACKENDS = [pytest.param("blender", marks=_BL), pytest.param("blender-workbench", marks=_BL),
            pytest.param("pyrender", marks=pytest.mark.skipif(not _have("pyrender"), reason="no pyrender"))]


@pytest.fixture(scope="module")
def renderers():
    from datagen.render import make_renderer

    made = {}

    def get(name):
        if name not in made:
            made[name] = (make_renderer("blender", engine="BLENDER_WORKBENCH") if name == "blender-workbench"
                          else make_renderer(name))
        return made[name]

    yield get
    for r in made.values():
        r.close()


def probe_cameras() -> list[Camera]:
    """Off-centre principal points and fx != fy, so shift and aspect conversions are exercised."""
    base = [look_at([2.0, -2.5, 2.0], [0, 0, 1], size=(W, H)),
            look_at([-2.8, 1.0, 0.5], [0, 0, 1], size=(W, H))]
    Ks = [np.array([[150.0, 0, 83.3], [0, 150.0, 55.7], [0, 0, 1]]),
          np.array([[140.0, 0, 71.8], [0, 158.0, 63.2], [0, 0, 1]])]
    pairs = enumerate(zip(base, Ks, strict=True))
    return [Camera(f"p{i}", K, c.R, c.t, width=W, height=H) for i, (c, K) in pairs]


def cubes(points, side=0.04):
    """Cubes of ``side`` metres centred at (N, 3) ``points``: (8N, 3) vertices, (12N, 3) faces."""
    import trimesh

    box = trimesh.creation.box(extents=(side,) * 3)
    V = np.concatenate([box.vertices + p for p in points])
    F = np.concatenate([box.faces + len(box.vertices) * i for i in range(len(points))])
    return V, F


@pytest.mark.parametrize("backend", BACKENDS)
def test_known_points_land_on_projected_pixels(renderers, backend):
    V, F = cubes(POINTS)
    cams = probe_cameras()
    masks = renderers(backend).render(V, F, cams)
    for cam, m in zip(cams, masks, strict=True):
        assert m.shape == (H, W) and m.dtype == bool
        lab, n = ndimage.label(m)
        assert n == len(POINTS), f"{backend} {cam.name}: {n} blobs, expected {len(POINTS)}"
        cen = np.array(ndimage.center_of_mass(m, lab, range(1, n + 1)))[:, ::-1]  # (u, v)
        uv = cam.project(POINTS)
        err = np.linalg.norm(uv[:, None] - cen[None], axis=2).min(axis=1)
        assert err.max() < 1.0, f"{backend} {cam.name}: pixel errors {err.round(2)}"
        # The projected centre pixel itself is covered.
        r, c = np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)
        assert m[r, c].all()


@pytest.fixture(scope="module")
def posed_body():
    from scipy.spatial.transform import Rotation

    from datagen.body import assets
    from datagen.body import makehuman as mh
    from models.body import skeleton as sk

    root = assets.mpfb2_dir()
    mesh = mh.load_base_mesh(root)
    heads, _ = mh.joints_from_vertices(mh.load_rig(root), mesh.vertices)
    wi, wv = mh.load_weights(root)
    rng = np.random.default_rng(3)
    R = Rotation.from_rotvec(rng.normal(size=(31, 3)) * 0.3).as_matrix()
    R[0] = np.eye(3)
    verts = sk.skin(mesh.vertices[: mh.N_BODY], heads, wi, wv, R, np.array([0.1, -0.2, 1.0]))
    return verts, mesh.faces


@pytest.mark.blender
@pytest.mark.skipif(not (_have("bpy") and _have("pyrender")), reason="needs bpy and pyrender")
def test_blender_and_pyrender_agree(renderers, posed_body):
    from models.offline.camera_rigs import default_rig

    verts, faces = posed_body
    cams = default_rig(W, H, f=200.0)
    a = renderers("blender").render(verts, faces, cams)
    b = renderers("pyrender").render(verts, faces, cams)
    for cam, ma, mb in zip(cams, a, b, strict=True):
        assert ma.sum() > 300, f"{cam.name}: body barely visible ({ma.sum()} px)"
        iou = (ma & mb).sum() / (ma | mb).sum()
        print(f"{cam.name}: IoU {iou:.4f}, {ma.sum()} px")
        assert iou >= 0.99, f"{cam.name}: IoU {iou:.4f}"


@pytest.mark.blender
@pytest.mark.skipif(not _have("bpy"), reason="no bpy")
def test_blender_cropped_render_equals_full_frame(renderers, posed_body):
    """Tracing only the body's projected box gives the full render's masks, pixel for pixel: probe
    cameras (off-centre principal points, fx != fy), a body cut by the image edge, and one out of view."""
    from datagen.blender.renderer import body_border
    from models.offline.camera_rigs import default_rig

    verts, faces = posed_body
    r = renderers("blender")
    cams = probe_cameras() + default_rig(W, H, f=200.0) + default_rig(W, H, f=600.0)[:2]
    away = look_at([0.0, 3.0, 1.0], [0.0, 9.0, 1.0], size=(W, H))  # looks away from the body
    cams.append(Camera("away", cams[0].K, away.R, away.t, width=W, height=H))
    assert sum(body_border(verts, c) is not None for c in cams) >= 6  # most views really are cropped
    r.crop = True
    a = r.render(verts, faces, cams)
    r.crop = False
    try:
        b = r.render(verts, faces, cams)
    finally:
        r.crop = True
    assert any(m[:, 0].any() or m[:, -1].any() or m[0].any() or m[-1].any() for m in b)  # an edge is cut
    assert a[-1].sum() == 0 and all(m.sum() > 50 for m in b[:-1])
    for cam, ma, mb in zip(cams, a, b, strict=True):
        assert np.array_equal(ma, mb), f"{cam.name}: {np.sum(ma != mb)} pixels differ"


def _fresh_scene_masks(verts, faces, cams):
    """pyrender's masks from a scene, mesh and camera node built anew for every view, in a context of
    its own: what the backend's kept scene (vertex buffer rewritten, camera node re-aimed) must equal."""
    import pyrender as pr

    from datagen.render.base import gl_camera_pose
    from datagen.render.pyrender_backend import _fix_cache

    off = pr.OffscreenRenderer(W, H)
    _fix_cache(off)
    out = []
    for cam in cams:
        scene = pr.Scene(bg_color=np.zeros(4), ambient_light=np.full(3, 0.25))
        scene.add(pr.Mesh([pr.Primitive(positions=verts.astype(np.float32), indices=faces.astype(np.uint32))]))
        K = cam.K
        scene.add(pr.IntrinsicsCamera(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2] + 0.5, cy=K[1, 2] + 0.5, znear=0.01,
                                      zfar=100.0), pose=gl_camera_pose(cam))
        out.append(off.render(scene, flags=pr.RenderFlags.DEPTH_ONLY) > 0)
    off.delete()
    return out


@pytest.mark.skipif(not _have("pyrender"), reason="no pyrender")
def test_pyrender_kept_scene_equals_fresh_scenes(posed_body):
    """Frames through one kept scene (new positions, new faces for a new subject, another renderer and a
    shaded preview drawn in the shared context in between) give the masks of scenes built afresh, and
    two renderers of one image size share one GL context."""
    from datagen.render.pyrender_backend import PyrenderRenderer
    from models.offline.camera_rigs import default_rig

    verts, faces = posed_body
    cams = default_rig(W, H, f=200.0) + probe_cameras()
    a, b = PyrenderRenderer(), PyrenderRenderer()
    cube_v, cube_f = cubes(POINTS, side=0.3)
    frames = [(verts, faces, a), (verts + [0.05, -0.03, 0.02], faces, a), (cube_v, cube_f, b),
              (verts[:, [1, 0, 2]], faces, a), ("shaded", None, a), (cube_v + 0.05, cube_f, a),
              (verts - [0.1, 0.0, 0.0], faces, a)]
    for v, f, r in frames:
        if isinstance(v, str):
            assert r.render_shaded(verts, faces, cams[0]).std() > 0
            continue
        got = r.render(v, f, cams)
        want = _fresh_scene_masks(v, f, cams)
        assert sum(m.sum() for m in got) > 1000
        for cam, mg, mw in zip(cams, got, want, strict=True):
            assert np.array_equal(mg, mw), f"{cam.name}: {np.sum(mg != mw)} pixels differ"
    assert a._renderer(W, H) is b._renderer(W, H)
    a.close()
    b.close()


def _square():
    m = np.zeros((H, W), dtype=bool)
    m[30:90, 50:110] = True
    return m


def test_noise_off_by_default_is_identity():
    m = _square()
    out = apply_noise(m, NoiseConfig(), np.random.default_rng(0))
    assert np.array_equal(out, m) and out is not m


@pytest.mark.parametrize("cfg", [NoiseConfig(jitter_px=1.5), NoiseConfig(dilation_radius=2),
                                 NoiseConfig(erosion_radius=2), NoiseConfig(holes=6), NoiseConfig(blobs=6),
                                 NoiseConfig(jitter_px=1.0, erosion_radius=1, holes=3, blobs=3)])
def test_noise_is_seeded_and_measurable(cfg):
    m = _square()
    keep = m.copy()
    a = apply_noise(m, cfg, np.random.default_rng(11))
    b = apply_noise(m, cfg, np.random.default_rng(11))
    assert np.array_equal(m, keep), "input mask was modified"
    assert np.array_equal(a, b), "same seed must give the same mask"
    changed = (a != m).sum()
    assert changed > 20, f"{cfg}: only {changed} pixels changed"
    iou = (a & m).sum() / (a | m).sum()
    assert iou > 0.8, f"{cfg}: noise destroyed the silhouette (IoU {iou:.3f})"


def test_noise_direction():
    m = _square()
    rng = np.random.default_rng(0)
    assert apply_noise(m, NoiseConfig(dilation_radius=2), rng).sum() > m.sum()
    assert apply_noise(m, NoiseConfig(erosion_radius=2), rng).sum() < m.sum()
    assert apply_noise(m, NoiseConfig(holes=5), rng).sum() < m.sum()
    assert apply_noise(m, NoiseConfig(blobs=5), rng).sum() > m.sum()
    c = apply_noise(m, NoiseConfig(jitter_px=1.5), np.random.default_rng(1))
    d = apply_noise(m, NoiseConfig(jitter_px=1.5), np.random.default_rng(2))
    assert not np.array_equal(c, d), "different seeds should differ"


def test_noise_config_validates():
    with pytest.raises(ValueError, match="erosion_radius"):
        NoiseConfig(erosion_radius=-1)
    with pytest.raises(ValueError, match="hole_radius_px"):
        NoiseConfig(hole_radius_px=(3.0, 1.0))


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        return next(int(ln.split()[1]) / 1024.0 for ln in f if ln.startswith("VmRSS:"))


@pytest.mark.parametrize("backend,frames", [pytest.param("pyrender", 60, marks=BACKENDS[2].marks),
                                            pytest.param("blender", 20, marks=BACKENDS[0].marks)])
def test_render_memory_flat(renderers, posed_body, backend, frames):
    """Regression: pyrender's shader cache missed on every OSMesa render and leaked ~0.4 MB per view."""
    from models.offline.camera_rigs import default_rig

    verts, faces = posed_body
    cams = default_rig(W, H, f=200.0)[:2]
    r = renderers(backend)
    for i in range(5):
        r.render(verts + 0.001 * i, faces, cams)
    before = _rss_mb()
    for i in range(frames):
        r.render(verts + 0.001 * i, faces, cams)
    growth = _rss_mb() - before
    assert growth < 8.0, f"{backend}: RSS grew {growth:.1f} MB over {frames} frames x {len(cams)} views"
