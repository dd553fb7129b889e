"""A request's arguments defaulted against the settings and checked, one function per kind of request.

Each returns the keyword arguments of the domain function the request runs, so the service
methods and the tracking sessions spell every default once: an argument left None takes
the setting, a given one is checked against the setting's bound (InvalidInput otherwise).
"""

from __future__ import annotations

from typing import Any

from lcd import checks
from lcd.relocalize import METHODS, RETRIEVALS

from .settings import Settings


def localize(s: Settings, *, max_keypoints: Any = None, ratio: Any = None, reprojection_px: Any = None, patch_size: Any = None,
             method: Any = None) -> dict:  # fmt: skip
    """Keyword arguments of :func:`lcd.relocalize.localize_in_map` (``method`` included) from the ``localize_*`` settings."""
    ratio = checks.number(s.localize_ratio if ratio is None else ratio, "ratio", 0.0, 1.0, lo_open=True)
    out = {
        "method": checks.one_of(s.localize_method if method is None else method, "method", METHODS),
        "max_keypoints": checks.integer(s.localize_keypoints if max_keypoints is None else max_keypoints, "max_keypoints", 1, s.localize_max_keypoints),
        "ratio": None if ratio >= 1.0 else ratio,
        "feature_ratio": None if s.localize_feature_ratio >= 1.0 else s.localize_feature_ratio,
        "reprojection_px": checks.positive(s.localize_reprojection_px if reprojection_px is None else reprojection_px, "reprojection_px"),
        "iterations": s.localize_iterations,
        "min_inliers": s.localize_min_inliers,
        "enough_inliers": s.localize_enough_inliers,
        "sift_scale": s.localize_sift_scale,
        "seed": s.seed,
        "fallback_patch_px": s.localize_patch_px,
        "scales": tuple(s.localize_scales),
        # a fixed footprint; without one each candidate's own (its nominal depth), or localize_patch_px
        "patch_size": None if patch_size is None else checks.integer(patch_size, "patch_size", 1, s.max_patch_px),
        "registration": {"min_fitness": s.localize_min_fitness, "max_rmse": s.localize_max_rmse, "max_free_space": s.localize_max_free_space,
                         "min_colour_correlation": s.localize_min_colour_correlation,
                         "lcd_keypoints": s.localize_registration_keypoints,
                         "cloud_voxel": s.submap_cloud_voxel or 0.01},
        "enough_fitness": s.localize_enough_fitness,
    }
    return out


def retrieval(s: Settings, value: Any = None) -> str:
    """How a query with depth is retrieved: ``localize_retrieval`` unless the request says (image, cloud, fused)."""
    return checks.one_of(s.localize_retrieval if value is None else value, "retrieval", RETRIEVALS)


def candidates(s: Settings, k: Any = None) -> int:
    """Submaps retrieved for a photo given no map: ``localize_candidates``, at most ``localize_max_candidates``."""
    return checks.integer(s.localize_candidates if k is None else k, "candidates", 1, s.localize_max_candidates)


def search(s: Settings, k: Any = None, patch_size: Any = None, grid_step: Any = None) -> tuple[int, int | tuple[int, ...], int]:
    """(k, patch side(s), grid_step) of a submap search from the ``search_*`` settings: a request's ``patch_size`` is one
    side on its grid step; without one, the ``search_patch_px`` sides (:func:`lcd.describe.grid_scales`)."""
    sides = tuple(s.search_patch_px) if patch_size is None else checks.integer(patch_size, "patch_size", 1, s.max_patch_px)
    return (checks.integer(s.search_k if k is None else k, "k", 1, s.max_search_k), sides,
            checks.integer(s.search_grid_step_px if grid_step is None else grid_step, "grid_step", 1, s.max_patch_px))  # fmt: skip


def cloud_points(s: Settings, max_points: Any = None) -> int:
    """Points of a submap cloud read: ``submap_cloud_points`` unless the request says, at most ``submap_cloud_max_points``."""
    return checks.integer(s.submap_cloud_points if max_points is None else max_points, "max_points", 1, s.submap_cloud_max_points)
