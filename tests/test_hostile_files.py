"""Files an unlucky operator or a hostile user leaves in the way: a FIFO in place of the
saved state is refused, not waited on; a symlink planted as a write's partial file is
replaced, and its target left alone."""
from __future__ import annotations

import os

import pytest

from gs_core.durable import PARTIAL_SUFFIX, atomic_write_text
from gs_core.state import StateError, load_state
from tests.helpers import refusal_without_blocking


def test_a_fifo_as_the_saved_state_is_refused_not_waited_on(tmp_path):
    fifo = tmp_path / "mapper_state.pt"
    os.mkfifo(fifo)
    assert "not a regular file" in refusal_without_blocking(lambda: load_state(fifo), StateError)


@pytest.mark.parametrize("stale", ["symlink", "file"])
def test_a_planted_partial_is_replaced_and_its_target_left_alone(tmp_path, stale):
    target = tmp_path / "precious.txt"
    target.write_text("keep me")
    path = tmp_path / "trajectory.txt"
    partial = path.with_name(path.name + PARTIAL_SUFFIX)
    if stale == "symlink":
        partial.symlink_to(target)
    else:
        partial.write_text("left by a write that was killed")
    atomic_write_text(path, "new contents")
    assert path.read_text() == "new contents"
    assert target.read_text() == "keep me"
    assert not partial.exists() and not partial.is_symlink()


def test_a_writer_that_fails_on_a_full_disk_is_reported_as_the_full_disk(tmp_path, monkeypatch):
    import errno
    import types

    from gs_core import durable

    def torch_like(handle):
        handle.write(b"x" * 100)
        raise RuntimeError("unexpected pos 4792896 vs 4792808")

    with pytest.raises(RuntimeError, match="unexpected pos"):      # with room on the disk: as it was
        durable.atomic_write(tmp_path / "state.pt", torch_like)
    monkeypatch.setattr(durable.os, "statvfs", lambda folder: types.SimpleNamespace(f_bavail=10, f_frsize=4096))
    with pytest.raises(OSError, match="no space left on the disk of") as full:
        durable.atomic_write(tmp_path / "state.pt", torch_like)
    assert full.value.errno == errno.ENOSPC and "state.pt" in str(full.value)
    assert not list(tmp_path.glob("*.partial")) and not (tmp_path / "state.pt").exists()
