"""Evaluation batch function: grasp episodes given as plain dicts (one queue, one call).

:func:`run_episode_records` is what ``torch-gpis evaluate`` runs on its workers (named
``"torch_gpis.sim.batch:run_episode_records"``): it runs a queue of episode dicts
(:meth:`torch_gpis.evaluation.EpisodeSpec.to_dict`) through one continuously batched
:class:`~torch_gpis.sim.episode.GraspEpisodes` (``slots`` PyBullet clients, one controller call
per tick; a slot whose episode ends takes the next one of the queue) and returns one JSON-ready
outcome per episode, in queue order; ``on_result`` hands each one over as soon as its episode
ends (the runner writes it at once). All episodes of a call share a shape source (the runner
groups them so); each keeps its own seed, and its outcome does not depend on its batch mates or
on ``slots`` (docs/episodes.md#continuous-batching). Per-episode options may be given in
``extra``: ``size``, ``mass``, ``friction``; episode settings shared by the call: ``attempts``
(:attr:`EpisodeConfig.attempts`), ``touches`` (:attr:`EpisodeConfig.touches`), ``touch_policy``
(:attr:`EpisodeConfig.touch_policy`), ``grasp_site`` (:attr:`EpisodeConfig.grasp_site`),
``tip_variance`` (:attr:`EpisodeConfig.tip_variance`), ``scorer``
(:attr:`EpisodeConfig.scorer`, a checkpoint path that every worker loads itself) and
``scorer_rejections`` (:attr:`EpisodeConfig.scorer_rejections`). The outcome's
per-attempt records (:attr:`Outcome.attempts`) are returned as ``grasp_attempts``: the
evaluation runner's own ``attempts`` field counts its tries of a queue. ``device``
(:attr:`EpisodeConfig.device`) is where a worker runs the episodes' torch work; the evaluation
passes it to every worker as a batch option (several local workers share one GPU).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from torch_gpis.errors import InputDataError
from torch_gpis.sim.episode import EpisodeConfig, GraspEpisodes
from torch_gpis.sim.scene import ObjectSpec

# the shape source names of the evaluation, as the episodes call them
SOURCE_ALIASES = {"gp": "camera+touch", "gp_touch": "camera+touch", "gp_camera": "camera"}
#: Result key of an episode's arrays (``record_data``); the runner moves them to the batch's
#: sidecar file (:mod:`torch_gpis.evaluation.episode_data`), never into the JSON record.
ARRAYS_KEY = "_arrays"


#: ``extra`` keys that set EpisodeConfig fields (the same for every episode of a batch).
SHARED_SETTINGS = ("attempts", "touches", "scorer", "scorer_rejections", "touch_policy",
                   "grasp_site", "tip_variance")  # fmt: skip
#: Their types (JSON gives them back as plain values).
_SETTING_TYPES = {"attempts": int, "touches": int, "scorer": str, "scorer_rejections": int,
                  "touch_policy": str, "grasp_site": bool, "tip_variance": bool}  # fmt: skip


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


def _record(outcome, arrays) -> dict:
    """An outcome as the JSON-ready result dict of the evaluation."""
    d = dataclasses.asdict(outcome)
    d["failure_reason"] = d.pop("reason")
    d["grasp_attempts"] = d.pop("attempts")
    # the spec's own fields (object, position, ...) stay authoritative in the record
    for key in ("object", "position", "yaw", "shape_source", "seed"):
        d.pop(key, None)
    if arrays is not None:
        d[ARRAYS_KEY] = arrays
    return d


def record_object(episode: dict) -> ObjectSpec:
    """The object an episode record (or spec dict) places: kind, position, yaw and ``extra``."""
    extra = episode.get("extra", {})
    return ObjectSpec(
        kind=episode["object"],
        position=tuple(episode["position"]),
        yaw=float(episode["yaw"]),
        size=tuple(extra["size"]) if "size" in extra else None,
        mass=extra.get("mass"),
        friction=float(extra.get("friction", 0.8)),
    )


def run_episode_records(
    episodes: list[dict],
    record_data: bool = False,
    config: dict | None = None,
    slots: int | None = None,
    on_result: Callable[[int, dict], None] | None = None,
    device: str | None = None,
) -> list[dict]:
    """Run a queue of grasp episodes; returns one outcome dict per episode, in order.

    Args:
        episodes: Episode dicts (:meth:`~torch_gpis.evaluation.EpisodeSpec.to_dict`).
        record_data: Also return each episode's arrays
            (:attr:`~torch_gpis.sim.episode.EpisodeResult.data`) under :data:`ARRAYS_KEY`.
        config: :class:`~torch_gpis.sim.episode.EpisodeConfig` fields to override (plain
            values, e.g. ``{"hold_time": 0.5}``).
        slots: Environments stepped together (default: every episode at once).
        on_result: Optional ``on_result(k, result)``, called when episode ``k`` ends.
        device: Torch device of the episodes (:attr:`~torch_gpis.sim.episode.EpisodeConfig.
            device`; default: ``config``'s, else ``"cpu"``).
    """
    if not episodes:
        return []
    sources = {SOURCE_ALIASES.get(e["shape_source"], e["shape_source"]) for e in episodes}
    if len(sources) != 1:
        raise InputDataError(f"a batch must share one shape source, got {sorted(sources)}")
    objects = [record_object(e) for e in episodes]
    try:
        config = EpisodeConfig(
            **{
                # the evaluation keeps outcomes, not the per-tick trajectory
                "record_trajectory": False,
                **(config or {}),
                **_shared_settings(episodes),
                **({} if device is None else {"device": device}),
                "shape_source": sources.pop(),
                "record_data": record_data,
            }
        )
    except TypeError as exc:
        raise InputDataError(f"`config`: {exc}") from exc
    report = None if on_result is None else (lambda k, o, arrays: on_result(k, _record(o, arrays)))
    seeds = [int(e["seed"]) for e in episodes]
    result = GraspEpisodes(objects, config, seeds=seeds, slots=slots).run(on_outcome=report)
    data = result.data or [None] * len(result.outcomes)
    return [_record(o, arrays) for o, arrays in zip(result.outcomes, data, strict=True)]
