"""Sidecars of ``--record-data`` runs: written with the records, exactly once after a resume."""

import json
import os
import subprocess
import zipfile
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from tests.evaluation.synthetic import arrays
from tests.evaluation.test_runner import FN, ROOT, cli, kill_after_records, specs
from torch_gpis.errors import InputDataError
from torch_gpis.evaluation import load_episodes, run_evaluation
from torch_gpis.evaluation.episode_data import (
    ARRAYS_KEY,
    DATA_DIR,
    load_episode_data,
    prune,
    write_batch,
)
from torch_gpis.evaluation.results import ResultsFile


def stored_ids(out: Path) -> Counter:
    """How often each episode occurs over all sidecars of a run."""
    ids: Counter = Counter()
    for f in (out / DATA_DIR).glob("*.npz"):
        with zipfile.ZipFile(f) as z:
            ids.update({n.split("/", 1)[0] for n in z.namelist()})
    return ids


def assert_data_exactly_once(out: Path, n: int) -> None:
    recs = load_episodes(out)
    assert len(recs) == n
    assert stored_ids(out) == Counter({r["episode_id"]: 1 for r in recs})
    for r in recs:
        got = load_episode_data(out, r)
        want = arrays(r)
        assert got.keys() == want.keys()
        for k in want:
            assert got[k].dtype == want[k].dtype and np.array_equal(got[k], want[k]), k
    assert not list((out / DATA_DIR).glob("*.tmp"))


def test_record_data_writes_one_sidecar_per_batch(tmp_path):
    sp = specs()
    recs = run_evaluation(sp, FN, tmp_path, batch_size=4, progress=False, record_data=True)
    assert len(recs) == 24
    assert all(ARRAYS_KEY not in r for r in recs)  # arrays never reach the JSON lines
    assert ARRAYS_KEY not in (tmp_path / "episodes.jsonl").read_text()
    files = {r["data_file"] for r in recs}
    assert len(files) == 6 == len(list((tmp_path / DATA_DIR).glob("*.npz")))  # 24 / 4
    for f in files:  # named by the batch's first episode
        first = Path(f).stem.removeprefix("batch-")
        assert f == f"{DATA_DIR}/batch-{first}.npz" and any(r["episode_id"] == first for r in recs)
    assert_data_exactly_once(tmp_path, 24)
    with pytest.raises(InputDataError, match="record-data"):
        run_evaluation(sp, FN, tmp_path, resume=True, progress=False)  # data on, then off


def test_failed_batch_has_no_data_and_others_keep_theirs(tmp_path):
    sp = specs(1, extra={"raise": True}) + specs(1)
    recs = run_evaluation(
        sp, FN, tmp_path, batch_size=3, retries=0, progress=False, record_data=True
    )
    failed = [r for r in recs if r.get("failure_reason") == "batch raised RuntimeError: "
              "synthetic failure"]  # fmt: skip
    assert len(failed) == 6 and all("data_file" not in r for r in failed)
    ok = [r for r in recs if "data_file" in r]
    assert len(ok) == 6 and stored_ids(tmp_path) == Counter({r["episode_id"]: 1 for r in ok})


def test_prune_drops_orphans_and_episodes_of_torn_records(tmp_path):
    out = tmp_path
    results = ResultsFile(out / "episodes.jsonl")
    eps = [s.to_dict() for s in specs(1)]  # 6 episodes
    batches = [eps[:3], eps[3:]]
    recs = [[{**e, "success": True, ARRAYS_KEY: arrays(e)} for e in b] for b in batches]
    # batch 0: sidecar and records written, but the last record torn (killed mid-write)
    write_batch(out, recs[0])
    results.append(recs[0])
    raw = (out / "episodes.jsonl").read_bytes()
    (out / "episodes.jsonl").write_bytes(raw[: len(raw) - 10])
    # batch 1: sidecar written, killed before its records; and a temporary file of a third
    write_batch(out, recs[1])
    (out / DATA_DIR / "batch-x.npz.tmp").write_bytes(b"partial")
    done = results.load()
    assert len(done) == 2
    assert prune(out, done) == 3  # batch 0 rewritten, batch 1 and the temporary file deleted
    assert sorted(p.name for p in (out / DATA_DIR).iterdir()) == [
        f"batch-{eps[0]['episode_id']}.npz"
    ]
    assert stored_ids(out) == Counter({e["episode_id"]: 1 for e in eps[:2]})
    assert prune(out, done) == 0  # idempotent
    # the resumed run reruns the four missing episodes: each has its data exactly once
    run_evaluation(specs(1), FN, out, batch_size=3, resume=True, progress=False, record_data=True)
    assert_data_exactly_once(out, 6)


def test_sigkill_then_resume_has_each_episodes_data_exactly_once(tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    results = kill_after_records(cli(out, "--workers", "1", "--record-data"), env, out)
    partial = [json.loads(x) for x in results.read_text().splitlines()]
    assert 4 <= len(partial) < 24 and all(r.get("data_file") for r in partial)
    subprocess.run(cli(out, "--resume", "--record-data"), check=True, env=env,
                   capture_output=True)  # fmt: skip
    assert_data_exactly_once(out, 24)
