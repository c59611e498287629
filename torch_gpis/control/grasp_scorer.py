"""A learned pre-lift grasp check: features of a closed grasp and a small MLP on them.

:func:`grasp_features` turns what the robot knows when its hand has closed (the pad contacts and
pressures, the GP estimate at the contacts, the sensed epsilon, the estimate's hyperparameters)
into a feature vector. The same function serves the training (on recorded episodes, a collated
:class:`~torch_gpis.evaluation.GraspDataset` batch, whose field names the inputs share) and the
episodes' pre-lift check (``EpisodeConfig.scorer``), which builds the inputs live. A
:class:`GraspScorer` maps the features to the probability of a successful lift; its checkpoint
(:meth:`GraspScorer.save`, :func:`load_grasp_scorer`) holds the weights, the input
standardisation, the feature names and the threshold below which the episode reopens the hand
and regrasps. See docs/evaluation.md#a-learned-grasp-scorer.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from functools import lru_cache
from pathlib import Path

import torch
from torch import nn

from torch_gpis.errors import InputDataError

#: Pads per hand (``torch_gpis.sim.tactile.PADS`` order: proximal, distal of three fingers).
N_PADS = 6
#: The inputs of :func:`grasp_features` and their shapes after the batch dimension ``B``.
FEATURE_INPUTS = {
    "lift_mask": (N_PADS,),  # pad in contact (bool)
    "lift_points": (N_PADS, 3),  # pad-model contact points (m, world)
    "lift_normals": (N_PADS, 3),  # pad-model outward normals
    "lift_force": (N_PADS,),  # pad normal force (N)
    "lift_pressure": (N_PADS,),  # pad pressure (Pa)
    "lift_f": (N_PADS,),  # the GP's mean at the contacts (NaN without contact)
    "lift_grad": (N_PADS, 3),  # its gradient there
    "lift_var": (N_PADS,),  # its variance there
    "gp_hyper": (3,),  # length scale (m), variance, slope c (1/m)
    "gp_center": (3,),  # the estimate's centre (m)
    "gp_radius": (),  # its bounding radius (m)
    "epsilon": (),  # sensed Ferrari-Canny epsilon of the contacts
    "touch_observations": (),  # tactile observations the GP holds
}
#: Per-pad features (one column per pad) and per-grasp features, in column order.
PAD_FEATURES = ("contact", "log_pressure", "force", "distance", "grad_normal_cos", "slope_ratio",
                "rel_std", "rel_x", "rel_y", "rel_z")  # fmt: skip
GRASP_FEATURES = ("epsilon", "contacts", "fingers", "touches", "log_length_scale",
                  "log_variance", "log_radius", "centroid_z")  # fmt: skip
#: Checkpoint format version.
FORMAT = 1


def feature_names() -> list[str]:
    """The names of the columns of :func:`grasp_features`, e.g. ``"distance[2]"``."""
    return [f"{k}[{p}]" for k in PAD_FEATURES for p in range(N_PADS)] + list(GRASP_FEATURES)


def grasp_features(inputs: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, list[str]]:
    """Pre-lift features `(B, F)` (float32) of ``B`` closed grasps, and their names.

    Per pad (zero where it has no contact): the contact flag, ``log1p(pressure / 1 kPa)``, the
    force, the GP's distance ``f / c`` and slope ratio ``|grad f| / c`` at the contact, the
    cosine between the GP gradient and the pad normal, the posterior std relative to the prior
    std, and the contact's position relative to the estimate's centre (in radii). Per grasp:
    epsilon, the counts of contacts, fingers in contact and touches, the logs of length scale,
    variance and radius, and the height of the contacts' centroid (in radii).

    Args:
        inputs: The tensors of :data:`FEATURE_INPUTS`, each with a leading batch dimension
            ``B`` (e.g. a collated GraspDataset batch). A batch with ``relook_tick`` (recorded
            data) takes ``relook_gp_*`` instead of ``gp_*`` where it is >= 0: a look that
            replaced the estimate made the GP the lift used.

    Raises:
        InputDataError: A missing input or one of the wrong shape.
    """
    b = {}
    batch = None
    for key, shape in FEATURE_INPUTS.items():
        if key not in inputs:
            raise InputDataError(f"`inputs` lacks {key!r} (needs {sorted(FEATURE_INPUTS)})")
        v = torch.as_tensor(inputs[key])
        if batch is None:
            batch = v.shape[:1]
        if v.dim() != len(shape) + 1 or tuple(v.shape) != (*batch, *shape):
            raise InputDataError(
                f"`inputs[{key!r}]` must have shape (B, {', '.join(map(str, shape))}) with "
                f"B = {batch[0] if batch else '?'}, got {tuple(v.shape)}"
            )
        b[key] = v
    if "relook_tick" in inputs:  # recorded data: the lift's GP is a later look's where one was
        again = torch.as_tensor(inputs["relook_tick"]).reshape(-1) >= 0
        for key in ("gp_hyper", "gp_center", "gp_radius"):
            later = torch.as_tensor(inputs[f"relook_{key}"]).to(b[key].dtype)
            b[key] = torch.where(again.reshape(-1, *[1] * (b[key].dim() - 1)), later, b[key])
    dt = torch.float32 if not b["lift_points"].is_floating_point() else b["lift_points"].dtype
    m = b["lift_mask"].to(dt)
    c = b["gp_hyper"][:, 2:3].to(dt)
    s0 = b["gp_hyper"][:, 1:2].to(dt).sqrt()
    grad = b["lift_grad"].to(dt).nan_to_num(0.0)
    gnorm = grad.norm(dim=-1)
    cos = (grad * b["lift_normals"].to(dt)).sum(-1) / gnorm.clamp_min(1e-9)
    radius = b["gp_radius"].to(dt)
    rel = (b["lift_points"].to(dt) - b["gp_center"].to(dt)[:, None]) / radius[:, None, None]
    pad = {
        "contact": m,
        "log_pressure": torch.log1p(b["lift_pressure"].to(dt) / 1000.0),
        "force": b["lift_force"].to(dt),
        "distance": b["lift_f"].to(dt).nan_to_num(0.0) / c,
        "grad_normal_cos": cos,
        "slope_ratio": gnorm / c,
        "rel_std": b["lift_var"].to(dt).nan_to_num(0.0).clamp_min(0).sqrt() / s0,
        "rel_x": rel[..., 0],
        "rel_y": rel[..., 1],
        "rel_z": rel[..., 2],
    }
    cols = [pad[k] * m for k in PAD_FEATURES]  # zero where the pad has no contact
    n = m.sum(1, keepdim=True)
    centroid = (rel * m[..., None]).sum(1) / n.clamp_min(1)
    glob = {
        "epsilon": b["epsilon"].to(dt).nan_to_num(0.0)[:, None],
        "contacts": n,
        "fingers": m.reshape(-1, 3, 2).amax(-1).sum(1, keepdim=True),
        "touches": b["touch_observations"].to(dt)[:, None],
        "log_length_scale": b["gp_hyper"][:, :1].to(dt).log(),
        "log_variance": b["gp_hyper"][:, 1:2].to(dt).log(),
        "log_radius": radius[:, None].log(),
        "centroid_z": centroid[:, 2:3],
    }
    cols += [glob[k] for k in GRASP_FEATURES]
    return torch.cat(cols, 1).float(), feature_names()


class GraspScorer(nn.Module):
    """Standardised features -> MLP (two hidden layers) -> logit of lift success.

    Args:
        names: Feature names (:func:`grasp_features`); their count is the input width.
        hidden: Hidden layer width.
        mean, std: Standardisation of the features `(F,)` (default 0 and 1).
        threshold: Scores below it fail the pre-lift check.
        ignore: Features the model must not use, as names (``"touches"``, ``"distance[2]"``)
            or per-pad stems (``"distance"``: all six pads); their standardised columns are
            zeroed, so the checkpoint keeps the width and names of :func:`grasp_features`.
            E.g. the counts that grow with every regrasp (``"touches"``), which a model
            trained on episodes' last lifts can learn as a stand-in for the attempt number.

    Raises:
        InputDataError: ``ignore`` names a feature :func:`grasp_features` does not give.
    """

    def __init__(
        self,
        names: list[str],
        hidden: int = 32,
        mean: torch.Tensor | None = None,
        std: torch.Tensor | None = None,
        threshold: float = 0.5,
        ignore: tuple[str, ...] | list[str] = (),
    ) -> None:
        super().__init__()
        n = len(names)
        self.names, self.hidden, self.threshold = list(names), int(hidden), float(threshold)
        self.ignore = [str(k) for k in ignore]
        stems = [k.split("[")[0] for k in self.names]
        unknown = [k for k in self.ignore if k not in self.names and k not in stems]
        if unknown:
            raise InputDataError(f"`ignore`: no features named {unknown} (see feature_names())")
        keep = [float(k not in self.ignore and st not in self.ignore)
                for k, st in zip(self.names, stems, strict=True)]  # fmt: skip
        # not saved in the state dict: rebuilt from the checkpoint's `ignore` list
        self.register_buffer("keep", torch.tensor(keep), persistent=False)
        self.register_buffer("mean", torch.zeros(n) if mean is None else mean.float().clone())
        self.register_buffer("std", torch.ones(n) if std is None else std.float().clone())
        self.net = nn.Sequential(
            nn.Linear(n, hidden), nn.ReLU(), nn.Dropout(0.2),
            nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1),
        )  # fmt: skip

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Logits `(B,)` of features `(B, F)`."""
        return self.net((x - self.mean) / self.std * self.keep).squeeze(-1)

    @torch.no_grad()
    def score(self, inputs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Success probabilities `(B,)` of the grasps ``inputs`` (see :func:`grasp_features`)."""
        x, names = grasp_features(inputs)
        if names != self.names:
            raise InputDataError("the checkpoint's features differ from grasp_features'")
        return torch.sigmoid(self(x.to(self.mean)))

    def save(self, path: str | os.PathLike, **meta) -> None:
        """Write the checkpoint (plus JSON-ready ``meta``, e.g. the held-out AUCs)."""
        torch.save({"format": FORMAT, "state_dict": self.state_dict(), "features": self.names,
                    "hidden": self.hidden, "threshold": self.threshold, "ignore": self.ignore,
                    "meta": meta},
                   path)  # fmt: skip


def load_grasp_scorer(path: str | os.PathLike) -> GraspScorer:
    """The :class:`GraspScorer` of a checkpoint, in eval mode.

    Raises:
        InputDataError: No such file, not a scorer checkpoint, or features other than
            :func:`grasp_features` gives.
    """
    p = Path(path)
    if not p.is_file():
        raise InputDataError(f"`scorer`: no checkpoint at {str(p)!r}")
    return _load(str(p.resolve()), p.stat().st_mtime_ns)


@lru_cache(maxsize=4)
def _load(path: str, mtime: int) -> GraspScorer:  # one load per file version and process
    try:
        ck = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the same user error
        raise InputDataError(f"`scorer`: {path!r} is not a checkpoint ({exc})") from None
    if not isinstance(ck, dict) or ck.get("format") != FORMAT or "state_dict" not in ck:
        raise InputDataError(f"`scorer`: {path!r} is not a grasp scorer checkpoint")
    expected = feature_names()
    if ck["features"] != expected:
        raise InputDataError(
            f"`scorer`: {path!r} was trained on other features ({len(ck['features'])}, "
            f"grasp_features gives {len(expected)}); train it again"
        )
    model = GraspScorer(ck["features"], ck["hidden"], threshold=ck["threshold"],
                        ignore=ck.get("ignore", ()))  # fmt: skip
    model.load_state_dict(ck["state_dict"])
    return model.eval()
