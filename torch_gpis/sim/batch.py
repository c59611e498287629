"""Evaluation batch function: grasp episodes given as plain dicts (one batch, one call).

:func:`run_episode_records` is what ``torch-gpis evaluate`` runs on its workers (named
``"torch_gpis.sim.batch:run_episode_records"``): it turns episode dicts
(:meth:`torch_gpis.evaluation.EpisodeSpec.to_dict`) into one batched
:class:`~torch_gpis.sim.episode.GraspEpisodes` (B PyBullet clients, one controller call per
tick) and returns one JSON-ready outcome per episode. All episodes of a batch share a shape
source (the runner groups them so); each keeps its own seed, so its outcome does not depend on
its batch mates. Per-episode options may be given in ``extra``: ``size``, ``mass``, ``friction``;
episode settings shared by the batch: ``attempts`` (:attr:`EpisodeConfig.attempts`),
``touches`` (:attr:`EpisodeConfig.touches`) and ``scorer`` (:attr:`EpisodeConfig.scorer`, a
checkpoint path that every worker loads itself). The outcome's per-attempt records
(:attr:`Outcome.attempts`) are returned as ``grasp_attempts``: the evaluation runner's own
``attempts`` field counts its tries of a batch.
"""

from __future__ import annotations

import dataclasses

from torch_gpis.errors import InputDataError
from torch_gpis.sim.episode import EpisodeConfig, GraspEpisodes
from torch_gpis.sim.scene import ObjectSpec

# the shape source names of the evaluation, as the episodes call them
SOURCE_ALIASES = {"gp": "camera+touch", "gp_touch": "camera+touch", "gp_camera": "camera"}
#: Result key of an episode's arrays (``record_data``); the runner moves them to the batch's
#: sidecar file (:mod:`torch_gpis.evaluation.episode_data`), never into the JSON record.
ARRAYS_KEY = "_arrays"


#: ``extra`` keys that set EpisodeConfig fields (the same for every episode of a batch).
SHARED_SETTINGS = ("attempts", "touches", "scorer")
#: Their types (JSON gives them back as plain values).
_SETTING_TYPES = {"attempts": int, "touches": int, "scorer": str}


def _shared_settings(episodes: list[dict]) -> dict:
    out = {}
    for key in SHARED_SETTINGS:
        values = {e.get("extra", {}).get(key) for e in episodes}
        if len(values) != 1:
            raise InputDataError(f"a batch must share one `{key}`, got {sorted(map(str, values))}")
        value = values.pop()
        if value is not None:
            out[key] = _SETTING_TYPES[key](value)
    return out


def run_episode_records(
    episodes: list[dict], record_data: bool = False, config: dict | None = None
) -> list[dict]:
    """Run one batch of grasp episodes; returns one outcome dict per episode, in order.

    Args:
        episodes: Episode dicts (:meth:`~torch_gpis.evaluation.EpisodeSpec.to_dict`).
        record_data: Also return each episode's arrays
            (:attr:`~torch_gpis.sim.episode.EpisodeResult.data`) under :data:`ARRAYS_KEY`.
        config: :class:`~torch_gpis.sim.episode.EpisodeConfig` fields to override (plain
            values, e.g. ``{"hold_time": 0.5}``).
    """
    if not episodes:
        return []
    sources = {SOURCE_ALIASES.get(e["shape_source"], e["shape_source"]) for e in episodes}
    if len(sources) != 1:
        raise InputDataError(f"a batch must share one shape source, got {sorted(sources)}")
    objects = []
    for e in episodes:
        extra = e.get("extra", {})
        objects.append(
            ObjectSpec(
                kind=e["object"],
                position=tuple(e["position"]),
                yaw=float(e["yaw"]),
                size=tuple(extra["size"]) if "size" in extra else None,
                mass=extra.get("mass"),
                friction=float(extra.get("friction", 0.8)),
            )
        )
    try:
        config = EpisodeConfig(
            **{
                **(config or {}),
                **_shared_settings(episodes),
                "shape_source": sources.pop(),
                "record_data": record_data,
            }
        )
    except TypeError as exc:
        raise InputDataError(f"`config`: {exc}") from exc
    result = GraspEpisodes(objects, config, seeds=[int(e["seed"]) for e in episodes]).run()
    out = []
    for k, o in enumerate(result.outcomes):
        d = dataclasses.asdict(o)
        d["failure_reason"] = d.pop("reason")
        d["grasp_attempts"] = d.pop("attempts")
        # the spec's own fields (object, position, ...) stay authoritative in the record
        for key in ("object", "position", "yaw", "shape_source", "seed"):
            d.pop(key, None)
        if result.data is not None:
            d[ARRAYS_KEY] = result.data[k]
        out.append(d)
    return out
