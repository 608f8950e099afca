from __future__ import annotations

import json

import pytest

from multipolar_cli.envs import instances
from multipolar_cli.errors import UserError


def test_same_seed_same_file(tmp_path):
    a, b, c = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "c.json"
    instances.write(instances.sample("acrobot", 5, 11), a)
    instances.write(instances.sample("acrobot", 5, 11), b)
    instances.write(instances.sample("acrobot", 5, 12), c)
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes()


def test_samples_lie_in_the_paper_ranges_and_file_is_complete(tmp_path):
    s = instances.sample("cartpole", 50, 0)
    assert s.ranges["gravity"].low == 6.0 and s.ranges["gravity"].high == 14.0
    for inst in s.instances:
        for name, v in inst.params.items():
            assert s.ranges[name].low <= v <= s.ranges[name].high
    path = instances.write(s, tmp_path / "x.json")
    data = json.loads(path.read_text())
    assert data["format"] == "multipolar.instances" and data["version"] == 1
    assert data["family"] == "cartpole" and len(data["instances"]) == 50
    assert instances.read(path) == s


def test_range_override_is_applied():
    s = instances.sample("cartpole", 20, 0, ["length=0.5:0.6"])
    assert all(0.5 <= i.params["length"] <= 0.6 for i in s.instances)
    assert s.ranges["length"].low == 0.5


@pytest.mark.parametrize("bad", ["length=1:0.5", "length", "length=a:b", "nope=1:2", "pole_mass=-1:2", "length=0:inf"])
def test_invalid_ranges(bad):
    with pytest.raises(UserError):
        instances.sample("cartpole", 3, 0, [bad])


def test_nonpositive_n():
    with pytest.raises(UserError, match="positive"):
        instances.sample("cartpole", 0, 0)


def test_read_rejects_tampered_files(tmp_path):
    path = instances.write(instances.sample("cartpole", 3, 0), tmp_path / "x.json")
    data = json.loads(path.read_text())
    data["instances"][0]["params"]["length"] = 99.0  # outside its recorded range
    path.write_text(json.dumps(data))
    with pytest.raises(UserError, match="outside its range"):
        instances.read(path)
    data["instances"][0]["params"].pop("length")
    path.write_text(json.dumps(data))
    with pytest.raises(UserError, match="invalid"):
        instances.read(path)
    path.write_text("{not json")
    with pytest.raises(UserError, match="invalid"):
        instances.read(path)
    with pytest.raises(UserError, match="does not exist"):
        instances.read(tmp_path / "missing.json")
