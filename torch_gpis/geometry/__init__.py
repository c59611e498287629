"""Geometry: grids, shape metrics (similarity, IoU, Chamfer) and meshes (:mod:`.mesh`)."""

from torch_gpis.geometry.grid import evaluate_on_grid, grid_points
from torch_gpis.geometry.metrics import (
    chamfer_distance,
    inside,
    iou,
    iou_from_inside,
    similarity,
    similarity_from_inside,
    volume,
)

__all__ = [
    "chamfer_distance",
    "evaluate_on_grid",
    "grid_points",
    "inside",
    "iou",
    "iou_from_inside",
    "similarity",
    "similarity_from_inside",
    "volume",
]
