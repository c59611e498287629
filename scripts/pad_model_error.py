"""The pad model's error: its contacts against PyBullet's exact contacts, in real episodes.

Every tactile observation a GP episode makes comes from the pad model
(:mod:`torch_gpis.sim.tactile`: the centroid of the cells felt, the pad's normal). The reading
also keeps PyBullet's force-weighted contact point and normal as a diagnostic; this script runs
``camera+explore`` episodes (one placement per object, drawn as ``torch-gpis evaluate
--placements 1 --base-seed S`` draws it) and compares the two for every contact that entered
the GP, by phase (explore, reach, guarded move, close):

* location error ``|p - p_exact|`` and its part along the exact normal (what a value
  observation ``f(p) = 0`` is wrong by on a flat surface), in mm, against ``PAD_POINT_STD``;
* normal error: the RMS per component of ``n - n_exact`` (what ``PAD_NORMAL_STD`` states) and
  the median angle;
* where along the pad the exact contacts are (share past the pad's tip end).

Writes ``--out`` (JSON: one row per contact, in the pad's link frame too) and prints the table.
Example (the measurement docs/episodes.md reports)::

    python scripts/pad_model_error.py --objects random_urdfs:000-019 --base-seed 21
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from torch_gpis.control.robot import PADS
from torch_gpis.sim import episode as ep
from torch_gpis.sim.tactile import PAD_NORMAL_STD, PAD_POINT_STD, pad_geometry

PHASES = {ep.EXPLORE: "explore", ep.REACH: "reach", ep.GUARD: "guard", ep.CLOSE: "close"}


class _Logged(ep.GraspEpisodes):
    """Episodes that log each new GP contact with the reading's exact diagnostic beside it."""

    log: list[dict]
    pad_lengths: list[float]

    def _collect_touches(self, readings, alive):
        new = super()._collect_touches(readings, alive)
        for i, b in enumerate(alive):
            rd, env = readings[i], self.envs[b]
            if new[i] and not self.pad_lengths:  # the same hand in every scene: read once
                self.pad_lengths = [length for length, _ in pad_geometry(env.scene)]
            for p, _ in new[i]:
                felt = rd.mask[0].tolist()
                k = next(k for k in range(len(felt))
                         if felt[k] and np.allclose(rd.points[0, k].numpy(), p))  # fmt: skip
                origin, rot = env.scene.link_frame(PADS[k])
                exact = rd.contact_points[0, k].numpy()
                local = (exact - origin) @ rot
                half = self.pad_lengths[k] / 2
                self.log.append({
                    "phase": PHASES.get(env.phase, str(env.phase)), "pad": k,
                    "point": p.tolist(), "normal": rd.normals[0, k].tolist(),
                    "exact_point": exact.tolist(),
                    "exact_normal": rd.contact_normals[0, k].tolist(),
                    "exact_local": local.tolist(),
                    "past_tip": bool(local[0] < -half),  # the pad's -x end is its tip end
                })  # fmt: skip
        return new


def summarise(rows: list[dict]) -> list[dict]:
    """Per phase (and all): counts, location and normal error statistics."""
    out = []
    for phase in ["all", *PHASES.values()]:
        s = [r for r in rows if phase in ("all", r["phase"])]
        if not s:
            continue
        p, e = np.array([r["point"] for r in s]), np.array([r["exact_point"] for r in s])
        n, en = np.array([r["normal"] for r in s]), np.array([r["exact_normal"] for r in s])
        d = p - e
        along = (d * en).sum(1)
        cos = np.clip((n * en).sum(1), -1, 1)
        past = np.array([r["past_tip"] for r in s])
        dist = np.linalg.norm(d, axis=1) * 1e3
        out.append({
            "phase": phase, "n": len(s),
            "location_mm_p50_p90": np.percentile(dist, [50, 90]).tolist(),
            "along_normal_mm_p10_p50_p90": np.percentile(along * 1e3, [10, 50, 90]).tolist(),
            "along_normal_rms_mm": float(np.sqrt((along**2).mean()) * 1e3),
            "normal_rms_per_component": float(np.sqrt(((n - en) ** 2).mean())),
            "normal_median_angle_deg": float(np.degrees(np.arccos(np.median(cos)))),
            "past_pad_tip": float(past.mean()),
        })  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    from torch_gpis.evaluation import make_specs
    from torch_gpis.sim.objects import resolve_objects
    from torch_gpis.sim.scene import REACHABLE_X, REACHABLE_Y, ObjectSpec

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--objects", default="random_urdfs:000-019")
    p.add_argument("--base-seed", type=int, default=21)
    p.add_argument("--touches", type=int, default=4)
    p.add_argument("--explore-pad-filter", choices=("after", "before"), default="before")
    p.add_argument("--out", default="pad_model_error.json")
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    specs = make_specs(resolve_objects(args.objects), 1, ["camera+explore"], 1,
                       (REACHABLE_X, REACHABLE_Y), base_seed=args.base_seed)  # fmt: skip
    cfg = ep.EpisodeConfig(shape_source="camera+explore", touches=args.touches,
                           explore_pad_filter=args.explore_pad_filter,
                           record_trajectory=False)  # fmt: skip
    rows: list[dict] = []
    for s in specs:
        run = _Logged([ObjectSpec(s.object, position=s.position, yaw=s.yaw)], cfg, seeds=[s.seed])
        run.log, run.pad_lengths = [], []
        run.run()
        rows += [{"object": s.object, **r} for r in run.log]
        print(f"{s.object}: {len(run.log)} contacts", flush=True)
    table = summarise(rows)
    Path(args.out).write_text(json.dumps({"contacts": rows, "summary": table}, indent=1))
    print(f"stated noise: location {PAD_POINT_STD * 1e3:.1f} mm, "
          f"normal {PAD_NORMAL_STD} per component")  # fmt: skip
    print(f"{'phase':8} {'n':>4} {'|dp| p50/p90 mm':>16} {'along-n p10/50/90 mm':>22} "
          f"{'rms':>5} {'normal rms':>10} {'angle':>6} {'past tip':>8}")  # fmt: skip
    for t in table:
        loc, al = t["location_mm_p50_p90"], t["along_normal_mm_p10_p50_p90"]
        print(f"{t['phase']:8} {t['n']:4} {loc[0]:7.1f} /{loc[1]:6.1f}  "
              f"{al[0]:6.1f} /{al[1]:5.1f} /{al[2]:5.1f}  {t['along_normal_rms_mm']:5.1f} "
              f"{t['normal_rms_per_component']:10.3f} {t['normal_median_angle_deg']:6.1f} "
              f"{t['past_pad_tip']:8.2f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
