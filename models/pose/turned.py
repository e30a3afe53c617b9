"""The upside-down hypothesis: a person in a cartwheel or a handstand, estimated on the hull turned over.

Why: the part classifier learnt people the right way up (heights above the hull's lowest cell are among
its features, and the training motions hold few inverted frames), so the hull of a person upside down is
labelled as if it stood, feet where the hands are; the skeleton fit and the refinement follow the labels.
Even with the true orientation given, the CMU default test split's inverted cartwheel frames (49_06 and
its mirror, 168 deg from upright) ended 840-930 mm from the truth. Turned half a turn about the world x
axis, that hull stands upright; the pipeline runs on the turned hull, and its estimate is turned back and
refined against the real masks.

The turn is exact in voxel indices (each cell keeps its row, so a sample index names the same voxel in
both hulls) and keeps the hull's lowest cell level: world point p of the hull is ``HALF_TURN @ p + d`` in
the turned one (:func:`turn_hull`). ``HALF_TURN`` is its own inverse, so the same maps bring the turned
estimate back (:func:`turn_back_points`, :func:`turn_back_params`, :func:`turn_orientation`).

When (``PoseEstimator``, ``PoseSettings.turn_hypothesis``): only where the masks are given and the frame's
own labels are unsure (mean top part probability below ``GATE``), and, where the orientation is given
rather than regressed, only if it says the person is upside down (:func:`upside_down`: the regressor
cannot tell, it saw few inverted people; a given one can, and without this test a val dance frame with
its true orientation was turned, 125 -> 374 mm for its sequence); a given orientation then decides alone
(the test split's inverted mirror cartwheel frame, true orientation: 813 -> 192 mm, where the silhouette
test below would refuse it). With the regressor's orientation the turned estimate is kept only if
it stands on its hands (a wrist is its lowest joint, :func:`on_hands`), explains the masks better (a lower
silhouette cost, ``models.fit.refine.Refiner.silhouette_cost``) and has labels about as sure (mean top
probability at least ``CONFIDENCE_RATIO`` x the frame's own). Each test is needed:

- on its hands: the vendored real capture (a woman in a long dress, standing) reads better upside down,
  the flared skirt as arms and the shoulders as legs (silhouette cost 0.64 against 2.17 over 20 views,
  labels 0.51 against 0.34 sure, in every 4-camera subset too), but that body stands on its head;
- the silhouettes: a star-shaped hull explains its masks nearly as well either way up;
- the labels: on a val dance frame tilted 35 deg the turned estimate explained the masks better
  (silhouette cost 1.51 against 1.98) while 860 mm from the truth (146 mm upright), its labels much less
  sure (0.29 against 0.38).

Headstands are therefore not recovered. The labels' test runs first, before the turned estimate's fit
and refinement: on a 90-frame test sequence of a person bending to the floor, 55 frames have unsure labels
and every turned hull's labels are at most 0.81 as sure, so each of those frames pays one more labelling
pass (shape contexts, geodesic features, the forest: ~35 ms) and no more.

Measured (``hullforge evaluate``, CMU default, the geodesic forest, the canonical RVM; the frame's own
labels below the gate on 5 % of val and 6 % of test frames): refined joints, GT / predicted orientation,
test 58.2 / 68.1 -> 52.5 / 59.2 mm (the inverted cartwheel frame 931 -> 49 mm), val 54.1 / 55.5 -> 50.6 /
53.9; the HumanEva-I rig, predicted, 75.3 -> 73.8 mm. Quarter turns about x and y (exact as well) were
tried on the sideways cartwheel frames (tilted 78 deg): 587-617 -> 207-271 mm for five passes per frame, so
only the half turn is tried. Cost: one more pass of the descriptors, classifier, mean-shift, skeleton fit
and refinement solve on the frames it is tried on.
"""

from __future__ import annotations

import numpy as np

from models.body.rotations import euler_xyz_to_matrix, matrix_to_euler_xyz, matrix_to_rotvec, rotvec_to_matrix
from models.body.skeleton import H36M_NAMES
from models.hull.voxels import VoxelGrid

__all__ = ["GATE", "CONFIDENCE_RATIO", "HALF_TURN", "turn_hull", "turn_back_points", "turn_back_params",
           "turn_orientation", "upside_down", "unsure", "sure_enough", "on_hands", "keep_turned"]

#: The turned hypothesis is tried where the frame's labels' mean top probability is below this (upright
#: frames of the CMU default val split: 0.4-0.75; its inverted and badly read frames: 0.24-0.45).
GATE = 0.45
#: ... and kept only if its own labels' mean top probability is at least this fraction of the frame's.
CONFIDENCE_RATIO = 0.85
#: The H3.6M wrists (left, right): an upside-down person stands on their hands.
WRISTS = (H36M_NAMES.index("left_wrist"), H36M_NAMES.index("right_wrist"))
#: Half a turn about world x: (x, y, z) -> (x, -y, -z). Symmetric, orthogonal, its own inverse.
HALF_TURN = np.diag([1.0, -1.0, -1.0])


def turn_hull(hull: VoxelGrid) -> tuple[VoxelGrid, np.ndarray]:
    """(the hull turned by ``HALF_TURN`` about its bounding box, d): the turned hull's cell centres are
    ``hull.centres() @ HALF_TURN.T + d`` row for row, its lowest cell on the hull's lowest level, its
    origin and cell size the hull's."""
    ijk = hull.ijk.astype(np.int64)
    lo, hi = ijk.min(axis=0), ijk.max(axis=0)
    out = ijk.copy()
    out[:, 1:] = lo[1:] + hi[1:] - ijk[:, 1:]             # y and z mirrored within the bounding box
    e = np.array([0, lo[1] + hi[1], lo[2] + hi[2]], dtype=np.float64)
    o, s = hull.origin, hull.size
    d = o - HALF_TURN @ o + s * (e + 0.5 * (1.0 - HALF_TURN.sum(axis=1)))
    return VoxelGrid(o, s, out.astype(np.int32)), d


def turn_back_points(points: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(..., 3) points of the turned hull's world -> the hull's world."""
    return (np.asarray(points, dtype=np.float64) - d) @ HALF_TURN


def turn_back_params(params: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Skeleton-fit parameters (root position, root axis-angle, the free bones' local axis-angles) posed in
    the turned hull's world -> the same body posed in the hull's world (only the root's change)."""
    p = np.array(params, dtype=np.float64)
    p[:3] = HALF_TURN @ (p[:3] - d)
    p[3:6] = matrix_to_rotvec(HALF_TURN @ rotvec_to_matrix(p[3:6]))
    return p


def turn_orientation(angles: np.ndarray) -> np.ndarray:
    """(3,) extrinsic xyz Euler radians of a body in one world -> the same body's in the other."""
    return matrix_to_euler_xyz(HALF_TURN @ euler_xyz_to_matrix(angles))


def upside_down(angles: np.ndarray) -> bool:
    """Does a body at (3,) extrinsic xyz Euler radians have its up axis below the horizontal?"""
    return bool(euler_xyz_to_matrix(angles)[2, 2] < 0.0)


def unsure(probabilities: np.ndarray) -> bool:
    """Are a frame's (S, 31) part probabilities unsure enough (mean top probability below ``GATE``) for the
    turned hypothesis to be tried?"""
    return float(np.mean(np.max(probabilities, axis=1))) < GATE


def on_hands(joints: np.ndarray) -> bool:
    """Is a wrist the lowest of (17, 3) H3.6M joints: does the body stand on its hands?"""
    return int(np.argmin(np.asarray(joints)[:, 2])) in WRISTS


def sure_enough(probabilities: np.ndarray, turned_probabilities: np.ndarray) -> bool:
    """Are the turned hull's labels at least ``CONFIDENCE_RATIO`` as sure (mean top probability) as the
    frame's own? Tested before the turned estimate's fit and refinement, which it spares most frames."""
    sure = float(np.mean(np.max(probabilities, axis=1)))
    return float(np.mean(np.max(turned_probabilities, axis=1))) >= CONFIDENCE_RATIO * sure


def keep_turned(probabilities: np.ndarray, turned_probabilities: np.ndarray, silhouette_cost: float,
                turned_silhouette_cost: float, turned_joints: np.ndarray) -> bool:
    """Does the turned estimate win: a body on its hands (:func:`on_hands`), a lower silhouette cost, and
    labels at least ``CONFIDENCE_RATIO`` as sure as the frame's own (:func:`sure_enough`)?"""
    return (on_hands(turned_joints) and turned_silhouette_cost < silhouette_cost
            and sure_enough(probabilities, turned_probabilities))
