"""The shape estimate a recorded episode lifted with, rebuilt from its arrays.

A ``--record-data`` episode stores every observation its GP was given: the camera's (with
their noise, the prior's points and the hyperparameters), the touches and the free-space points
of missed guarded moves (docs/evaluation.md#episode-data). Conditioning on them again gives the
posterior the episode had at lift-off, so a learning pipeline can query the estimate anywhere
(its mean, gradient and variance at other points than the recorded contacts). After a look that
replaced the estimate (a lost lift, an object the touches or a closing moved), that posterior
is the look's (``relook_*``) conditioned on the touches and free space recorded since. Float32
storage keeps it equal to the episode's own to about 1e-5 in potential units.

:func:`explore_prefix` cuts a ``camera+explore`` episode's arrays to the first look plus its
first ``k`` exploratory touches (their contacts and misses), so ``episode_posterior`` of the
cut gives the estimate after ``k`` touches (scripts/touch_similarity.py).
"""

from __future__ import annotations

import numpy as np
import torch

from torch_gpis.errors import InputDataError
from torch_gpis.gp.gpis import Posterior
from torch_gpis.sim.camera_gp import CameraEstimate, batch_estimates

#: The per-observation arrays of the touches and of the free space, with their tick arrays.
TOUCH_KEYS = ("touch_points", "touch_normals", "touch_pad", "touch_tick", "touch_point_noise",
              "touch_normal_noise")  # fmt: skip
FREE_KEYS = ("free_points", "free_values", "free_point_noise", "free_tick")


def explore_prefix(data: dict, explore: dict, k: int) -> dict:
    """The arrays of the first look plus the first ``k`` exploratory touches.

    Touch ``j`` (of ``Outcome.explore``) began at tick ``explore["ticks"][j]``; exploring ended
    at ``explore["end_tick"]``. The contacts and the free-space points recorded before the
    start of touch ``k`` (before the end of exploring when ``k`` is at least the number of
    touches made) are kept, every later one (later touches, the reach's) is dropped.

    Args:
        data: One episode's arrays (``record_data``).
        explore: The episode's ``explore`` record (with ``ticks`` and ``end_tick``).
        k: Touches to keep, >= 0.

    Returns:
        A shallow copy of ``data`` with the touch and free-space rows cut.
    """
    if not isinstance(k, int) or k < 0:
        raise InputDataError(f"`k` must be an int >= 0, got {k!r}")
    if "ticks" not in explore or "end_tick" not in explore:
        raise InputDataError("`explore` holds no `ticks`/`end_tick` (not a camera+explore "
                             "episode, or recorded before they were kept)")  # fmt: skip
    ticks = list(explore["ticks"])
    cut = ticks[k] if k < len(ticks) else explore["end_tick"]
    out = dict(data)
    for keys, tick in ((TOUCH_KEYS, "touch_tick"), (FREE_KEYS, "free_tick")):
        keep = np.asarray(data[tick]) < cut
        for key in keys:
            out[key] = np.asarray(data[key])[keep]
    # a look that replaced the estimate came after exploring (or a failed attempt): not in it
    for key in ("relook_tick", "relook_touch_start", "relook_free_start"):
        if key in out:
            out[key] = np.array(-1, dtype=np.int32)
    return out


def episode_posterior(data: dict, dtype: torch.dtype = torch.float64) -> Posterior:
    """The episode's GP posterior `(1,)` from its recorded arrays.

    Args:
        data: One episode's arrays (:func:`~torch_gpis.evaluation.episode_data.
            load_episode_data` or a :class:`~torch_gpis.evaluation.GraspDataset` item).
        dtype: Floating dtype of the posterior.

    Returns:
        A batched posterior with one member: query it with points `(1, M, 3)`.
    """
    if int(np.asarray(data.get("cam_points", np.zeros((0, 3)))).shape[0]) == 0:
        raise InputDataError("`data` holds no camera observations (a parametric episode?)")
    # After a look that replaced the estimate, the GP is that look's and the observations
    # recorded since (the rows before it describe a pose the object may have left).
    relooked = int(np.asarray(data.get("relook_tick", -1))) >= 0
    pre = "relook_" if relooked else ""
    touch0 = int(np.asarray(data["relook_touch_start"])) if relooked else 0
    free0 = int(np.asarray(data["relook_free_start"])) if relooked else 0

    def t(key, start=0):
        a = np.asarray(data[key])
        v = torch.as_tensor(a[start:] if start else a)
        return v if v.dtype == torch.bool else v.to(dtype)

    ls, var, c = t(f"{pre}gp_hyper").tolist()
    n = t(f"{pre}cam_points").shape[0]
    kw = {
        "points": t(f"{pre}cam_points"),
        "normals": t(f"{pre}cam_normals"),
        "point_noise": t(f"{pre}cam_point_noise"),
        "normal_noise": t(f"{pre}cam_normal_noise"),
        "mask": torch.ones(n, dtype=torch.bool),
        "normal_mask": t(f"{pre}cam_normal_mask"),
        "values": t(f"{pre}cam_values"),
        "normal_scale": c,
    }
    est = CameraEstimate(kwargs=kw, prior_points=t(f"{pre}gp_prior_points"), length_scale=ls,
                         variance=var, normal_scale=c, center=t(f"{pre}gp_center"),
                         half_extent=torch.zeros(3, dtype=dtype), top=0.0,
                         radius=float(t(f"{pre}gp_radius")), n_points=n)  # fmt: skip
    post = batch_estimates([est])
    scale = torch.tensor([c], dtype=dtype)
    if t("touch_points", touch0).shape[0]:
        noise = {"point_noise": t("touch_point_noise", touch0)[None],
                 "normal_noise": t("touch_normal_noise", touch0)[None]}  # fmt: skip
        post = post.update(t("touch_points", touch0)[None], t("touch_normals", touch0)[None],
                           normal_scale=scale, **noise)  # fmt: skip
    if t("free_points", free0).shape[0]:
        post = post.update(t("free_points", free0)[None], None,
                           values=t("free_values", free0)[None],
                           point_noise=t("free_point_noise", free0)[None],
                           normal_scale=scale)  # fmt: skip
    return post
