import os

import pytest

from multipolar_cli.fileio import atomic_write_json, atomic_write_text


def test_atomic_write_gives_the_usual_permissions_not_mkstemps_private_ones(tmp_path):
    old = os.umask(0o022)
    try:
        path = atomic_write_text(tmp_path / "a.txt", "x")
    finally:
        os.umask(old)
    assert path.stat().st_mode & 0o777 == 0o644
    assert not list(tmp_path.glob(".*.tmp"))


def test_atomic_write_leaves_nothing_when_the_writer_fails(tmp_path):
    with pytest.raises(TypeError):
        atomic_write_json(tmp_path / "b.json", {"x": object()})
    assert list(tmp_path.iterdir()) == []
