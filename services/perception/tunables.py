"""Every tunable of prompted segmentation: the geometric segmenter, the selection, the output.

One frozen record (`SegmentConfig`) read by `geometric` (table, clusters, masks), `features`
(crop padding), `select` (scoring, merge and winner rules) and `segment` (the output cloud).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SegmentConfig:
    """Every tunable of prompted segmentation (geometric segmenter + scoring + output).

    Sizes suit table-top objects of 3-25 cm seen from 0.4-1.5 m by a 640x480 camera, with
    depth noise of a few millimetres (`lensdff.shared.sim.camera.DepthNoise`).
    """

    # -- table plane (RANSAC on a thinned copy of the cloud, then a least-squares refit)
    plane_subsample: int = 8  # every k-th valid pixel (raster order) feeds the plane fit
    plane_voxel_m: float = 0.01  # the thinned cloud is voxel-downsampled at this size
    plane_distance_m: float = 0.005  # RANSAC inlier distance
    plane_iterations: int = 150
    plane_min_inlier_fraction: float = 0.2  # of the thinned cloud; less = no table in view
    # Points closer to the table than max(above_plane_min_m, above_plane_sigmas * the
    # table's robust residual) belong to it: thin objects survive ideal depth, noisy depth
    # does not scatter table specks.
    above_plane_min_m: float = 0.002
    above_plane_sigmas: float = 4.0
    max_height_m: float = 0.4  # points higher above the table are not table-top objects
    # -- clustering (DBSCAN on voxel centroids of the points above the table)
    cluster_voxel_m: float = 0.004
    dbscan_eps_m: float = 0.009  # below the 1.5 cm gap scenes keep between objects
    dbscan_min_points: int = 6
    min_cluster_pixels: int = 120  # smaller masks are specks, not objects
    max_cluster_extent_m: float = 0.6  # larger clusters (walls, arms) are not objects
    # -- mask refinement
    flying_jump_m: float = 0.02  # a pixel this far in depth from both neighbours flies
    max_hole_px: int = 150  # enclosed holes up to this area (no table seen) are filled
    # -- scoring
    crop_pad_fraction: float = 0.1  # of the box's larger side, on each side
    crop_pad_min_px: int = 8
    # default cosine threshold; each backend passes its own (the service passes
    # `PerceptionConfig.threshold`)
    threshold: float = 0.2
    # Parts of one object that clustering split apart (at a depth jump) are merged back: a
    # candidate scoring at least this fraction of the winner's score whose mask comes
    # within `merge_gap_px` of the winner's in the image.
    merge_score_ratio: float = 0.6
    merge_gap_px: int = 3
    # With a category check: a piece joins by its score only if the category it looks
    # most like is the one the prompt names (False: if it agrees `min_agreement` with it).
    merge_same_category: bool = True
    # With a category check: the winner is the best-scoring candidate among those above
    # the threshold whose category agreement is at least this fraction of the best
    # agreement (0: the best score alone). "The handle of the dustpan" scored a drill
    # beside it best in some test views (docs/benchmark.md, "Neighbours merged in").
    select_agreement_ratio: float = 0.25
    # A touching candidate this close to a member in 3D (nearest points) joins whatever it
    # scores: clustering splits a thin junction (a screwdriver's shaft from its handle, 9-13
    # mm apart on the voxel grid), while distinct objects stand at least 15 mm apart
    # (`PLACEMENT.gap_m`; docs/benchmark.md, "Pieces split at a thin junction"). 0 turns
    # this off.
    join_gap_m: float = 0.012
    score_max_pixels: int = 1024  # a candidate's score pools at most this many of its pixels
    # -- output cloud
    normal_knn: int = 20
    random_seed: int = 0  # RANSAC sampling, so a view always segments the same way


DEFAULT_CONFIG = SegmentConfig()
