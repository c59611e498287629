import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from tests.evaluation.synthetic import arrays, outcome
from torch_gpis.errors import InputDataError
from torch_gpis.evaluation import load_episodes, make_specs, run_evaluation, summarize
from torch_gpis.evaluation.episode_data import load_episode_data

FN = "tests.evaluation.synthetic:run_batch"
REGION = ((0.4, 0.7), (-0.25, 0.25))
ROOT = Path(__file__).resolve().parents[2]


def specs(n_place=4, extra=None):
    return make_specs(
        ["box", "cylinder", "ball"], n_place, ["parametric", "gp"], 1, REGION, extra=extra
    )


def outcomes(records):
    return {r["episode_id"]: r["success"] for r in records}


def kill_when_marked(marker: Path, within: float) -> threading.Thread:
    """A started thread that SIGKILLs the pid the marker file names once it appears.

    ``within`` seconds at most (a loaded machine may take long to start the worker).
    """

    def killer():
        for _ in range(int(within / 0.05)):
            if marker.exists() and marker.read_text():
                os.kill(int(marker.read_text()), signal.SIGKILL)
                return
            time.sleep(0.05)

    th = threading.Thread(target=killer)
    th.start()
    return th


def test_local_two_workers_runs_every_episode_once(tmp_path):
    sp = specs()
    recs = run_evaluation(sp, FN, tmp_path, batch_size=4, workers=2, progress=False)
    assert len(recs) == len(sp) == 24
    assert outcomes(recs) == {s.episode_id: outcome(s.to_dict()) for s in sp}
    lines = (tmp_path / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 24 and len({json.loads(x)["episode_id"] for x in lines}) == 24
    with pytest.raises(InputDataError, match="resume"):
        run_evaluation(sp, FN, tmp_path, progress=False)
    again = run_evaluation(sp, FN, tmp_path, resume=True, progress=False)  # nothing left to do
    assert outcomes(again) == outcomes(recs)
    assert len((tmp_path / "episodes.jsonl").read_text().splitlines()) == 24


def test_failing_batch_is_retried_then_recorded(tmp_path):
    sp = specs(1, extra={"raise": True})
    recs = run_evaluation(sp, FN, tmp_path, batch_size=3, workers=1, retries=1, progress=False)
    assert all(not r["success"] for r in recs)
    assert all("synthetic failure" in r["failure_reason"] and r["attempts"] == 2 for r in recs)


def test_hanging_batch_times_out_and_retry_succeeds(tmp_path):
    sp = specs(1, extra={"hang_marker": str(tmp_path / "marker"), "hang": 60})
    t = time.perf_counter()
    recs = run_evaluation(
        sp, FN, tmp_path / "out", batch_size=6, workers=1, timeout=4.0, progress=False
    )
    assert time.perf_counter() - t < 50
    assert outcomes(recs) == {s.episode_id: outcome(s.to_dict()) for s in sp}
    # batches never mix shape sources: the hanging batch (3 episodes) ran twice, the other once
    assert sorted(r["attempts"] for r in recs) == [1, 1, 1, 2, 2, 2]


def test_killed_worker_costs_only_its_batch(tmp_path):
    marker = tmp_path / "marker"
    sp = specs(2, extra={"hang_marker": str(marker), "hang": 60})

    th = kill_when_marked(marker, 30)
    recs = run_evaluation(
        sp, FN, tmp_path / "out", batch_size=4, workers=2, timeout=120, progress=False
    )
    th.join()
    assert outcomes(recs) == {s.episode_id: outcome(s.to_dict()) for s in sp}
    assert sorted(r["attempts"] for r in recs).count(2) == 4  # exactly the killed batch again


def cli(out, *extra):
    return [
        sys.executable,
        "-m",
        "torch_gpis.cli",
        "evaluate",
        "--episode-fn",
        FN,
        "--out",
        str(out),
        "--region",
        "0.4",
        "0.7",
        "-0.25",
        "0.25",
        "--placements",
        "4",
        "--batch",
        "2",
        "--no-progress",
        *extra,
    ]


def kill_after_records(cmd: list[str], env: dict, out: Path, records: int = 4) -> Path:
    """Start a slow run (0.3 s per episode), SIGKILL it once ``records`` are on disk."""
    proc = subprocess.Popen(
        cmd,
        env=env | {"TORCH_GPIS_SYNTHETIC_SECONDS": "0.3"},
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    results = out / "episodes.jsonl"
    for _ in range(600):
        if results.exists() and len(results.read_text().splitlines()) >= records:
            break
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    return results


def test_sigkill_parent_then_resume_equals_uninterrupted(tmp_path):
    ref_out, out = tmp_path / "ref", tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    subprocess.run(cli(ref_out), check=True, env=env, capture_output=True)
    # a slow run (0.3 s per episode) killed once some batches are on disk
    results = kill_after_records(cli(out, "--workers", "1"), env, out)
    partial = len(results.read_text().splitlines())
    assert 4 <= partial < 24
    subprocess.run(cli(out, "--resume"), check=True, env=env, capture_output=True)
    recs = load_episodes(out)
    lines = results.read_text().splitlines()
    assert len(lines) == 24 == len({json.loads(x)["episode_id"] for x in lines})
    drop = ("seconds_per_episode", "parameters")
    got = {k: v for k, v in json.loads((out / "summary.json").read_text()).items() if k not in drop}
    ref = {
        k: v for k, v in json.loads((ref_out / "summary.json").read_text()).items() if k not in drop
    }
    assert got == ref
    assert outcomes(recs) == outcomes(load_episodes(ref_out))


def children(pid: int) -> list[int]:
    """Pids of the live processes whose parent is ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] not in "ZX":
            out.append(int(stat.parent.name))
    return out


def alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] not in "ZX"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc (Linux)")
def test_sigkilled_parent_takes_its_worker_processes_along(tmp_path):
    # Only the parent is killed (not its process group): the queue's worker and the manager
    # serving its records must notice and end, not run on as orphans. (A batch worker of the
    # pool already ends when its pipe breaks; a queue worker talks to the manager instead.)
    fn = "tests.evaluation.synthetic:run_queue"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TORCH_GPIS_SYNTHETIC_SECONDS": "30"}
    proc = subprocess.Popen(cli(tmp_path / "out", "--workers", "1", "--episode-fn", fn),
                            env=env, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        kids: list[int] = []
        for _ in range(1200):  # the tracker, the worker (and the manager) are up
            kids = children(proc.pid)
            if len(kids) >= 3:
                break
            time.sleep(0.05)
        time.sleep(2.0)  # the worker is inside its (30 s per episode) batch
        assert kids and all(alive(k) for k in kids)
        proc.kill()
        proc.wait()
        for _ in range(300):
            if not any(alive(k) for k in kids):
                break
            time.sleep(0.05)
        assert not [k for k in kids if alive(k)]
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def test_ray_backend_matches_local(tmp_path):
    pytest.importorskip("ray")
    sp = specs(2)
    local = run_evaluation(sp, FN, tmp_path / "local", batch_size=4, workers=2, progress=False)
    ray_ = run_evaluation(sp, FN, tmp_path / "ray", batch_size=4, workers=2, backend="ray",
                          progress=False, record_data=True)  # fmt: skip
    assert outcomes(ray_) == outcomes(local)
    assert summarize(ray_)["per_object"] == summarize(local)["per_object"]
    # the episodes' arrays come back from the Ray workers into the driver's sidecars
    for r in ray_:
        got, want = load_episode_data(tmp_path / "ray", r), arrays(r)
        assert got.keys() == want.keys() and all(np.array_equal(got[k], want[k]) for k in want)


QUEUE_FN = "tests.evaluation.synthetic:run_queue"


def test_queue_mode_streams_every_record_once(tmp_path):
    sp = specs()
    recs = run_evaluation(sp, QUEUE_FN, tmp_path, batch_size=3, workers=2, progress=False,
                          record_data=True)  # fmt: skip
    assert outcomes(recs) == {s.episode_id: outcome(s.to_dict()) for s in sp}
    lines = (tmp_path / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 24 and len({json.loads(x)["episode_id"] for x in lines}) == 24
    # one queue per worker and shape source, three slots each, records written one by one
    assert {r["batch_size"] for r in recs} == {3} and len({r["worker"] for r in recs}) <= 2
    for r in recs:
        np.testing.assert_equal(load_episode_data(tmp_path, r), arrays(r))


def test_queue_killed_halfway_retries_only_its_unfinished_episodes(tmp_path):
    marker = tmp_path / "marker"
    sp = specs(2, extra={"hang_marker": str(marker), "hang": 60})  # 6 per shape source

    th = kill_when_marked(marker, 300)
    recs = run_evaluation(sp, QUEUE_FN, tmp_path / "out", batch_size=2, workers=1, timeout=120,
                          progress=False)  # fmt: skip
    th.join()
    assert outcomes(recs) == {s.episode_id: outcome(s.to_dict()) for s in sp}
    # the first queue (6 episodes) was killed after 3 records: only the other 3 ran again
    assert sorted(r["attempts"] for r in recs) == [1] * 9 + [2] * 3
    assert len((tmp_path / "out" / "episodes.jsonl").read_text().splitlines()) == 12


def test_queue_mode_resume_after_sigkill_equals_uninterrupted(tmp_path):
    ref_out, out = tmp_path / "ref", tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    queue_cli = [a if a != FN else QUEUE_FN for a in cli(out, "--workers", "1")]
    subprocess.run([a if a != str(out) else str(ref_out) for a in queue_cli], check=True,
                   env=env, capture_output=True)  # fmt: skip
    results = kill_after_records(queue_cli, env, out, records=3)
    partial = len(results.read_text().splitlines())
    assert 3 <= partial < 24
    subprocess.run(queue_cli + ["--resume"], check=True, env=env, capture_output=True)
    lines = results.read_text().splitlines()
    assert len(lines) == 24 == len({json.loads(x)["episode_id"] for x in lines})
    assert outcomes(load_episodes(out)) == outcomes(load_episodes(ref_out))


@pytest.fixture(scope="module")
def ray_session():
    """One local Ray instance with 2 CPUs, shared by the Ray tests after the first.

    The runner takes it as a user's own instance and leaves it running (it keeps at most
    ``workers`` tasks in flight either way); test_ray_backend_matches_local runs without it,
    so the runner's own start and shutdown stay tested.
    """
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def test_ray_queues_match_local_queues(tmp_path, ray_session):
    sp = specs(2)
    local = run_evaluation(sp, QUEUE_FN, tmp_path / "local", batch_size=2, workers=2,
                           progress=False)  # fmt: skip
    ray_ = run_evaluation(sp, QUEUE_FN, tmp_path / "ray", batch_size=2, workers=2, backend="ray",
                          progress=False)  # fmt: skip
    assert outcomes(ray_) == outcomes(local)
    assert {r["batch_size"] for r in ray_} == {2}


def test_ray_queue_killed_halfway_keeps_its_streamed_records(tmp_path, request):
    # On Ray too a queue's records stream back as its episodes end: a worker killed halfway
    # through its queue loses only the unfinished episodes, which run again.
    request.getfixturevalue("ray_session")
    marker = tmp_path / "marker"
    sp = specs(2, extra={"hang_marker": str(marker), "hang": 120})  # 6 per shape source

    th = kill_when_marked(marker, 300)
    recs = run_evaluation(sp, QUEUE_FN, tmp_path / "out", batch_size=2, workers=1, timeout=300,
                          backend="ray", progress=False)  # fmt: skip
    th.join()
    assert outcomes(recs) == {s.episode_id: outcome(s.to_dict()) for s in sp}
    # the first queue (6 episodes) was killed after 3 records: only the other 3 ran again
    assert sorted(r["attempts"] for r in recs) == [1] * 9 + [2] * 3
    assert len((tmp_path / "out" / "episodes.jsonl").read_text().splitlines()) == 12


@pytest.mark.parametrize("backend", ["local", "ray"])
def test_the_device_reaches_every_worker(tmp_path, backend, request):
    if backend == "ray":
        request.getfixturevalue("ray_session")
    sp = specs(2)
    recs = run_evaluation(sp, QUEUE_FN, tmp_path, batch_size=4, workers=2, backend=backend,
                          progress=False, device="cpu")  # fmt: skip
    assert len(recs) == len(sp) and {r["device"] for r in recs} == {"cpu"}
    plain = run_evaluation(sp, QUEUE_FN, tmp_path / "plain", batch_size=4, workers=2,
                           backend=backend, progress=False)  # fmt: skip
    assert all("device" not in r for r in plain)  # none given: none passed


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="fork is used on Linux only")
def test_record_server_is_forked_only_from_a_single_threaded_process(monkeypatch):
    from torch_gpis.evaluation.runner import _manager_context

    monkeypatch.setattr(threading, "active_count", lambda: 1)
    assert _manager_context().get_start_method() == "fork"
    monkeypatch.setattr(threading, "active_count", lambda: 2)  # e.g. a progress bar's thread
    assert _manager_context().get_start_method() == "spawn"
