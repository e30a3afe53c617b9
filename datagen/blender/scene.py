"""A headless Blender scene for one subject: cmu_mb armature + skinned body mesh, posed per frame.

Poses reach Blender through *our* parser and direct pose-bone setting, not Blender's BVH importer.
Why: the importer builds its own armature with its own rest orientations and scale, so every BVH would
need retargeting onto the subject's rig, and the pose convention would live in two places (Blender's
and ours). Setting pose bones from ``models.body.skeleton``'s convention keeps one convention for the whole
project; the tests hold Blender's deformed vertices to the numpy reference LBS (``models.body.skeleton.skin``)
to well under a millimetre.

Conversion. A bone's ``matrix_local`` is ``[L | j]`` (rest rotation L, including Blender's roll, and rest
head j, armature space = world here). Our local rotation R_i is in a world-aligned frame at the head, so
Blender's ``matrix_basis`` is ``L^-1 R_i L`` with zero translation for every child bone (heads stay
attached), and for the root ``[L^-1 R_0 L | L^-1 (root - j_0)]``. Derivation: Blender skins with
``pose_matrix @ matrix_local^-1`` and ``pose_matrix = parent_pose @ parent_local^-1 @ matrix_local @ basis``;
equating with v' = G_i (v - j_i) + j'_i gives the formula above.

One process holds one ``bpy`` state: call :func:`reset` between subjects (or tasks) so no mesh,
armature or action leaks, and recycle worker processes for long runs (a process that renders many
scenes keeps growing even after resets, so the dataset builder restarts its workers every few tasks).
"""

from __future__ import annotations

import numpy as np

from models.body.skeleton import BONES, PARENTS

ARMATURE_NAME = "hf_armature"
MESH_NAME = "hf_body"


def _bpy():
    import bpy  # heavy import kept local: `import datagen.blender.scene` must stay cheap

    return bpy


def reset() -> None:
    """Remove every object and data block (objects, meshes, armatures, actions, cameras, images, ...).

    Uses ``batch_remove`` over the ID collections plus an orphan purge rather than
    ``read_factory_settings``: it is ~10x faster and keeps the render settings of other scenes a caller
    may have set up deliberately; everything a subject created is gone afterwards.
    """
    bpy = _bpy()
    colls = (bpy.data.objects, bpy.data.meshes, bpy.data.armatures, bpy.data.actions, bpy.data.cameras,
             bpy.data.images, bpy.data.materials, bpy.data.lights, bpy.data.curves)
    for coll in colls:
        ids = list(coll)
        if ids:
            bpy.data.batch_remove(ids)
    keep = bpy.context.scene  # Blender needs one scene to exist; keep the context's
    for sc in list(bpy.data.scenes):
        if sc != keep:
            bpy.data.scenes.remove(sc)
    bpy.data.orphans_purge(do_local_ids=True, do_linked_ids=True, do_recursive=True)


def _rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations -> (N, 4) unit quaternions (w, x, y, z), Blender's order; w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    n = R.shape[0]
    q = np.empty((n, 4))
    tr = np.trace(R, axis1=1, axis2=2)
    # Choose the numerically largest component per rotation (Shepperd's method).
    diag = np.stack([tr, R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], axis=1)
    k = np.argmax(diag, axis=1)
    for i in range(n):
        m = R[i]
        if k[i] == 0:
            s = 2.0 * np.sqrt(max(1.0 + tr[i], 1e-300))
            q[i] = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        elif k[i] == 1:
            s = 2.0 * np.sqrt(max(1.0 + m[0, 0] - m[1, 1] - m[2, 2], 1e-300))
            q[i] = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        elif k[i] == 2:
            s = 2.0 * np.sqrt(max(1.0 + m[1, 1] - m[0, 0] - m[2, 2], 1e-300))
            q[i] = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        else:
            s = 2.0 * np.sqrt(max(1.0 + m[2, 2] - m[0, 0] - m[1, 1], 1e-300))
            q[i] = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


class BlenderBody:
    """One subject's armature + skinned mesh in the current ``bpy`` scene.

    rest_vertices: (V, 3) metres, world frame (body vertices only, e.g. the first ``mh.N_BODY``).
    faces: (F, 3) int triangles over those vertices.
    rest_heads, rest_tails: (31, 3) metres, bones in ``models.body.skeleton.BONES`` order.
    rolls: (31,) radians, Blender bone rolls (``mh.load_rig(root).roll``); they change Blender's bone
        axes only, never the posed result, because :meth:`pose` converts through each bone's rest matrix.
    weights_idx, weights_val: (V, k) bone indices and normalised weights.
    """

    def __init__(self, rest_vertices, faces, rest_heads, rest_tails, rolls, weights_idx, weights_val):
        bpy = _bpy()
        self.rest_vertices = np.asarray(rest_vertices, dtype=np.float64)
        self.rest_heads = np.asarray(rest_heads, dtype=np.float64)
        self.rest_tails = np.asarray(rest_tails, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64)
        nb = len(BONES)
        if self.rest_heads.shape != (nb, 3) or self.rest_tails.shape != (nb, 3):
            raise ValueError(f"BlenderBody: rest_heads/rest_tails must be ({nb}, 3), got "
                             f"{self.rest_heads.shape} / {self.rest_tails.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3 or faces.max() >= len(self.rest_vertices):
            raise ValueError(f"BlenderBody: faces must be (F, 3) indices < {len(self.rest_vertices)}")
        scene = bpy.context.scene
        self._scene = scene

        # Armature: edit bones need edit mode on the active object.
        arm_data = bpy.data.armatures.new(ARMATURE_NAME)
        arm = bpy.data.objects.new(ARMATURE_NAME, arm_data)
        scene.collection.objects.link(arm)
        bpy.context.view_layer.objects.active = arm
        bpy.ops.object.mode_set(mode="EDIT")
        ebones = []
        for i, name in enumerate(BONES):
            eb = arm_data.edit_bones.new(name)
            eb.head = self.rest_heads[i]
            eb.tail = self.rest_tails[i]
            eb.roll = float(rolls[i])
            eb.use_connect = False
            if PARENTS[i] >= 0:
                eb.parent = ebones[PARENTS[i]]
            ebones.append(eb)
        bpy.ops.object.mode_set(mode="OBJECT")
        # (31, 3, 3) rest rotations L (matrix_local's rotation block), as Blender computed them from roll.
        self._L = np.array([np.array(arm_data.bones[b].matrix_local)[:3, :3] for b in BONES])
        for pb in arm.pose.bones:
            pb.rotation_mode = "QUATERNION"
        # Blender's own bone order, mapped to ours, so foreach_get/set can be used in bulk.
        self._order = np.array([BONES.index(pb.name) for pb in arm.pose.bones])

        # Mesh with one vertex group per bone and an Armature modifier.
        me = bpy.data.meshes.new(MESH_NAME)
        nv, nf = len(self.rest_vertices), len(faces)
        me.vertices.add(nv)
        me.vertices.foreach_set("co", self.rest_vertices.astype(np.float32).ravel())
        me.loops.add(3 * nf)
        me.loops.foreach_set("vertex_index", faces.astype(np.int32).ravel())
        me.polygons.add(nf)
        me.polygons.foreach_set("loop_start", np.arange(0, 3 * nf, 3, dtype=np.int32))
        me.update()
        me.validate(verbose=False)
        obj = bpy.data.objects.new(MESH_NAME, me)
        scene.collection.objects.link(obj)
        wi = np.asarray(weights_idx, dtype=np.int64)
        wv = np.asarray(weights_val, dtype=np.float64)
        groups = [obj.vertex_groups.new(name=b) for b in BONES]
        # Bulk add: one call per (bone, distinct weight) instead of one per (vertex, bone).
        keep = wv > 0
        bone_ids, vert_ids, vals = wi[keep], np.nonzero(keep)[0], wv[keep]
        order = np.lexsort((vals, bone_ids))
        bone_ids, vert_ids, vals = bone_ids[order], vert_ids[order], vals[order]
        brk = np.flatnonzero((np.diff(bone_ids) != 0) | (np.diff(vals) != 0)) + 1
        for s, e in zip(np.r_[0, brk], np.r_[brk, len(vals)], strict=True):
            groups[bone_ids[s]].add(vert_ids[s:e].tolist(), float(vals[s]), "REPLACE")
        mod = obj.modifiers.new("armature", "ARMATURE")
        mod.object = arm
        mod.use_vertex_groups = True
        mod.use_bone_envelopes = False
        mod.use_deform_preserve_volume = False
        self.armature, self.mesh_object = arm, obj
        self._co = np.empty(nv * 3, dtype=np.float32)
        self._heads = np.empty(nb * 3, dtype=np.float32)

    @property
    def n_vertices(self) -> int:
        return len(self.rest_vertices)

    def _set_pose(self, rotations, root_position) -> None:
        R = np.asarray(rotations, dtype=np.float64)
        if R.shape != (len(BONES), 3, 3):
            raise ValueError(f"pose: rotations must be ({len(BONES)}, 3, 3), got {R.shape}")
        ad = self.armature.animation_data
        if ad is not None and ad.action is not None:
            ad.action = None  # an assigned action would overwrite the pose bones on evaluation
        L = self._L
        basis = np.einsum("bji,bjk,bkl->bil", L, R, L)  # L^T R L per bone
        q = _rotation_to_quaternion(basis)
        bones = self.armature.pose.bones
        bones.foreach_set("rotation_quaternion", q[self._order].ravel())
        loc = L[0].T @ (np.asarray(root_position, dtype=np.float64).reshape(3) - self.rest_heads[0])
        bones[BONES[0]].location = loc

    def _read(self):
        bpy = _bpy()
        dg = bpy.context.evaluated_depsgraph_get()
        ev = self.mesh_object.evaluated_get(dg)
        ev.data.vertices.foreach_get("co", self._co)
        self.armature.evaluated_get(dg).pose.bones.foreach_get("head", self._heads)
        heads = np.empty((len(BONES), 3))
        heads[self._order] = self._heads.reshape(-1, 3)
        return self._co.reshape(-1, 3).astype(np.float64), heads

    def pose(self, rotations, root_position) -> tuple[np.ndarray, np.ndarray]:
        """Pose the body: rotations (31, 3, 3) in our convention, root_position (3,) metres (Hips head).

        Returns (vertices (V, 3), heads (31, 3)), float64 metres, world frame, read from the evaluated
        depsgraph (no temporary mesh data block, so memory stays flat over long sequences).
        """
        self._set_pose(rotations, root_position)
        return self._read()

    def pose_sequence(self, rotations, root_positions):
        """Yield (vertices (V, 3), heads (31, 3)) for each frame of (F, 31, 3, 3) / (F, 3) inputs.

        Direct pose setting per frame (the default path of datagen): identical to :meth:`animate` +
        :meth:`frame`, but it allocates no action/F-curve data blocks and frames can stream from a parser.
        """
        rot = np.asarray(rotations)
        root = np.asarray(root_positions).reshape(-1, 3)
        for f in range(rot.shape[0]):
            yield self.pose(rot[f], root[f])

    def animate(self, rotations, root_positions, name: str = "hf_motion") -> int:
        """Keyframe a whole motion as a Blender action (frames 1..F, constant interpolation).

        rotations (F, 31, 3, 3) in our convention, root_positions (F, 3) metres. For inspecting a motion
        in Blender or saving a .blend; returns F. Use :meth:`frame` to evaluate a frame.
        """
        bpy = _bpy()
        R = np.asarray(rotations, dtype=np.float64)
        root = np.asarray(root_positions, dtype=np.float64).reshape(-1, 3)
        F, nb = R.shape[0], len(BONES)
        if R.shape[1:] != (nb, 3, 3) or root.shape[0] != F:
            raise ValueError(f"animate: need rotations (F, {nb}, 3, 3) and root (F, 3), got {R.shape} / "
                             f"{root.shape}")
        L = self._L
        basis = np.einsum("bji,fbjk,bkl->fbil", L, R, L)
        q = _rotation_to_quaternion(basis.reshape(-1, 3, 3)).reshape(F, nb, 4)
        loc = (root - self.rest_heads[0]) @ L[0]  # rows: L^T (root - j0)
        arm = self.armature
        if arm.animation_data is None:
            arm.animation_data_create()
        old = arm.animation_data.action
        act = bpy.data.actions.new(name)
        frames = np.arange(1, F + 1, dtype=np.float64)
        constant = np.zeros(F, dtype=np.int32)  # enum index 0 = CONSTANT: no interpolation between frames
        channels = [(f'pose.bones["{b}"].rotation_quaternion', c, b, q[:, i, c])
                    for i, b in enumerate(BONES) for c in range(4)]
        channels += [(f'pose.bones["{BONES[0]}"].location', c, BONES[0], loc[:, c]) for c in range(3)]
        for path, c, group, values in channels:
            fc = act.fcurves.new(path, index=c, action_group=group)
            fc.keyframe_points.add(F)
            fc.keyframe_points.foreach_set("co", np.stack([frames, values], axis=1).ravel())
            fc.keyframe_points.foreach_set("interpolation", constant)
            fc.update()
        arm.animation_data.action = act
        if old is not None and old.users == 0:
            bpy.data.actions.remove(old)
        bpy.context.evaluated_depsgraph_get().update()  # rebuild relations now, else frame 1 reads stale
        self._scene.frame_start, self._scene.frame_end = 1, F
        return F

    def frame(self, f: int) -> tuple[np.ndarray, np.ndarray]:
        """Evaluate keyframed frame ``f`` (1-based, see :meth:`animate`): (vertices (V, 3), heads (31, 3))."""
        self._scene.frame_set(int(f))
        return self._read()

    def rest_pose(self) -> None:
        """Clear the pose (identity rotations, root at its rest head)."""
        eye = np.broadcast_to(np.eye(3), (len(BONES), 3, 3))
        self._set_pose(eye, self.rest_heads[0])


def build_body(rest_vertices, faces, rest_heads, rest_tails, rolls, weights_idx, weights_val) -> BlenderBody:
    """Construct a :class:`BlenderBody` in the current scene (call :func:`reset` first between subjects)."""
    return BlenderBody(rest_vertices, faces, rest_heads, rest_tails, rolls, weights_idx, weights_val)


def base_body() -> BlenderBody:
    """The floor-referenced MakeHuman base mesh as a Blender body (for tests, benchmarks and previews)."""
    from datagen.body import assets
    from datagen.body.makehuman import floor_base_body

    b = floor_base_body(assets.mpfb2_dir())
    return BlenderBody(b.vertices, b.faces, b.heads, b.tails, b.roll, b.weights_idx, b.weights_val)
