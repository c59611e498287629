"""scripts/camera_similarity.py on the paper's ball: three variants, the truth, resuming."""

from __future__ import annotations

import json
import math

import pytest

from tests.helpers import load_script

pytest.importorskip("pybullet")
pytest.importorskip("trimesh")


def _script():
    return load_script("camera_similarity")


def test_the_ball_seen_once_in_every_variant_and_a_rerun_skips_it(tmp_path, capsys):
    mod = _script()
    out = tmp_path / "sim.jsonl"
    argv = ["--objects", "ball", "--base-seed", "241", "--resolution", "24", "--out", str(out)]
    assert mod.main(argv) == 0
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(rows) == 1 and rows[0]["object"] == "ball"
    # one view of a 4 cm ball: about two thirds of it by the similarity, in every variant (the
    # free space around it neither shaves nor swells it by more than a few points)
    for name in mod.VARIANTS:
        assert 0.55 < rows[0][name] < 0.8, (name, rows[0][name])
    assert abs(rows[0]["full"] - rows[0]["plain"]) < 0.08
    printed = capsys.readouterr().out
    assert "1 objects, 0 not seen" in printed and "full" in printed
    assert mod.main(argv) == 0  # nothing left to measure: the file is unchanged
    assert len(out.read_text().splitlines()) == 1
    other = tmp_path / "shard.jsonl"  # the second of two shards of a one-object list is empty
    assert mod.main([*argv[:-1], str(other), "--shard", "1", "2"]) == 0
    assert not other.exists() and "0 objects" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        mod.main([*argv, "--shard", "2", "2"])


def test_a_primitive_truth_is_its_own_shape_where_it_settled():
    mod = _script()
    from torch_gpis.sim.scene import ObjectSpec, Scene

    for kind, volume in (("ball", 4 / 3 * math.pi * 0.04**3), ("box", 0.06 * 0.05 * 0.10),
                         ("cylinder", math.pi * 0.035**2 * 0.12)):  # fmt: skip
        spec = ObjectSpec(kind, position=(0.55, 0.05), yaw=0.4)
        scene = Scene(spec)
        try:
            parts = mod.truth_parts(spec, scene)
        finally:
            scene.close()
        assert len(parts) == 1
        assert parts[0].volume == pytest.approx(volume, rel=0.02)
        # it rests on the table top, where the scene put it
        assert parts[0].bounds[0][2] == pytest.approx(0.0, abs=2e-3)
        assert parts[0].centroid[:2] == pytest.approx((0.55, 0.05), abs=2e-3)
