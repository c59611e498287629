"""A real ``--record-data`` run, killed and resumed, read back whole by GraspDataset.

The grasp episodes run through the evaluation runner with the batch function of
``tests/evaluation/recording.py``, which also pickles what every episode returned (its outcome
and arrays) in the worker, before the runner sees it. The run is SIGKILLed once
``--kill-after`` records are on disk and resumed to the end. Then every episode must have its
arrays exactly once over all sidecars, and every field of its GraspDataset item (each array,
and the record's outcome fields) must equal what the episode returned, bit for bit (NaN equal
to NaN). Run from the repository root (the batch function lives in ``tests``)::

    python scripts/check_recorded_run.py --objects paper --placements 334 \\
        --shape-source parametric --out results/round_trip
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import signal
import subprocess
import sys
import time
import zipfile
from collections import Counter
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
FN = "tests.evaluation.recording:run_batch"


def run(args: argparse.Namespace, resume: bool) -> None:
    """One run of the episodes in this process (the child of :func:`main`)."""
    from torch_gpis.evaluation import make_specs, run_evaluation
    from torch_gpis.sim.objects import resolve_objects
    from torch_gpis.sim.scene import REACHABLE_X, REACHABLE_Y

    specs = make_specs(resolve_objects(args.objects), args.placements, [args.shape_source], 1,
                       (REACHABLE_X, REACHABLE_Y), base_seed=args.base_seed)  # fmt: skip
    run_evaluation(specs, FN, args.out, batch_size=args.batch, workers=args.workers,
                   resume=resume, progress=False, record_data=True,
                   batch_options={"reference": str(args.out / "reference")})  # fmt: skip


def check(out: Path) -> dict:
    """Every episode's data exactly once, and every item field equal to the reference."""
    from torch_gpis.evaluation import GraspDataset, load_episodes
    from torch_gpis.evaluation.episode_data import DATA_DIR
    from torch_gpis.evaluation.grasp_dataset import RECORD_FIELDS

    recs = load_episodes(out)
    ids: Counter = Counter()
    for f in (out / DATA_DIR).glob("*.npz"):
        with zipfile.ZipFile(f) as z:
            ids.update({n.split("/", 1)[0] for n in z.namelist()})
    once = ids == Counter({r["episode_id"]: 1 for r in recs})
    ds = GraspDataset(out, skip_missing=False)
    by_id = {r["episode_id"]: r for r in recs}
    fields = mismatches = 0
    for item in ds:
        ref = pickle.loads((out / "reference" / f"{item['episode_id']}.pkl").read_bytes())
        bad = []
        if bool(item["success"]) != ref["outcome"]["success"]:
            bad.append("success")
        rec = by_id[item["episode_id"]]
        for k in RECORD_FIELDS:  # position and yaw: the spec's (the record's)
            want = rec[k] if k in ("position", "yaw") else ref["outcome"][k]
            want = torch.tensor(np.nan if want is None else want, dtype=torch.float32)
            if not torch.equal(item[k].nan_to_num(-7), want.nan_to_num(-7)):
                bad.append(k)
        if not ref["arrays"] or not set(ref["arrays"]) <= set(item):
            bad.append("arrays missing")
        for k, want in ref["arrays"].items():
            want = torch.from_numpy(np.array(want))
            got = item[k]
            if (
                got.dtype != want.dtype
                or got.shape != want.shape
                or not torch.equal(got.nan_to_num(-7), want.nan_to_num(-7))
            ):
                bad.append(k)
        fields += len(RECORD_FIELDS) + 1 + len(ref["arrays"])
        if bad:
            mismatches += 1
            print(f"mismatch {item['episode_id']}: {bad}")
    return {"records": len(recs), "items": len(ds), "stored_once": once,
            "fields_compared": fields, "episodes_with_mismatch": mismatches,
            "lifted": sum(bool(r["success"]) for r in recs)}  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--objects", default="paper")
    p.add_argument("--placements", type=int, default=334)
    p.add_argument("--shape-source", default="parametric")
    p.add_argument("--base-seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--kill-after", type=int, default=100, help="records before the SIGKILL")
    p.add_argument("--out", type=Path, default=Path("results/round_trip"))
    p.add_argument("--child", choices=("run", "resume"), help=argparse.SUPPRESS)
    args = p.parse_args()
    torch.set_num_threads(1)
    if args.child:
        run(args, args.child == "resume")
        return
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    cmd = [sys.executable, __file__, *sys.argv[1:]]
    results = args.out / "episodes.jsonl"
    t0 = time.time()
    if not results.exists():
        proc = subprocess.Popen([*cmd, "--child", "run"], env=env, start_new_session=True)
        while proc.poll() is None:
            if results.exists() and len(results.read_text().splitlines()) >= args.kill_after:
                os.killpg(proc.pid, signal.SIGKILL)
                break
            time.sleep(0.5)
        proc.wait()
    killed = len(results.read_text().splitlines()) if results.exists() else 0
    subprocess.run([*cmd, "--child", "resume"], env=env, check=True)
    wall = time.time() - t0
    report = {"killed_at_records": killed, "wall_s": round(wall, 1), **check(args.out)}
    print(json.dumps(report, indent=1))
    (args.out / "round_trip.json").write_text(json.dumps(report, indent=1))
    ok = report["stored_once"] and report["episodes_with_mismatch"] == 0
    ok = ok and report["items"] == report["records"]
    raise SystemExit(0 if ok else 1)


if __name__ == "__main__":
    main()
