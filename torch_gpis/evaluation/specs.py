"""Episode specifications: what one grasp episode runs, reproducibly enumerated."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field

import numpy as np

from torch_gpis.errors import InputDataError


@dataclass(frozen=True)
class EpisodeSpec:
    """Parameters of one episode; ``episode_id`` is a stable hash of everything else.

    Attributes:
        object: Object name (``box``, ``cylinder``, ``ball``) or a URDF/mesh path.
        position: ``(x, y)`` on the table, metres, world frame.
        yaw: Rotation about z, radians.
        shape_source: How the controller's potential is made (e.g. ``parametric``, ``gp``).
        seed: Episode seed (noise, perception).
        extra: Further JSON-serialisable options passed through to the episode function.
    """

    object: str
    position: tuple[float, float]
    yaw: float
    shape_source: str
    seed: int
    extra: dict = field(default_factory=dict)

    @property
    def episode_id(self) -> str:
        """16 hex digits identifying the episode (same parameters, same id, on any machine)."""
        payload = json.dumps(self.params(), sort_keys=True).encode()
        return hashlib.sha256(payload).hexdigest()[:16]

    def params(self) -> dict:
        """The parameters as a JSON-ready dict (without the id)."""
        d = asdict(self)
        d["position"] = list(self.position)
        return d

    def to_dict(self) -> dict:
        """The parameters and the id."""
        return {"episode_id": self.episode_id, **self.params()}

    @classmethod
    def from_dict(cls, d: dict) -> EpisodeSpec:
        """Inverse of :meth:`to_dict` (the id is recomputed, not trusted)."""
        return cls(
            object=d["object"],
            position=tuple(float(v) for v in d["position"]),
            yaw=float(d["yaw"]),
            shape_source=d["shape_source"],
            seed=int(d["seed"]),
            extra=dict(d.get("extra", {})),
        )


def make_specs(
    objects: list[str],
    placements: int,
    shape_sources: list[str],
    seeds: int,
    region: tuple[tuple[float, float], tuple[float, float]],
    base_seed: int = 0,
    yaw_range: tuple[float, float] = (-np.pi, np.pi),
    extra: dict | None = None,
) -> list[EpisodeSpec]:
    """All combinations objects x placements x shape sources x seeds, in a fixed order.

    Placements are sampled uniformly in ``region`` from ``base_seed`` (one draw per object and
    placement index), so the same arguments give the same episodes everywhere, and every shape
    source and seed sees the same placements (a paired comparison).

    Args:
        objects: Object names or paths.
        placements: Placements per object, >= 1.
        shape_sources: Shape sources to compare.
        seeds: Seeds per placement and source, >= 1.
        region: ``((x_min, x_max), (y_min, y_max))`` of the reachable table region.
        base_seed: Seed of the placement sampler.
        yaw_range: Interval the yaw is drawn from.
        extra: Options added to every spec.

    Returns:
        The list of specs.
    """
    if not objects:
        raise InputDataError("`objects` is empty")
    if not shape_sources:
        raise InputDataError("`shape_sources` is empty")
    if placements < 1 or seeds < 1:
        raise InputDataError(f"`placements` and `seeds` must be >= 1, got {placements}, {seeds}")
    (x0, x1), (y0, y1) = region
    if not (x1 > x0 and y1 > y0):
        raise InputDataError(f"`region` must be ((x_min, x_max), (y_min, y_max)), got {region}")
    rng = np.random.default_rng(base_seed)
    specs = []
    for obj in objects:
        draws = rng.uniform([x0, y0, yaw_range[0]], [x1, y1, yaw_range[1]], size=(placements, 3))
        for x, y, yaw in draws:
            for source in shape_sources:
                for s in range(seeds):
                    specs.append(
                        EpisodeSpec(
                            object=obj,
                            position=(round(float(x), 6), round(float(y), 6)),
                            yaw=round(float(yaw), 6),
                            shape_source=source,
                            seed=base_seed * 1000 + s,
                            extra=dict(extra or {}),
                        )
                    )
    return specs
