"""The content-addressed blob store and a worker's cache: written once, verified on every read,
names that cannot escape the store's directory."""

import hashlib
import subprocess
import sys

import pytest

from contract.store import (
    BlobCache, BlobNotFoundError, BlobStore, CorruptBlobError, HashMismatchError, InvalidHashError, sha256_hex,
)

DATA = b"\x93NUMPY not really a checkpoint" * 100


@pytest.fixture
def store(tmp_path):
    return BlobStore(tmp_path / "store")


def stored_files(root):
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())


def test_root_is_created(tmp_path):
    BlobStore(tmp_path / "a" / "b")
    assert (tmp_path / "a" / "b").is_dir()


def test_put_get_round_trip(store):
    sha = store.put(DATA)
    assert sha == hashlib.sha256(DATA).hexdigest() == sha256_hex(DATA)
    assert store.has(sha)
    assert store.get(sha) == DATA
    assert stored_files(store.root) == [f"{sha[:2]}/{sha[2:]}"]


def test_empty_blob_round_trips(store):
    assert store.get(store.put(b"")) == b""


def test_put_is_idempotent(store):
    sha = store.put(DATA)
    mtime = store.path(sha).stat().st_mtime_ns
    assert store.put(DATA) == sha
    store.verify_put(sha, DATA)
    assert store.path(sha).stat().st_mtime_ns == mtime  # not rewritten
    assert stored_files(store.root) == [f"{sha[:2]}/{sha[2:]}"]


def test_missing_blob(store):
    sha = sha256_hex(b"never stored")
    assert not store.has(sha)
    with pytest.raises(BlobNotFoundError, match=sha):
        store.get(sha)


@pytest.mark.parametrize("damage", ["flip", "truncate", "empty", "append"])
def test_corruption_is_detected_and_names_the_checkpoint(store, damage):
    sha = store.put(DATA)
    path = store.path(sha)
    damaged = {"flip": DATA[:10] + bytes([DATA[10] ^ 1]) + DATA[11:], "truncate": DATA[:-1], "empty": b"",
               "append": DATA + b"\x00"}[damage]
    path.write_bytes(damaged)
    with pytest.raises(CorruptBlobError) as info:
        store.get(sha)
    assert info.value.sha256 == sha and info.value.path == path
    assert sha in str(info.value) and str(path) in str(info.value) and "upload" in str(info.value)
    assert path.read_bytes() == damaged  # the store keeps it until repaired


def test_putting_the_content_again_repairs_a_corrupt_blob(store):
    sha = store.put(DATA)
    store.path(sha).write_bytes(DATA[:5])
    store.verify_put(sha, DATA)
    assert store.get(sha) == DATA


@pytest.mark.parametrize("name", [
    "../etc/passwd", "../" * 10 + "etc/passwd", "/etc/passwd", "ab/../../cd", "AB" * 32, "ab" * 31, "ab" * 33,
    "g" * 64, "ab" * 32 + "\n", " " + "ab" * 31 + "a", "", "ab" * 16 + "/" + "ab" * 15 + "a", "..", 42, None,
    b"ab" * 32,
])
def test_bad_hash_strings_are_rejected(store, name):
    for call in (store.get, store.has, store.path, lambda n: store.verify_put(n, DATA)):
        with pytest.raises(InvalidHashError, match="64 lowercase hex"):
            call(name)
    assert stored_files(store.root) == []


def test_claimed_hash_mismatch_is_rejected_and_nothing_stored(store):
    claimed = sha256_hex(b"something else")
    with pytest.raises(HashMismatchError) as info:
        store.verify_put(claimed, DATA)
    assert info.value.sha256 == claimed and info.value.actual == sha256_hex(DATA)
    assert claimed in str(info.value) and "nothing was stored" in str(info.value)
    assert not store.has(claimed) and not store.has(sha256_hex(DATA))
    assert stored_files(store.root) == []


def test_verify_put_stores_a_correct_claim(store):
    sha = sha256_hex(DATA)
    store.verify_put(sha, DATA)
    assert store.get(sha) == DATA


def test_cache_deletes_a_corrupt_blob(tmp_path):
    cache = BlobCache(tmp_path / "cache")
    sha = cache.put(DATA)
    cache.path(sha).write_bytes(DATA[:-7])
    with pytest.raises(CorruptBlobError, match="fetch it again") as info:
        cache.get(sha)
    assert sha in str(info.value)
    assert not cache.has(sha)
    with pytest.raises(BlobNotFoundError):
        cache.get(sha)


def test_cache_fetches_missing_and_corrupt_blobs_again(tmp_path):
    cache = BlobCache(tmp_path / "cache")
    sha = sha256_hex(DATA)
    fetched = []

    def fetch(name):
        fetched.append(name)
        return DATA

    assert cache.get_or_fetch(sha, fetch) == DATA  # missing: fetched and cached
    assert cache.get_or_fetch(sha, fetch) == DATA  # cached: not fetched
    cache.path(sha).write_bytes(b"rot")
    assert cache.get_or_fetch(sha, fetch) == DATA  # corrupt: deleted and fetched again
    assert fetched == [sha, sha]
    assert cache.get(sha) == DATA


def test_cache_refuses_fetched_bytes_that_do_not_match(tmp_path):
    cache = BlobCache(tmp_path / "cache")
    sha = sha256_hex(DATA)
    with pytest.raises(HashMismatchError, match=sha):
        cache.get_or_fetch(sha, lambda name: DATA[:-1])
    assert not cache.has(sha)


def test_store_imports_nothing_beyond_the_standard_library():
    probe = ("import sys, contract.store; "
             "print(sorted(m for m in ('numpy', 'msgpack', 'zmq', 'torch', 'sqlalchemy') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
