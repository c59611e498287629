"""scripts/touch_similarity.py on one object and two touches: table, plot, per-object lines."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.helpers import box_obj, load_script

pytest.importorskip("pybullet")
pytest.importorskip("matplotlib")
pytest.importorskip("trimesh")


def _script():
    return load_script("touch_similarity")


def _fake_run(folder: Path, touches: int, policy: str, successes: list[bool]) -> Path:
    """An evaluate folder's results file with camera+explore records."""
    folder.mkdir()
    lines = [json.dumps({"episode_id": f"{policy}{touches}-{i}", "shape_source": "camera+explore",
                         "extra": {"touches": touches, "touch_policy": policy}, "success": ok})
             for i, ok in enumerate(successes)]  # fmt: skip
    (folder / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    return folder


def test_similarity_after_each_touch_for_every_policy(tmp_path, capsys):
    mod = _script()
    out = tmp_path / "out"
    runs = [_fake_run(tmp_path / "a", 2, "variance", [True, False]),
            _fake_run(tmp_path / "b", 4, "variance", [True, True]),
            _fake_run(tmp_path / "c", 2, "random", [False, False])]  # fmt: skip
    # object 003 stands 9 cm tall: its unseen sides have reachable targets
    # two of the three policies: one active against random is what the table pairs (the
    # integrated policy's targets are tested in tests/control and tests/sim)
    argv = ["--objects", "random_urdfs:003-003", "--base-seed", "21", "--touches", "2",
            "--policies", "variance", "random",
            "--resolution", "12", "--out", str(out), "--runs", *map(str, runs)]  # fmt: skip
    assert mod.main(argv) == 0
    rows = [json.loads(line) for line in (out / "objects.jsonl").read_text().splitlines()]
    assert [r["policy"] for r in rows] == ["variance", "random"]
    for r in rows:
        assert len(r["similarity"]) == 3 and all(-1 < s <= 1 for s in r["similarity"])
        # the rebuilt GPs take the touches' rows in order, never fewer with more touches
        assert r["touch_rows"][0] == 0 and r["free_rows"][0] == 0
        assert r["touch_rows"] == sorted(r["touch_rows"])
        assert r["free_rows"] == sorted(r["free_rows"])
        assert 1 <= r["targets"] <= 2
        grew = r["touch_rows"][-1] + r["free_rows"][-1]
        assert grew >= 1  # each touch ends in contact rows or a miss
    # all start from the same first look (same object, placement and camera seed)
    assert rows[0]["similarity"][0] == rows[1]["similarity"][0]
    table = json.loads((out / "touch_similarity.json").read_text())
    assert table["similarity"]["variance"]["n"] == 1
    # the active policy against random, per k
    diff = [v - r for v, r in zip(rows[0]["similarity"], rows[1]["similarity"], strict=True)]
    pair = table["paired"]["variance"]
    assert pair["n"] == 1 and pair["mean_difference"] == diff
    assert table["similarity"]["random"]["median"] == rows[1]["similarity"]
    assert table["success"] == {"variance": {"2": 0.5, "4": 1.0}, "random": {"2": 0.0}}
    png = out / "touch_similarity.png"
    assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size > 10_000
    assert "objects: variance 1, random 1" in capsys.readouterr().out
    # a rerun finds the two lines and runs nothing
    assert mod.main(argv) == 0
    assert len((out / "objects.jsonl").read_text().splitlines()) == 2


def test_true_shape_of_a_mesh_object_is_its_box_where_it_rests(tmp_path):
    # PyBullet's shape data names no file for a mesh object (not a URDF): the spec's file is
    # read, at the shape's frame (the mesh is recentred on its box, Scene)
    from torch_gpis.sim.scene import ObjectSpec

    obj = box_obj(tmp_path / "box.obj")
    parts = _script().true_shape(ObjectSpec(str(obj), position=(0.55, 0.05)))
    assert len(parts) == 1
    lo, hi = parts[0].bounds
    assert lo == pytest.approx([0.53, 0.02, 0.0], abs=3e-3)
    assert hi == pytest.approx([0.57, 0.08, 0.08], abs=3e-3)


@pytest.mark.parametrize(
    "kind, volume", [("block.urdf", 0.1 * 0.018 * 0.018), ("sphere_small.urdf", 4.18879 * 0.03**3)]
)
def test_true_shape_of_a_urdf_primitive_is_that_primitive(kind, volume):
    # pybullet_data's block and sphere_small collide as a box and a sphere, not as meshes
    from torch_gpis.sim.scene import ObjectSpec

    parts = _script().true_shape(ObjectSpec(kind, position=(0.55, 0.0), yaw=0.4))
    assert len(parts) == 1
    assert parts[0].volume == pytest.approx(volume, rel=0.01)
    assert parts[0].bounds[0][2] == pytest.approx(0.0, abs=2e-3)  # resting on the table
