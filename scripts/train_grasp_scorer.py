"""Train a small grasp scorer on recorded episodes; ROC-AUC on held-out objects against epsilon.

The scorer (:mod:`torch_gpis.control.grasp_scorer`) predicts lift success from what the robot
knew before lifting: the GP estimate's features at the pad contacts at lift-off (distance
``f / c``, gradient-normal agreement, posterior std, position relative to the estimated
centre), the pad pressures and forces, the sensed epsilon quality, the touch count and the
GP's hyperparameters; the episodes' pre-lift check (``--scorer``) computes the same features
with the same function. Only episodes that reached the lift are used (the others never face
the pre-lift check): by default each one's last lift, labelled by the episode's success; with
``--every-lift`` every lift of every attempt (``lifts_*``), labelled by whether it held.

Evaluation never shares an object between training and test: ``--folds`` folds by object give
out-of-fold scores for every episode (ROC-AUC of the MLP beside epsilon alone, with a bootstrap
interval of the difference), and one 80/20 split by object gives a second held-out AUC. The
saved checkpoint is then trained on every episode given. Data: ``torch-gpis evaluate
--record-data`` folders (the GraspDataset of docs/evaluation.md), e.g.::

    torch-gpis evaluate --objects random_urdfs:000-149 --placements 1 \\
        --shape-source camera+touch --record-data --out results/dev
    python scripts/train_grasp_scorer.py results/dev results/paper --out scorer.pt
    torch-gpis evaluate --objects random_urdfs:150-299 --placements 1 \\
        --shape-source camera+touch --scorer scorer.pt --out results/scored
"""

from __future__ import annotations

import argparse
import math

import numpy as np
import torch
from torch import nn

from torch_gpis.control.grasp_scorer import GraspScorer, grasp_features
from torch_gpis.evaluation import GraspDataset, collate_episodes, flatten_lifts, split_by_object
from torch_gpis.sim.objects import resolve_objects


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


def train(x: torch.Tensor, y: torch.Tensor, names: list[str], args) -> GraspScorer:
    torch.manual_seed(args.seed)
    mean, std = x.mean(0), x.std(0).clamp_min(1e-6)
    model = GraspScorer(names, args.hidden, mean, std, threshold=args.threshold,
                        ignore=args.ignore_features)  # fmt: skip
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    pos = y.float().mean().clamp(1e-3, 1 - 1e-3)
    loss_fn = nn.BCEWithLogitsLoss(pos_weight=(1 - pos) / pos)
    model.train()
    for _ in range(args.epochs):
        opt.zero_grad()
        loss_fn(model(x), y.float()).backward()
        opt.step()
    return model.eval()


def predict(model: GraspScorer, x: torch.Tensor) -> np.ndarray:
    with torch.no_grad():
        return torch.sigmoid(model(x)).numpy()


def pressed(record: dict, attempt: int | None = None) -> bool:
    """The lifted attempt's closing pressed a finger (else the check already sends it back).

    ``attempt``: the attempt's number (1 is the first); None: the episode's last attempt.
    """
    attempts = record.get("grasp_attempts")
    if not attempts:  # a record from before regrasps: one closing
        return not record.get("closing_timed_out", True)
    return attempts[-1 if attempt is None else attempt - 1].get("pressed", 0) > 0


def last_lifts(batch: dict, records: list[dict], objects: list[str], pressed_only: bool):
    """Features, labels, epsilons and objects of each collated episode's last lift."""
    x, names = grasp_features(batch)
    rows = [pressed(r) for r in records] if pressed_only else [True] * len(records)
    keep = torch.tensor(rows, dtype=torch.bool)
    kept = [o for o, r in zip(objects, rows, strict=True) if r]
    return x[keep], names, batch["success"][keep], batch["epsilon"][keep].numpy(), kept


def every_lift(batch: dict, records: list[dict], objects: list[str], pressed_only: bool):
    """Features, labels (the lift held), epsilons and objects of every recorded lift."""
    lifts = flatten_lifts(batch)
    episode = lifts["episode"].tolist()
    rows = [pressed(records[e], int(a)) if pressed_only else True
            for e, a in zip(episode, lifts["attempt"], strict=True)]  # fmt: skip
    keep = torch.tensor(rows, dtype=torch.bool)
    lifts = {k: v[keep] for k, v in lifts.items()}
    x, names = grasp_features(lifts)
    kept = [objects[e] for e, r in zip(episode, rows, strict=True) if r]
    return x, names, lifts["held"], lifts["epsilon"].numpy(), kept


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
    p.add_argument(
        "--exclude-objects", default=None, metavar="OBJECTS",
        help="leave these objects' episodes out (the evaluate --objects syntax, e.g. "
        "random_urdfs:150-299 to keep them unseen for a later evaluation)",
    )  # fmt: skip
    p.add_argument(
        "--pressed-only", action="store_true",
        help="only lifts whose closing pressed a finger: the grasps the pre-lift check judges "
        "(a closing that pressed nothing regrasps anyway, unless it was the last attempt)",
    )  # fmt: skip
    p.add_argument(
        "--every-lift", action="store_true",
        help="one example per lift of every attempt (recorded as lifts_*), labelled by whether "
        "that lift held, instead of one per episode (its last lift and the episode's success): "
        "the lifts a pre-lift check judges, lost lifts that a later attempt made good included",
    )  # fmt: skip
    p.add_argument(
        "--threshold", type=float, default=0.5,
        help="the episodes regrasp below this score (0.5 of the class-balanced model: a grasp "
        "worse than the training set's average lift)",
    )  # fmt: skip
    p.add_argument(
        "--ignore-features", default="", metavar="NAMES",
        help="comma-separated features the scorer must not use, names or per-pad stems (e.g. "
        "touches,contacts: counts that grow with every regrasp and so stand for the attempt "
        "number in last-lift labels)",
    )  # fmt: skip
    args = p.parse_args()
    args.ignore_features = [k for k in args.ignore_features.split(",") if k]
    torch.set_num_threads(1)

    ds = GraspDataset(args.folders)
    excluded = set(resolve_objects(args.exclude_objects)) if args.exclude_objects else set()
    reached = [i for i in range(len(ds)) if ds.records[i].get("epsilon") is not None]
    keep = [i for i in reached if ds.objects[i] not in excluded]
    batch = collate_episodes([ds[i] for i in keep])
    x, names, y, eps, objects = (every_lift if args.every_lift else last_lifts)(
        batch, [ds.records[i] for i in keep], [ds.objects[i] for i in keep], args.pressed_only
    )
    objects = np.array(objects)
    what = "lifts" if args.every_lift else "episodes"
    ignored = f" ({', '.join(args.ignore_features)} ignored)" if args.ignore_features else ""
    print(f"{len(ds)} episodes, {len(keep)} reached the lift; {len(y)} {what} kept "
          f"({int(y.sum())} held), {len(set(objects))} objects, {x.shape[1]} features"
          f"{ignored}")  # fmt: skip
    if not torch.isfinite(x).all():
        bad = [names[j] for j in torch.nonzero(~torch.isfinite(x).all(0)).flatten().tolist()]
        raise SystemExit(f"non-finite features: {bad}")

    sub = range(len(y))  # the examples (split_by_object needs only their count and objects)
    folds = split_by_object(sub, (1 / args.folds,) * args.folds, args.seed, list(objects))
    oof = np.full(len(y), np.nan)
    for part in folds:
        test = np.array(part.indices)
        train_idx = np.setdiff1d(np.arange(len(y)), test)
        model = train(x[train_idx], y[train_idx], names, args)
        oof[test] = predict(model, x[test])
    yl = y.numpy().astype(bool)
    auc_m, auc_e = roc_auc(oof, yl), roc_auc(eps, yl)
    rng = np.random.default_rng(args.seed)
    diffs = []
    for _ in range(args.bootstrap):
        k = rng.integers(0, len(y), len(y))
        diffs.append(roc_auc(oof[k], yl[k]) - roc_auc(eps[k], yl[k]))
    lo, hi = np.nanpercentile(diffs, [2.5, 97.5])

    tr, te = split_by_object(sub, (0.8, 0.2), args.seed, list(objects))
    tr_i, te_i = np.array(tr.indices), np.array(te.indices)
    model = train(x[tr_i], y[tr_i], names, args)
    split_m = roc_auc(predict(model, x[te_i]), yl[te_i])
    split_e = roc_auc(eps[te_i], yl[te_i])

    print(f"\nROC-AUC of lift success on held-out objects ({len(y)} {what})")
    print(f"{'':28s} {'scorer':>8s} {'epsilon':>8s}")
    print(f"{f'{args.folds}-fold by object (all)':28s} {auc_m:8.3f} {auc_e:8.3f}"
          f"   difference {auc_m - auc_e:+.3f} [95 % bootstrap {lo:+.3f}, {hi:+.3f}]")  # fmt: skip
    held = int(yl[te_i].sum())  # a split with a handful of failures gives a noisy AUC
    print(f"{f'80/20 split ({len(te_i)} test eps)':28s} {split_m:8.3f} {split_e:8.3f}"
          f"   ({held} held, {len(te_i) - held} failed)")  # fmt: skip
    # the threshold: a grasp sent back is worth it only where those below it rarely held
    print(f"\nout-of-fold scores below a threshold ({yl.mean():.1%} of all held)")
    for t in (0.1, 0.2, 0.3, 0.4, 0.5):
        low = oof < t
        rate = f"{yl[low].mean():.1%}" if low.any() else "-"
        print(f"  below {t:.1f}: {int(low.sum()):4d} {what}, held there {rate}")
    # the checkpoint: trained on every episode given (the AUCs above estimate it on new objects)
    model = train(x, y, names, args)
    model.save(
        args.out,
        auc={"cv_scorer": auc_m, "cv_epsilon": auc_e, "split_scorer": split_m,
             "split_epsilon": split_e},
        objects=sorted(map(str, set(objects))), examples=len(y), every_lift=args.every_lift,
        folders=[str(f) for f in args.folders], ignore=args.ignore_features,
    )  # fmt: skip
    if math.isnan(split_m):
        print("(the test split has one class only: its AUC is undefined)")
    print(f"checkpoint: {args.out}")


if __name__ == "__main__":
    main()
