"""An env config names only the classes shapdrive allows (issue 35, defect 5): highway-env's
vehicles and lanes, shapdrive's own, and those the user allows by name; anything else,
at any depth, is refused by ``make_env`` before anything is imported. An env id never
names a module to import."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from recorder.class_paths import class_paths, is_class_path, known_classes, refusal
from recorder.scenario import ScenarioError, make_env, registered

HIGHWAY = [
    "highway_env.vehicle.behavior.IDMVehicle",
    "highway_env.vehicle.behavior.AggressiveVehicle",
    "highway_env.vehicle.behavior.DefensiveVehicle",
    "highway_env.vehicle.behavior.LinearVehicle",
    "highway_env.vehicle.kinematics.Vehicle",
    "highway_env.vehicle.controller.MDPVehicle",
    "highway_env.vehicle.objects.Obstacle",
    "highway_env.road.lane.StraightLane",
    "highway_env.road.lane.SineLane",
    "highway_env.road.lane.CircularLane",
    "highway_env.road.lane.PolyLane",
]


@pytest.fixture
def sentinel(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    """A module on sys.path, ``unit_sentinel``, with a real vehicle class ``Vehicle`` (an
    IDMVehicle); it is not imported yet, and is forgotten afterwards."""
    (tmp_path / "unit_sentinel.py").write_text(
        "from highway_env.vehicle.behavior import IDMVehicle\n\n\n"
        "class Vehicle(IDMVehicle):\n    pass\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "unit_sentinel", raising=False)
    yield "unit_sentinel"
    sys.modules.pop("unit_sentinel", None)


@pytest.mark.parametrize("path", HIGHWAY)
def test_highway_envs_classes_pass(path: str) -> None:
    assert path in known_classes()
    assert refusal({"other_vehicles_type": path}) is None


def test_the_known_classes_are_vehicles_and_lanes() -> None:
    """Every known path names a RoadObject or AbstractLane subclass, by its own path."""
    from highway_env.road.lane import AbstractLane
    from highway_env.utils import class_from_path, get_class_path
    from highway_env.vehicle.objects import RoadObject

    for path in known_classes():
        cls = class_from_path(path)
        assert issubclass(cls, RoadObject | AbstractLane) and get_class_path(cls) == path


def test_shapdrives_own_classes_pass() -> None:
    assert "recorder.envs.cut_in.CutterVehicle" in known_classes()
    assert refusal({"other_vehicles_type": "recorder.envs.cut_in.CutterVehicle"}) is None
    make_env("cut-in-v0").close()  # its defaults name IDMVehicle


def test_a_known_class_makes_the_env() -> None:
    env = make_env(
        "highway-fast-v0", {"other_vehicles_type": "highway_env.vehicle.behavior.LinearVehicle"}
    )
    env.reset(seed=0)
    from highway_env.vehicle.behavior import LinearVehicle

    others = [v for v in env.unwrapped.road.vehicles if v is not env.unwrapped.vehicle]
    assert others and all(type(v) is LinearVehicle for v in others)
    env.close()


@pytest.mark.parametrize(
    ("config", "key", "path"),
    [
        ({"other_vehicles_type": "this.s"}, "env_config.other_vehicles_type", "this.s"),
        ({"other_vehicles_type": "os.system"}, "env_config.other_vehicles_type", "os.system"),
        # nested, in a list, and under any key: every dotted path counts
        (
            {"road": {"lanes": [{"class_path": "mypkg.Lane", "config": {}}]}},
            r"env_config.road.lanes[0].class_path",
            "mypkg.Lane",
        ),
        ({"observation": {"type": "a.b.C"}}, "env_config.observation.type", "a.b.C"),
        ({"x": [1, ["pkg.mod.Thing"]]}, "env_config.x[1][0]", "pkg.mod.Thing"),
        # padded, or not an identifier, at a key highway-env imports: still refused
        ({"other_vehicles_type": "this.s "}, "env_config.other_vehicles_type", "this.s "),
        ({"class_path": "my-pkg.Lane"}, "env_config.class_path", "my-pkg.Lane"),
        # a known class's name in another module is not the known class
        (
            {"other_vehicles_type": "mypkg.IDMVehicle"},
            "env_config.other_vehicles_type",
            "mypkg.IDMVehicle",
        ),
    ],
)
def test_other_classes_are_refused(config: dict, key: str, path: str) -> None:
    message = refusal(config)
    assert message is not None
    assert f"{key} names the class {path!r}" in message
    assert f"--allow-class {path.strip()}" in message
    with pytest.raises(ScenarioError, match="does not allow"):
        make_env("highway-fast-v0", config)


def test_each_refused_class_is_named() -> None:
    message = refusal({"other_vehicles_type": "a.B", "road": {"class_path": "c.D"}})
    assert message is not None
    assert "env_config.other_vehicles_type names the class 'a.B'" in message
    assert "env_config.road.class_path names the class 'c.D'" in message
    assert "--allow-class a.B --allow-class c.D" in message


def test_strings_that_are_not_class_paths_pass() -> None:
    config = {
        "reward": "safe-gap",
        "observation": {"type": "Kinematics", "features": ["x", "vx"]},
        "other_speed_range": [12, 18],
        "note": "1.5",
        "file": "data/road.json",
        "sentence": "a. b",
    }
    assert list(class_paths(config)) == []


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("a.b", True),
        ("highway_env.vehicle.behavior.IDMVehicle", True),
        (" this.s ", True),
        ("a", False),
        ("1.5", False),
        ("a..b", False),
        (".a.b", False),
        ("a.b c", False),
        ("my-pkg.Lane", False),
        ("", False),
    ],
)
def test_what_looks_like_a_class_path(text: str, expected: bool) -> None:
    assert is_class_path(text) is expected


def test_an_allowed_class_passes_and_is_used(sentinel: str) -> None:
    path = f"{sentinel}.Vehicle"
    assert refusal({"other_vehicles_type": path}, [path]) is None
    assert refusal({"other_vehicles_type": path}, ["other.Vehicle"]) is not None
    env = make_env("highway-fast-v0", {"other_vehicles_type": path}, allow_classes=[path])
    env.reset(seed=0)
    others = [v for v in env.unwrapped.road.vehicles if v is not env.unwrapped.vehicle]
    assert others and all(type(v).__module__ == sentinel for v in others)
    env.close()


def test_a_refused_class_is_not_imported(sentinel: str) -> None:
    with pytest.raises(ScenarioError, match=rf"--allow-class {sentinel}\.Vehicle"):
        make_env("highway-fast-v0", {"road": [{"class_path": f"{sentinel}.Vehicle"}]})
    assert sentinel not in sys.modules


@pytest.mark.parametrize("env_id", ["{}:car-following-v0", "{}:nothing-v0"])
def test_an_env_id_naming_a_module_is_refused_unimported(sentinel: str, env_id: str) -> None:
    """gymnasium's ``make("pkg.mod:id")`` imports ``pkg.mod``: shapdrive never hands it one."""
    env_id = env_id.format(sentinel)
    for check in (registered, make_env):
        with pytest.raises(ScenarioError, match=f"names a module to import \\('{sentinel}'\\)"):
            check(env_id)
    assert sentinel not in sys.modules


def test_allowed_classes_stay_off_the_records(tmp_path: Path) -> None:
    """``--allow-class`` changes what may run, not what is computed: no manifest flag,
    evaluation record or recording metadata holds it."""
    from analyzer.pipeline.config import AnalyzeConfig
    from recorder.evaluate import EvalConfig, config_record
    from recorder.record import RecordConfig, plan

    cfg = AnalyzeConfig(inputs=(Path("d.mcap"),), out=Path("o"), allow_class=("a.B",))
    assert cfg.flags() == [] and "a.B" not in json.dumps(cfg.id_settings())
    assert "allow_class" not in config_record(EvalConfig(allow_class=("a.B",)))
    model = Path(__file__).resolve().parents[2] / "data" / "models" / "dqn_paper.zip"
    rec = RecordConfig(model=model, out=tmp_path, drives=1, allow_class=("mypkg.Unused",))
    (task,) = plan(rec)
    assert task.allow_classes == ("mypkg.Unused",)
    assert "mypkg.Unused" not in json.dumps(task.metadata)
