"""Train a small grasp scorer on recorded episodes; ROC-AUC on held-out objects against epsilon.

The scorer predicts lift success from what the robot knew before lifting: the GP estimate's
features at the pad contacts at lift-off (distance ``f / c``, gradient-normal agreement,
posterior std, position relative to the estimated centre), the pad pressures and forces, the
sensed epsilon quality, the joints at the start of closing and the GP's hyperparameters. Only
episodes that reached the lift are used (the others never face the pre-lift check).

Evaluation never shares an object between training and test: ``--folds`` folds by object give
out-of-fold scores for every episode (ROC-AUC of the MLP beside epsilon alone, with a bootstrap
interval of the difference), and one 80/20 split by object trains the saved checkpoint and
reports its own held-out AUC. Data: ``torch-gpis evaluate --record-data`` folders (the
GraspDataset of docs/evaluation.md), e.g.::

    torch-gpis evaluate --objects random_urdfs:000-299 --placements 1 \\
        --shape-source camera+touch --record-data --out results/dev
    python scripts/train_grasp_scorer.py results/dev results/paper --out scorer.pt
"""

from __future__ import annotations

import argparse
import math

import numpy as np
import torch
from torch import nn

from torch_gpis.evaluation import GraspDataset, collate_episodes, split_by_object


def grasp_features(b: dict) -> tuple[torch.Tensor, list[str]]:
    """Pre-lift features `(B, F)` of a collated batch and their names."""
    m = b["lift_mask"].float()  # (B, 6)
    c = b["gp_hyper"][:, 2:3]
    s0 = b["gp_hyper"][:, 1:2].sqrt()
    grad = b["lift_grad"].nan_to_num(0.0)
    gnorm = grad.norm(dim=-1)
    cos = (grad * b["lift_normals"]).sum(-1) / gnorm.clamp_min(1e-9)
    rel = (b["lift_points"] - b["gp_center"][:, None]) / b["gp_radius"][:, None, None]
    pad = {
        "contact": m,
        "log_pressure": torch.log1p(b["lift_pressure"] / 1000.0),
        "force": b["lift_force"],
        "distance": b["lift_f"].nan_to_num(0.0) / c,
        "grad_normal_cos": cos,
        "slope_ratio": gnorm / c,
        "rel_std": b["lift_var"].nan_to_num(0.0).clamp_min(0).sqrt() / s0,
        "rel_x": rel[..., 0],
        "rel_y": rel[..., 1],
        "rel_z": rel[..., 2],
    }
    cols, names = [], []
    for k, v in pad.items():
        cols.append(v * m)  # zero where the pad has no contact
        names += [f"{k}[{p}]" for p in range(v.shape[1])]
    n = m.sum(1, keepdim=True)
    centroid = (rel * m[..., None]).sum(1) / n.clamp_min(1)
    glob = {
        "epsilon": b["epsilon"][:, None],
        "contacts": n,
        "fingers": m.reshape(-1, 3, 2).amax(-1).sum(1, keepdim=True),
        "touches": b["touch_mask"].float().sum(1, keepdim=True),
        "log_length_scale": b["gp_hyper"][:, :1].log(),
        "log_variance": b["gp_hyper"][:, 1:2].log(),
        "log_radius": b["gp_radius"][:, None].log(),
        "centroid_z": centroid[:, 2:3],
    }
    for k, v in glob.items():
        cols.append(v)
        names.append(k)
    cols.append(b["q_close"])
    names += [f"q_close[{j}]" for j in range(b["q_close"].shape[1])]
    return torch.cat(cols, 1).float(), names


def roc_auc(score: np.ndarray, label: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney, ties count half)."""
    pos, neg = score[label], score[~label]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    order = np.argsort(np.concatenate([pos, neg]), kind="mergesort")
    allv = np.concatenate([pos, neg])[order]
    ranks = np.empty(len(allv))
    i = 0
    while i < len(allv):  # average ranks of ties
        j = i
        while j + 1 < len(allv) and allv[j + 1] == allv[i]:
            j += 1
        ranks[i : j + 1] = (i + j) / 2 + 1
        i = j + 1
    r = np.empty(len(allv))
    r[order] = ranks
    return float((r[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


class Scorer(nn.Module):
    """Standardised features -> MLP -> logit of lift success."""

    def __init__(self, n_features: int, hidden: int, mean: torch.Tensor, std: torch.Tensor):
        super().__init__()
        self.register_buffer("mean", mean)
        self.register_buffer("std", std)
        self.net = nn.Sequential(
            nn.Linear(n_features, hidden), nn.ReLU(), nn.Dropout(0.2),
            nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1),
        )  # fmt: skip

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net((x - self.mean) / self.std).squeeze(-1)


def load_scorer(path: str) -> Scorer:
    """The checkpoint's model (score a collated batch with ``sigmoid(model(features))``)."""
    ck = torch.load(path, weights_only=True)
    n = len(ck["features"])
    model = Scorer(n, ck["hidden"], torch.zeros(n), torch.ones(n))
    model.load_state_dict(ck["state_dict"])
    return model.eval()


def train(x: torch.Tensor, y: torch.Tensor, args) -> Scorer:
    torch.manual_seed(args.seed)
    mean, std = x.mean(0), x.std(0).clamp_min(1e-6)
    model = Scorer(x.shape[1], args.hidden, mean, std)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    pos = y.float().mean().clamp(1e-3, 1 - 1e-3)
    loss_fn = nn.BCEWithLogitsLoss(pos_weight=(1 - pos) / pos)
    model.train()
    for _ in range(args.epochs):
        opt.zero_grad()
        loss_fn(model(x), y.float()).backward()
        opt.step()
    return model.eval()


def predict(model: Scorer, x: torch.Tensor) -> np.ndarray:
    with torch.no_grad():
        return torch.sigmoid(model(x)).numpy()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("folders", nargs="+", help="evaluate --record-data output folders")
    p.add_argument("--out", default="grasp_scorer.pt", help="checkpoint path")
    p.add_argument("--folds", type=int, default=5)
    p.add_argument("--epochs", type=int, default=400)
    p.add_argument("--hidden", type=int, default=32)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--weight-decay", type=float, default=1e-2)
    p.add_argument("--bootstrap", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(1)

    ds = GraspDataset(args.folders)
    keep = [i for i in range(len(ds)) if ds.records[i].get("epsilon") is not None]
    batch = collate_episodes([ds[i] for i in keep])
    x, names = grasp_features(batch)
    y = batch["success"]
    eps = batch["epsilon"].numpy()
    objects = np.array([ds.objects[i] for i in keep])
    print(f"{len(ds)} episodes, {len(keep)} reached the lift ({int(y.sum())} lifted), "
          f"{len(set(objects))} objects, {x.shape[1]} features")  # fmt: skip
    if not torch.isfinite(x).all():
        bad = [names[j] for j in torch.nonzero(~torch.isfinite(x).all(0)).flatten().tolist()]
        raise SystemExit(f"non-finite features: {bad}")

    sub = torch.utils.data.Subset(ds, keep)
    folds = split_by_object(sub, (1 / args.folds,) * args.folds, args.seed, list(objects))
    oof = np.full(len(keep), np.nan)
    for part in folds:
        test = np.array(part.indices)
        train_idx = np.setdiff1d(np.arange(len(keep)), test)
        model = train(x[train_idx], y[train_idx], args)
        oof[test] = predict(model, x[test])
    yl = y.numpy().astype(bool)
    auc_m, auc_e = roc_auc(oof, yl), roc_auc(eps, yl)
    rng = np.random.default_rng(args.seed)
    diffs = []
    for _ in range(args.bootstrap):
        k = rng.integers(0, len(keep), len(keep))
        diffs.append(roc_auc(oof[k], yl[k]) - roc_auc(eps[k], yl[k]))
    lo, hi = np.nanpercentile(diffs, [2.5, 97.5])

    tr, te = split_by_object(sub, (0.8, 0.2), args.seed, list(objects))
    tr_i, te_i = np.array(tr.indices), np.array(te.indices)
    model = train(x[tr_i], y[tr_i], args)
    split_m = roc_auc(predict(model, x[te_i]), yl[te_i])
    split_e = roc_auc(eps[te_i], yl[te_i])

    print(f"\nROC-AUC of lift success on held-out objects ({len(keep)} episodes)")
    print(f"{'':28s} {'scorer':>8s} {'epsilon':>8s}")
    print(f"{f'{args.folds}-fold by object (all)':28s} {auc_m:8.3f} {auc_e:8.3f}"
          f"   difference {auc_m - auc_e:+.3f} [95 % bootstrap {lo:+.3f}, {hi:+.3f}]")  # fmt: skip
    print(f"{f'80/20 split ({len(te_i)} test eps)':28s} {split_m:8.3f} {split_e:8.3f}")
    torch.save(
        {"state_dict": model.state_dict(), "features": names, "hidden": args.hidden,
         "train_objects": sorted(map(str, set(objects[tr_i]))),
         "test_objects": sorted(map(str, set(objects[te_i]))),
         "auc": {"cv_scorer": auc_m, "cv_epsilon": auc_e, "split_scorer": split_m,
                 "split_epsilon": split_e},
         "folders": [str(f) for f in args.folders]},
        args.out,
    )  # fmt: skip
    if math.isnan(split_m):
        print("(the test split has one class only: its AUC is undefined)")
    print(f"checkpoint: {args.out}")


if __name__ == "__main__":
    main()
