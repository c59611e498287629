"""Shapes: parametric potentials, random shapes from the GP prior, potential combinators."""

from torch_gpis.shapes.combinators import (
    ConcatPotential,
    DerivedPotential,
    OffsetPotential,
    concat_shapes,
    inflate,
)
from torch_gpis.shapes.parametric import Box, Cylinder, ParametricShape, Sphere, smooth_max
from torch_gpis.shapes.random_shape import RandomShape, RandomShapeConfig

__all__ = [
    "Box",
    "ConcatPotential",
    "Cylinder",
    "DerivedPotential",
    "OffsetPotential",
    "ParametricShape",
    "RandomShape",
    "RandomShapeConfig",
    "Sphere",
    "concat_shapes",
    "inflate",
    "smooth_max",
]
