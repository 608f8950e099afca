"""The analysis scripts behind docs/method.md, on the tiny zoo."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from multipolar_cli.envs import get_family
from multipolar_cli.errors import UserError
from multipolar_cli.zoo.store import Zoo

ROOT = Path(__file__).resolve().parents[1]


def script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_vote_of_copies_of_one_source_is_that_source(tiny_zoo):
    pvg = script("prior_vs_gain")
    family, zoo = get_family("cartpole"), Zoo(tiny_zoo["zoo"])
    target = json.loads(Path(tiny_zoo["cartpole"]).read_text())["instances"][4]
    same = pvg.source_set_profile(family, target, ["cartpole-i0-s1"] * 3, zoo, episodes=3, seed=0)
    assert same["unanimous"] == 1.0
    assert same["vote_return"] == same["best_source"] == same["mean_source"]
    mixed = pvg.source_set_profile(family, target, tiny_zoo["sources"], zoo, episodes=3, seed=0)
    assert 0.0 <= mixed["unanimous"] <= 1.0 and mixed["mean_source"] <= mixed["best_source"]
    assert mixed == pvg.source_set_profile(family, target, tiny_zoo["sources"], zoo, episodes=3, seed=0)  # seeded
    with pytest.raises(UserError, match="no-such-source"):
        pvg.source_set_profile(family, target, ["no-such-source"], zoo, episodes=1, seed=0)
