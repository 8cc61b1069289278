"""The per-user domain locks (gs_node.ros_env.claim_domain_id): nothing another user plants
in the temp directory is followed, truncated or trusted."""
import os
import stat

import pytest

from gs_node import ros_env
from gs_node.ros_env import DomainLockError, claim_domain_id, domain_lock_dir, release_domain_id


@pytest.fixture
def lock_dir(tmp_path, monkeypatch):
    """The fallback directory (no XDG_RUNTIME_DIR), under a temp dir of this test's own."""
    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    monkeypatch.setattr(ros_env.tempfile, "gettempdir", lambda: str(tmp_path))
    return tmp_path / f"rigsplat-domain-locks-{os.getuid()}"


@pytest.fixture
def claimed():
    domains = []
    yield domains
    for domain in domains:
        release_domain_id(domain)


def _first_choice() -> int:
    return 1 + os.getpid() % 100


def test_the_lock_dir_is_per_user_and_private(lock_dir, claimed):
    assert domain_lock_dir() == lock_dir
    claimed.append(claim_domain_id())
    info = os.lstat(lock_dir)
    assert stat.S_ISDIR(info.st_mode) and stat.S_IMODE(info.st_mode) == 0o700 and info.st_uid == os.getuid()
    lock = lock_dir / f"{claimed[0]}.lock"
    assert stat.S_IMODE(os.lstat(lock).st_mode) == 0o600


def test_xdg_runtime_dir_is_preferred_when_it_is_the_users(tmp_path, monkeypatch):
    runtime = tmp_path / "run-user"
    runtime.mkdir(mode=0o700)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(runtime))
    assert domain_lock_dir() == runtime / "rigsplat-domain-locks"
    monkeypatch.setattr(ros_env.os, "getuid", lambda: os.lstat(runtime).st_uid + 1)   # another user's
    assert domain_lock_dir().parent != runtime


def test_a_planted_symlink_is_not_followed(lock_dir, tmp_path, claimed):
    lock_dir.mkdir(mode=0o700)
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    absent = tmp_path / "absent.txt"
    (lock_dir / f"{_first_choice()}.lock").symlink_to(victim)
    (lock_dir / f"{1 + _first_choice() % 100}.lock").symlink_to(absent)
    claimed.append(claim_domain_id())
    assert claimed[0] not in (_first_choice(), 1 + _first_choice() % 100)
    assert victim.read_text() == "precious"           # not truncated
    assert not absent.exists()                         # not created
    assert (lock_dir / f"{_first_choice()}.lock").is_symlink()


def test_a_lock_dir_owned_by_someone_else_is_refused(lock_dir, monkeypatch):
    lock_dir.mkdir(mode=0o700)
    monkeypatch.setattr(ros_env.os, "getuid", lambda: os.lstat(lock_dir).st_uid + 1)
    with pytest.raises(DomainLockError, match="owned by uid"):
        claim_domain_id(lock_dir)


def test_a_lock_dir_that_is_a_symlink_is_refused(lock_dir, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir(mode=0o700)
    lock_dir.symlink_to(elsewhere)
    with pytest.raises(DomainLockError, match="not a directory"):
        claim_domain_id(lock_dir)
    assert list(elsewhere.iterdir()) == []


def test_a_lock_dir_open_to_others_is_narrowed_to_0700(lock_dir, claimed):
    lock_dir.mkdir()
    os.chmod(lock_dir, 0o777)
    claimed.append(claim_domain_id())
    assert stat.S_IMODE(os.lstat(lock_dir).st_mode) == 0o700


def test_two_claims_get_two_domains_and_a_released_one_is_free_again(lock_dir, claimed):
    claimed.extend([claim_domain_id(), claim_domain_id()])
    assert claimed[0] != claimed[1]
    release_domain_id(claimed.pop(0))
    claimed.append(claim_domain_id())
    assert claimed[1] == _first_choice()
