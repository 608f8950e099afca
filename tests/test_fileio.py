import os

import pytest

from multipolar_cli.fileio import atomic_write, atomic_write_json, atomic_write_text


def test_atomic_write_gives_the_usual_permissions_not_mkstemps_private_ones(tmp_path):
    old = os.umask(0o022)
    try:
        path = atomic_write_text(tmp_path / "a.txt", "x")
    finally:
        os.umask(old)
    assert path.stat().st_mode & 0o777 == 0o644
    assert not list(tmp_path.glob(".*.tmp"))


def _proc_shows_umask() -> bool:
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            return any(line.startswith("Umask:") for line in f)
    except OSError:
        return False


@pytest.mark.skipif(not _proc_shows_umask(), reason="Linux's /proc shows the umask since 4.7")
def test_the_umask_is_read_without_setting_it(monkeypatch):
    from multipolar_cli import fileio

    old = os.umask(0o027)
    try:
        # setting it, even for a moment, would give files another thread creates that moment's mode
        monkeypatch.setattr(fileio.os, "umask", lambda mask: pytest.fail("the umask was set to read it"))
        assert fileio._umask() == 0o027
    finally:
        monkeypatch.undo()
        os.umask(old)


def test_atomic_write_leaves_nothing_when_the_writer_fails(tmp_path):
    with pytest.raises(TypeError):
        atomic_write_json(tmp_path / "b.json", {"x": object()})
    assert list(tmp_path.iterdir()) == []


def test_a_writer_reporting_the_os_error_in_its_own_type_raises_that_oserror(tmp_path):
    import errno

    from safetensors import SafetensorError

    def full_disk(p):  # as safetensors reports a full disk
        raise SafetensorError("Error while serializing:\nI/O error: No space left on device (os error 28)")

    with pytest.raises(OSError) as e:
        atomic_write(tmp_path / "x.safetensors", full_disk)
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(tmp_path / "x.safetensors")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="not an OS error"):  # others pass as they are
        atomic_write(tmp_path / "y", lambda p: (_ for _ in ()).throw(ValueError("not an OS error")))
