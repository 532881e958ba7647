"""Map specs: the shipped paper maps, loading by path, validation errors, the procedural generator."""

from pathlib import Path

import pytest
import yaml

from csaot_dist.env.maps import (
    MAP_DIR,
    PAPER_MAPS,
    MapError,
    MapSpec,
    load_map,
    path_clearance,
    shipped_maps,
    write_map,
)
from csaot_dist.env.procedural import generate_map, generate_maps

REPO_MAPS = Path(__file__).resolve().parents[1] / "configs" / "maps"
PAPER_EL = {"SingleTurn": 15, "SimpleLoop": 25, "SharpLoop": 45, "Complex": 80}


def test_shipped_maps_are_the_paper_maps_with_its_thresholds():
    assert set(shipped_maps()) == set(PAPER_MAPS)
    for name in PAPER_MAPS:
        spec = load_map(name)
        assert spec.name == name
        assert spec.max_episode_length == PAPER_EL[name]
        assert spec.min_cumulative_reward == -150
        # The target needs about max-EL seconds (= steps at the default 1 s control period) per pass.
        seconds = spec.target_path().length / spec.target.speed
        assert abs(seconds - spec.max_episode_length) <= 1.0, (name, seconds)
        assert path_clearance(spec) >= 3.5, name  # room for a car on the road


def test_paper_map_shapes():
    assert len(load_map("SharpLoop").static_obstacles) == 1 and load_map("SharpLoop").target.loop
    assert load_map("SimpleLoop").target.loop
    complex_ = load_map("Complex")
    assert complex_.static_obstacles and complex_.dynamic_obstacles
    turns = load_map("SharpLoop").target_path().turn_angles()
    assert turns.max() > 2.0  # very sharp: 120-degree corners


def test_the_repo_maps_are_the_package_data_itself():
    """One copy: configs/maps is a link to the package's folder, not a second set of files to keep equal."""
    assert REPO_MAPS.resolve() == MAP_DIR.resolve()
    assert sorted(p.name for p in REPO_MAPS.glob("*.yaml")) == sorted(f"{name}.yaml" for name in PAPER_MAPS)


def test_load_by_path_and_roundtrip(tmp_path):
    assert load_map(REPO_MAPS / "SingleTurn.yaml") == load_map("SingleTurn")
    assert load_map(str(REPO_MAPS / "SingleTurn.yaml")) == load_map("SingleTurn")
    out = write_map(load_map("Complex"), tmp_path / "c.yaml")
    assert load_map(out) == load_map("Complex")


def test_unknown_name_suggests_and_lists():
    with pytest.raises(MapError, match=r"unknown map 'singleturn' \(did you mean 'SingleTurn'\?\).*SharpLoop"):
        load_map("singleturn")
    with pytest.raises(MapError, match="Shipped maps: Complex, SharpLoop, SimpleLoop, SingleTurn"):
        load_map("Nowhere")


def test_missing_file(tmp_path):
    with pytest.raises(MapError, match="map file not found"):
        load_map(tmp_path / "absent.yaml")


def _spec_dict() -> dict:
    return yaml.safe_load((MAP_DIR / "SingleTurn.yaml").read_text())


@pytest.mark.parametrize(
    ("mutate", "field"),
    [
        (lambda d: d["target"].update(path="left then right"), "target.path"),
        (lambda d: d["target"].update(path=[[0, 0]]), "target.path"),
        (lambda d: d["target"].update(path=[[0, 0], [0, 0]]), "target"),
        (lambda d: d["target"].pop("speed"), "target.speed"),
        (lambda d: d["target"].update(speed=-1), "target.speed"),
        (lambda d: d.pop("max_episode_length"), "max_episode_length"),
        (lambda d: d.update(colour="red"), "colour"),
        (lambda d: d["tracker"].update(start=[0, 0]), "tracker.start"),
        (lambda d: d["static_obstacles"][0].update(size=[1, 2]), "static_obstacles.0"),
        (lambda d: d["static_obstacles"][0].update(shape="cone"), "static_obstacles.0.shape"),
        (lambda d: d["target"].update(speed=float("nan")), "target.speed"),
    ],
)
def test_malformed_specs_name_the_field(tmp_path, mutate, field):
    data = _spec_dict()
    mutate(data)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(MapError, match=rf"bad\.yaml:\n  {field}"):
        load_map(path)


def test_not_a_mapping_and_not_yaml(tmp_path):
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(MapError, match="top level must be a mapping"):
        load_map(tmp_path / "list.yaml")
    (tmp_path / "broken.yaml").write_text("name: [unclosed\n")
    with pytest.raises(MapError, match="not valid YAML"):
        load_map(tmp_path / "broken.yaml")


@pytest.mark.parametrize("difficulty", [0.0, 0.5, 1.0])
def test_procedural_is_seeded_and_valid(difficulty):
    a, b = generate_map(7, difficulty), generate_map(7, difficulty)
    assert a == b
    assert generate_map(8, difficulty) != a
    MapSpec.model_validate(a.model_dump())  # round-trips through validation
    assert path_clearance(a) >= 4.0
    seconds = a.target_path().length / a.target.speed
    assert a.max_episode_length == max(10, -(-seconds // 1))


def test_procedural_difficulty_adds_turns_and_obstacles():
    easy = [generate_map(s, 0.0) for s in range(5)]
    hard = [generate_map(s, 1.0) for s in range(5)]
    assert max(len(m.static_obstacles) + len(m.dynamic_obstacles) for m in easy) == 0
    assert min(len(m.static_obstacles) for m in hard) >= 4
    assert min(len(m.dynamic_obstacles) for m in hard) >= 1
    assert max(m.target_path().turn_angles().max() for m in hard) > max(
        m.target_path().turn_angles().max() for m in easy
    )


def test_procedural_rejects_bad_difficulty_and_writes_yaml(tmp_path):
    with pytest.raises(ValueError, match="difficulty"):
        generate_map(0, 1.5)
    paths = generate_maps(tmp_path, [1, 2], 0.5)
    assert [load_map(p) for p in paths] == [generate_map(1, 0.5), generate_map(2, 0.5)]
