"""Success of the same episodes with and without ``--scorer``, and the scorer's AUC on them.

The two ``torch-gpis evaluate`` folders hold the same objects, placements and seeds (the same
``--base-seed``), one run without and one with ``--scorer``; episodes are paired by object,
position, yaw, shape source and seed (the episode ids differ: the scorer is in ``extra``), and
only pairs present in both count (an unfinished run compares its finished part). Printed: the
success rates, the paired counts, the difference with a paired bootstrap interval, how often
the scorer sent the hand back, and, when the run without the scorer has ``--record-data``, the
checkpoint's ROC-AUC on the paired episodes' lifts beside epsilon's (objects the scorer never
saw, if it was trained without them): on each episode's last lift and, where it was recorded,
on every attempt's lift (the grasps a pre-lift check judges)::

    python scripts/compare_scorer.py results/without results/with --scorer scorer.pt
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train_grasp_scorer import every_lift, last_lifts, roc_auc  # noqa: E402

from torch_gpis.control.grasp_scorer import load_grasp_scorer  # noqa: E402
from torch_gpis.evaluation import GraspDataset, collate_episodes, load_episodes  # noqa: E402


def key(r: dict) -> tuple:
    return (r["object"], tuple(round(v, 9) for v in r["position"]), round(r["yaw"], 9),
            r["shape_source"], r["seed"])  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("without", type=Path)
    p.add_argument("with_", type=Path, metavar="with")
    p.add_argument("--scorer", type=Path, default=None, help="checkpoint for the AUC")
    p.add_argument("--bootstrap", type=int, default=5000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(1)
    a = {key(r): r for r in load_episodes(args.without)}
    b = {key(r): r for r in load_episodes(args.with_)}
    both = sorted(set(a) & set(b))
    if not both:
        raise SystemExit("no episode is in both runs")
    sa = np.array([bool(a[k]["success"]) for k in both])
    sb = np.array([bool(b[k]["success"]) for k in both])
    objects = sorted({k[0] for k in both})
    print(
        f"{len(both)} paired episodes ({len(objects)} objects; {len(a)} and {len(b)} in the runs)"
    )
    print(f"success without the scorer: {sa.sum()} / {len(both)} = {sa.mean():.1%}")
    print(f"success with the scorer:    {sb.sum()} / {len(both)} = {sb.mean():.1%}")
    print(f"both {int((sa & sb).sum())}, only without {int((sa & ~sb).sum())}, "
          f"only with {int((~sa & sb).sum())}, neither {int((~sa & ~sb).sum())}")  # fmt: skip
    rng = np.random.default_rng(args.seed)
    idx = rng.integers(0, len(both), (args.bootstrap, len(both)))
    diffs = sb[idx].mean(1) - sa[idx].mean(1)
    lo, hi = np.percentile(diffs, [2.5, 97.5])
    print(f"difference {100 * (sb.mean() - sa.mean()):+.1f} points "
          f"[95 % paired bootstrap {100 * lo:+.1f}, {100 * hi:+.1f}]")  # fmt: skip
    rejected = [sum(str(t.get("reason")).startswith("low grasp score")
                    for t in b[k].get("grasp_attempts", [])) for k in both]  # fmt: skip
    print(f"grasps the scorer sent back: {sum(rejected)} in {sum(r > 0 for r in rejected)} "
          f"episodes")  # fmt: skip
    if args.scorer is None:
        return
    ds = GraspDataset(args.without)
    paired = set(both)  # the run without may hold more episodes (e.g. the scorer's training)
    lifted = [i for i in range(len(ds)) if ds.records[i].get("epsilon") is not None]
    keep = [i for i in lifted if key(ds.records[i]) in paired]
    model = load_grasp_scorer(args.scorer)
    batch = collate_episodes([ds[i] for i in keep])  # read once for every table row below
    records, objects = [ds.records[i] for i in keep], [ds.objects[i] for i in keep]
    sets = [("last lift of each episode", last_lifts)]
    if "lifts_mask" in batch:  # recorded with every attempt's lift
        sets.append(("every lift of every attempt", every_lift))
    print("\nROC-AUC on the run without the scorer (lifts, held of them: scorer, epsilon)")
    for what, examples in sets:
        for pressed_only in (False, True):
            x, names, y, eps, _ = examples(batch, records, objects, pressed_only)
            if names != model.names:
                raise SystemExit("the checkpoint's features differ from grasp_features'")
            with torch.no_grad():
                score = torch.sigmoid(model(x)).numpy()
            y = y.numpy().astype(bool)
            low = score < model.threshold
            label = what + (", closing pressed a finger" if pressed_only else "")
            print(f"{label:56s} {len(y):4d} {int(y.sum()):4d}: {roc_auc(score, y):.3f} "
                  f"{roc_auc(eps, y):.3f}; below {model.threshold:g}: {low.sum()} (held there "
                  f"{y[low].mean():.1%}, above {y[~low].mean():.1%})")  # fmt: skip


if __name__ == "__main__":
    main()
