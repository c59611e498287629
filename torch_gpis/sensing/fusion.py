"""Fusing observation sets of several sensors into one set the GP conditions on."""

from __future__ import annotations

import torch

from torch_gpis._validation import (
    broadcast_shapes,
    check_same_device_dtype,
)
from torch_gpis.errors import ShapeError
from torch_gpis.sensing.observations import (
    Observations,
)

_FIELDS = (
    "points",
    "point_cov",
    "point_noise",
    "normals",
    "normal_noise",
    "mask",
    "normal_mask",
    "values",
)


def fuse(*observation_sets: Observations, compact: bool = False) -> Observations:
    """Fuse observation sets from several sensors into one set (concatenated along ``N``).

    Batch shapes broadcast (e.g. one camera's set shared by every object, or a ``(B,)`` set of
    touches). The GP sees one joint Gaussian, so ``gp.condition(**fuse(a, b).as_kwargs())``
    equals conditioning on ``a`` and then ``post.update(**b.as_kwargs())``.

    Args:
        *observation_sets: Two or more :class:`Observations` of the same ``d``, dtype, device.
        compact: Move each batch member's real observations to the front and drop the columns
            that are padding in every batch member (fewer rows for the GP to factorise).

    Returns:
        The fused :class:`Observations`.
    """
    if not observation_sets:
        raise ValueError("`fuse` needs at least one Observations set")
    for i, o in enumerate(observation_sets):
        if not isinstance(o, Observations):
            raise TypeError(f"argument {i} of `fuse` must be Observations, got {type(o)!r}")
        if o.dim != observation_sets[0].dim:
            raise ShapeError(
                f"argument {i} of `fuse` has d={o.dim}, expected {observation_sets[0].dim}"
            )
        check_same_device_dtype(f"argument {i}", o.points, "argument 0", observation_sets[0].points)
    try:
        batch = broadcast_shapes(*(o.batch_shape for o in observation_sets))
    except ShapeError as exc:
        shapes = [tuple(o.batch_shape) for o in observation_sets]
        raise ShapeError(
            f"observation sets have batch shapes {shapes} that do not broadcast"
        ) from exc
    sets = [o.expand(batch) for o in observation_sets]
    fused = Observations(
        **{f: torch.cat([getattr(o, f) for o in sets], dim=len(batch)) for f in _FIELDS}
    )
    return _compact(fused) if compact else fused


def _compact(obs: Observations) -> Observations:
    """Stable-sort real observations to the front and trim all-padding columns."""
    nb = len(obs.batch_shape)
    order = torch.sort((~obs.mask).to(torch.int8), dim=-1, stable=True).indices
    keep = int(obs.num_observations.max()) if obs.mask.numel() else 0
    order = order[..., : max(keep, 1)]
    out = {}
    for f in _FIELDS:
        t = getattr(obs, f)
        idx = order.reshape(order.shape + (1,) * (t.dim() - nb - 1)).expand(
            order.shape + t.shape[nb + 1 :]
        )
        out[f] = torch.gather(t, nb, idx)
    return Observations(**out)


def stack(observation_sets: list[Observations]) -> Observations:
    """Stack per-object sets with different ``N`` into one batch `(B, N_max, ...)`, padded.

    Each set must be unbatched (its points `(N_b, d)`). Padding has ``mask`` False, the
    expected normal ``e_1`` and unit covariances, so it is harmless wherever it goes.

    Args:
        observation_sets: ``B`` unbatched :class:`Observations` of the same ``d``.

    Returns:
        One :class:`Observations` with batch shape ``(B,)``.
    """
    if not observation_sets:
        raise ValueError("`stack` needs at least one Observations set")
    for i, o in enumerate(observation_sets):
        if o.points.dim() != 2:
            raise ShapeError(
                f"set {i} of `stack` must be unbatched (N, d), got {tuple(o.points.shape)}"
            )
    n_max = max(o.points.shape[0] for o in observation_sets)
    d = observation_sets[0].dim
    like = observation_sets[0].points
    eye = torch.eye(d, dtype=like.dtype, device=like.device)
    pad_value = {
        "points": torch.zeros(d, dtype=like.dtype, device=like.device),
        "point_cov": eye,
        "point_noise": torch.ones((), dtype=like.dtype, device=like.device),
        "normals": eye[0],
        "normal_noise": eye,
        "mask": torch.zeros((), dtype=torch.bool, device=like.device),
        "normal_mask": torch.zeros((), dtype=torch.bool, device=like.device),
        "values": torch.zeros((), dtype=like.dtype, device=like.device),
    }
    out = {}
    for f in _FIELDS:
        rows = []
        for o in observation_sets:
            t = getattr(o, f)
            pad = pad_value[f].expand((n_max - t.shape[0],) + t.shape[1:])
            rows.append(torch.cat([t, pad], dim=0))
        out[f] = torch.stack(rows)
    return Observations(**out)
