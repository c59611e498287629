"""Acceptance run of the PyBullet grasp-and-lift episodes, with wall times at B = 1 and B = 8.

The paper's three objects (box, can, ball) at five reachable positions each (15 episodes) per
shape source, run as batches of 8 and 7 environments (one batched controller call per tick).
One more episode (the first) runs alone to time B = 1. Results are appended to
``--out/episodes.jsonl`` as each batch finishes, and a table is printed at the end.

    python scripts/bench_grasp.py --sources parametric camera+touch --out results/bench_grasp

``--device`` is the episodes' torch device, as ``torch-gpis grasp --device`` (``cpu`` or
``cuda``; PyBullet stays on the CPU): checked with the command's device type, printed in the
header and written to ``summary.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from torch_gpis.control.robot import Robot
from torch_gpis.experiments._args import device as device_arg
from torch_gpis.experiments.grasp import check_device
from torch_gpis.sim.episode import EpisodeConfig, run_episodes
from torch_gpis.sim.scene import ObjectSpec

# Five positions spread over the reachable region x in [0.45, 0.65], |y| <= 0.15.
POSITIONS = [(0.55, 0.0), (0.47, 0.12), (0.47, -0.12), (0.63, 0.12), (0.63, -0.12)]
YAW = {"box": 0.3, "cylinder": 0.0, "ball": 0.0}


def episodes(positions: int = len(POSITIONS)) -> list[ObjectSpec]:
    """Every object at the first ``positions`` of :data:`POSITIONS`."""
    return [ObjectSpec(k, position=p, yaw=YAW[k]) for k in YAW for p in POSITIONS[:positions]]


def run_batch(specs, source, seed, robot, **settings):
    t0 = time.perf_counter()
    cfg = EpisodeConfig(shape_source=source, seed=seed, **settings)
    res = run_episodes(specs, cfg, robot=robot)
    return res, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sources", nargs="+", default=["parametric", "camera+touch"])
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("results/bench_grasp"))
    ap.add_argument("--gp-standoff", type=float, default=None, help="override (metres)")
    ap.add_argument(
        "--device",
        type=device_arg,
        default=torch.device("cpu"),
        help="torch device of the episodes (default cpu; cuda; PyBullet stays on the cpu)",
    )
    ap.add_argument(
        "--positions", type=int, default=len(POSITIONS), help="first N positions per object"
    )
    args = ap.parse_args()
    check_device(ap, args)  # as torch-gpis grasp
    if not 1 <= args.positions <= len(POSITIONS):
        ap.error(f"argument --positions: must be in 1..{len(POSITIONS)}, got {args.positions}")
    print(f"device {args.device} (shape estimate, kinematics, controller; PyBullet on cpu)",
          flush=True)  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    log = (args.out / "episodes.jsonl").open("a")
    robot = Robot()
    specs = episodes(args.positions)
    settings = {} if args.gp_standoff is None else {"gp_standoff": args.gp_standoff}
    settings["device"] = str(args.device)
    table = []
    for source in args.sources:
        # B = 1 timing: the first episode alone.
        res1, wall1 = run_batch(specs[:1], source, args.seed, robot, **settings)
        tick1 = float(np.mean(res1.tick_wall))
        outcomes, walls, ticks8 = [], [], []
        for i in range(0, len(specs), args.batch):
            chunk = specs[i : i + args.batch]
            res, wall = run_batch(chunk, source, args.seed, robot, **settings)
            for o in res.outcomes:
                row = {"source": source, "batch": len(chunk), "batch_wall": wall, **asdict(o)}
                log.write(json.dumps(row) + "\n")
                log.flush()
                ok = "ok  " if o.success else "FAIL"
                print(f"{source:>13} {ok} {o.object:>8} {o.position} {o.reason or ''}", flush=True)
            outcomes += res.outcomes
            walls.append((len(chunk), wall))
            if len(chunk) == args.batch:
                ticks8.append(float(np.mean(res.tick_wall)))
        n_ok = sum(o.success for o in outcomes)
        per_kind = {k: sum(o.success for o in outcomes if o.object == k) for k in YAW}
        b8 = [w for n, w in walls if n == args.batch]
        table.append(
            {
                "source": source,
                "device": str(args.device),
                "success": f"{n_ok}/{len(outcomes)}",
                "per_object": per_kind,
                "episode_wall_B1_s": wall1,
                "tick_wall_B1_ms": 1000 * tick1,
                "episode_wall_B8_s_per_episode": (b8[0] / args.batch) if b8 else None,
                "tick_wall_B8_ms": 1000 * ticks8[0] if ticks8 else None,
                "total_wall_s": sum(w for _, w in walls),
            }
        )
        (args.out / "summary.json").write_text(json.dumps(table, indent=2))
    print()
    print(f"{'source':>13} {'success':>8} {'box/can/ball':>13} {'ep B=1 s':>9} {'tick B=1 ms':>11} "
          f"{'ep B=8 s/ep':>11} {'tick B=8 ms':>11}")  # fmt: skip
    for r in table:
        po = "/".join(str(v) for v in r["per_object"].values())
        b8e = r["episode_wall_B8_s_per_episode"]
        b8t = r["tick_wall_B8_ms"]
        print(f"{r['source']:>13} {r['success']:>8} {po:>13} {r['episode_wall_B1_s']:9.1f} "
              f"{r['tick_wall_B1_ms']:11.1f} {b8e if b8e is None else round(b8e, 1)!s:>11} "
              f"{b8t if b8t is None else round(b8t, 1)!s:>11}")  # fmt: skip


if __name__ == "__main__":
    main()
