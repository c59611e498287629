import pytest

from torch_gpis.errors import InputDataError
from torch_gpis.evaluation import EpisodeSpec, make_specs

REGION = ((0.4, 0.7), (-0.25, 0.25))


def test_specs_are_reproducible_and_paired():
    a = make_specs(["box", "ball"], 3, ["parametric", "gp"], 2, REGION, base_seed=5)
    b = make_specs(["box", "ball"], 3, ["parametric", "gp"], 2, REGION, base_seed=5)
    assert [s.episode_id for s in a] == [s.episode_id for s in b]
    assert len(a) == 2 * 3 * 2 * 2 == len({s.episode_id for s in a})
    # every shape source sees the same placements (paired comparison)
    box = [s for s in a if s.object == "box"]
    assert {s.position for s in box if s.shape_source == "gp"} == {
        s.position for s in box if s.shape_source == "parametric"
    }
    for s in a:
        assert 0.4 <= s.position[0] <= 0.7 and -0.25 <= s.position[1] <= 0.25
    c = make_specs(["box", "ball"], 3, ["parametric", "gp"], 2, REGION, base_seed=6)
    assert {s.position for s in a}.isdisjoint({s.position for s in c})


def test_spec_round_trip_and_stable_id():
    s = EpisodeSpec("box", (0.5, 0.1), 0.3, "gp", 7, {"k": 1})
    again = EpisodeSpec.from_dict(s.to_dict())
    assert again == s and again.episode_id == s.episode_id
    assert s.episode_id != EpisodeSpec("box", (0.5, 0.1), 0.3, "gp", 8, {"k": 1}).episode_id


def test_bad_spec_arguments():
    with pytest.raises(InputDataError, match="objects"):
        make_specs([], 1, ["gp"], 1, REGION)
    with pytest.raises(InputDataError, match="placements"):
        make_specs(["box"], 0, ["gp"], 1, REGION)
    with pytest.raises(InputDataError, match="region"):
        make_specs(["box"], 1, ["gp"], 1, ((0.7, 0.4), (0, 1)))


def test_batches_never_mix_the_group_key():
    from torch_gpis.evaluation.runner import _batches

    sp = [s.to_dict() for s in make_specs(["box", "ball"], 3, ["parametric", "gp"], 1, REGION)]
    batches = _batches(sp, 4, "shape_source")
    assert all(len({e["shape_source"] for e in b}) == 1 for b in batches)
    assert sorted(e["episode_id"] for b in batches for e in b) == sorted(
        e["episode_id"] for e in sp
    )
    assert [len(b) for b in _batches(sp, 5, None)] == [5, 5, 2]
