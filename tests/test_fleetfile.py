"""Fleet-file validation: every error, with its message; and `fleet check` / `fleet schema`."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from deploy.cli import app
from shared.fleetfile import FleetFileError, load_fleet, parse_fleet

FLEETS = Path(__file__).resolve().parents[1] / "deploy" / "fleets"

BASE = {
    "name": "t",
    "robots": [{"id": 1}, {"id": 2}, {"id": 3}],
    "graph": {"edges": [[0, 1], [1, 2], [2, 3]]},
    "formations": {"active": "line", "shapes": {"line": {"1": [0.6, 0.0], "2": [1.2, 0.0], "3": [1.8, 0.0]}}},
}


def with_(**changes) -> dict:
    """BASE with dotted-path changes, e.g. with_(**{"gains.k1": 0})."""
    data = copy.deepcopy(BASE)
    for path, value in changes.items():
        node = data
        keys = path.split(".")
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = value
    return data


def error_of(data: dict) -> str:
    with pytest.raises(FleetFileError) as err:
        parse_fleet(data, "test.toml")
    return str(err.value)


def test_base_is_valid():
    f = parse_fleet(BASE)
    assert f.follower_ids == [1, 2, 3]
    assert f.group(1) == "A" and f.group(2) == "B" and f.group(3) == "B"
    assert f.in_neighbours(2) == {1: 1.0}
    assert f.robot(1).limits == (0.22, 2.84)


@pytest.mark.parametrize("name", ["paper", "fleet20", "fleet100", "mixed"])
def test_example_fleets_are_valid(name):
    f = load_fleet(FLEETS / f"{name}.toml")
    offsets = list(f.active_offsets().values()) + [(0.0, 0.0)]
    d_min = min(((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2) ** 0.5 for n, a in enumerate(offsets) for b in offsets[n + 1:])
    assert d_min >= 2 * f.avoidance.d_s  # room to pass between desired positions


def test_example_fleet_sizes_and_platforms():
    assert len(load_fleet(FLEETS / "fleet20.toml").robots) == 20
    assert len(load_fleet(FLEETS / "fleet100.toml").robots) == 100
    mixed = load_fleet(FLEETS / "mixed.toml")
    assert {r.platform for r in mixed.robots} == {"turtlebot3_burger", "turtlebot3_waffle_pi", "unicycle"}
    assert all(r.limits[0] > 0 and r.limits[1] > 0 for r in mixed.robots)


def test_no_spanning_tree_lists_every_unreachable_robot():
    data = with_(**{"robots": [{"id": i} for i in range(1, 6)], "graph.edges": [[0, 1], [2, 3], [3, 4], [4, 5]]})
    data["formations"]["shapes"]["line"].update({"4": [2.4, 0.0], "5": [3.0, 0.0]})
    msg = error_of(data)
    assert "no directed spanning tree rooted at the leader" in msg
    assert "robot(s) 2, 3, 4, 5 cannot be reached from robot 0" in msg


def test_cycle_cut_off_from_the_leader_is_unreachable():
    msg = error_of(with_(**{"graph.edges": [[0, 1], [3, 2], [2, 3]]}))
    assert "robot(s) 2, 3 cannot be reached" in msg


def test_edges_naming_unknown_robots():
    msg = error_of(with_(**{"graph.edges": [[0, 1], [1, 2], [2, 3], [7, 9]]}))
    assert "graph.edges[3] = [7, 9]: unknown robot(s) 7, 9" in msg


def test_edge_into_leader_and_self_loop():
    msg = error_of(with_(**{"graph.edges": [[0, 1], [1, 2], [2, 3], [1, 0], [3, 3]]}))
    assert "the leader (0) has no incoming edges" in msg
    assert "self-loop on robot 3" in msg


def test_follower_without_offset_in_active_formation():
    msg = error_of(with_(**{"formations.shapes.line": {"1": [0.6, 0.0], "2": [1.2, 0.0]}}))
    assert "formations.shapes.line: no offset for follower(s) 3" in msg


def test_offset_for_unknown_robot():
    msg = error_of(with_(**{"formations.shapes.line": {"1": [0.6, 0.0], "2": [1.2, 0.0], "3": [1.8, 0.0], "8": [2.4, 0]}}))
    assert "unknown robot(s) 8" in msg


def test_active_formation_must_exist():
    msg = error_of(with_(**{"formations.active": "circle"}))
    assert "formations.active = 'circle': no such shape" in msg and "have: line" in msg


def test_desired_positions_closer_than_d_s():
    msg = error_of(with_(**{"formations.shapes.line": {"1": [0.6, 0.0], "2": [0.7, 0.0], "3": [0.0, 0.1]}}))
    assert "desired positions closer than d_s = 0.23 m" in msg
    assert "robots 1 and 2 are 0.100 m apart" in msg
    assert "robots 0 and 3 are 0.100 m apart" in msg  # the leader's own spot counts


@pytest.mark.parametrize("gain,value,text", [
    ("k1", 0.0, "gains.k1 = 0.0: must be > 0"),
    ("k2", -0.1, "gains.k2 = -0.1: must be > 0"),
    ("k3", 0.0, "gains.k3 = 0.0: must be > 0"),
    ("a", -30.0, "gains.a = -30.0: must be > 0"),
    ("gamma", 0.5, "gains.gamma = 0.5: must satisfy 0 < gamma < 1/2"),
    ("gamma", 0.0, "gains.gamma = 0.0: must satisfy 0 < gamma < 1/2"),
])
def test_gains_outside_ranges(gain, value, text):
    assert text in error_of(with_(**{f"gains.{gain}": value}))


def test_omega_r_zero_is_refused():
    msg = error_of(with_(**{"leader.omega_r": 0.0}))
    assert "leader.omega_r = 0" in msg and "not persistently exciting" in msg


def test_v_r_zero_is_refused():
    assert "leader.v_r = 0" in error_of(with_(**{"leader.v_r": 0.0}))


def test_sinusoid_amplitude_must_keep_v_r_nonzero():
    msg = error_of(with_(**{"leader.trajectory": "sinusoid", "leader.v_amplitude": 0.06}))
    assert "v_amplitude must be smaller than |leader.v_r|" in msg


def test_unknown_trajectory_kind():
    assert "leader.trajectory" in error_of(with_(**{"leader.trajectory": "spiral"}))


def test_unknown_platform():
    data = with_(**{"robots": [{"id": 1, "platform": "roomba"}, {"id": 2}, {"id": 3}]})
    msg = error_of(data)
    assert "robots[id=1].platform = 'roomba': unknown platform" in msg
    assert "turtlebot3_burger" in msg and "unicycle" in msg


def test_generic_unicycle_needs_limits():
    msg = error_of(with_(**{"robots": [{"id": 1, "platform": "unicycle", "v_max_mps": 0.3}, {"id": 2}, {"id": 3}]}))
    assert "robots[id=1]: platform 'unicycle' needs v_max_mps and omega_max_radps" in msg
    ok = parse_fleet(with_(**{"robots": [{"id": 1, "platform": "unicycle", "v_max_mps": 0.3, "omega_max_radps": 2.0},
                                         {"id": 2}, {"id": 3}]}))
    assert ok.robot(1).limits == (0.3, 2.0)


@pytest.mark.parametrize("path,value,loc", [
    ("gains.k5", 1.0, "gains.k5"),
    ("colour", "red", "colour"),
    ("leader.speed", 1.0, "leader.speed"),
])
def test_extra_unknown_key_is_refused(path, value, loc):
    msg = error_of(with_(**{path: value}))
    assert f"{loc}: Extra inputs are not permitted" in msg


def test_duplicate_ids():
    msg = error_of(with_(**{"robots": [{"id": 1}, {"id": 2}, {"id": 2}, {"id": 3}]}))
    assert "robots: duplicate id(s) 2" in msg


def test_duplicate_edges():
    assert "duplicate edge(s) [(1, 2)]" in error_of(with_(**{"graph.edges": [[0, 1], [1, 2], [1, 2], [2, 3]]}))


def test_bad_toml_and_missing_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(FleetFileError, match="not valid TOML"):
        load_fleet(bad)
    with pytest.raises(FleetFileError, match="no such fleet file"):
        load_fleet(tmp_path / "none.toml")


# ------------------------------------------------------------------ CLI


def test_cli_check_valid_prints_groups():
    result = CliRunner().invoke(app, ["check", str(FLEETS / "paper.toml")])
    assert result.exit_code == 0, result.output
    assert "is valid: 5 followers" in result.output
    lines = {int(line.split()[1]): line for line in result.output.splitlines() if line.strip().startswith("robot")}
    assert all("group A" in lines[i] for i in (1, 2))
    assert all("group B" in lines[i] for i in (3, 4, 5))


def test_cli_check_invalid_exits_nonzero_with_message(tmp_path):
    path = tmp_path / "broken.toml"
    text = (FLEETS / "paper.toml").read_text().replace("edges = [[0, 1], [0, 2], [1, 3], [4, 3], [2, 4], [3, 4], [5, 4], "
                                                        "[3, 5], [4, 5]]", "edges = [[0, 1], [1, 3], [4, 5], [5, 4]]")
    path.write_text(text)
    result = CliRunner().invoke(app, ["check", str(path)])
    assert result.exit_code != 0
    assert "robot(s) 2, 4, 5 cannot be reached from robot 0" in result.output


def test_cli_schema_prints_json():
    result = CliRunner().invoke(app, ["schema"])
    assert result.exit_code == 0
    schema = json.loads(result.output)
    assert "robots" in schema["properties"] and "graph" in schema["properties"]
