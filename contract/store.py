"""Content-addressed blobs: the coordinator's checkpoint store and a worker's local checkpoint cache.

A blob is named by the SHA-256 of its content (64 lowercase hex digits) and lives at
`root/<first 2 digits>/<other 62 digits>`. It is written once, atomically (a temporary file in the
same directory, fsync, rename, fsync of the directory), so a process killed mid-write leaves
either the whole blob or nothing under its name; the temporary files it may leave behind
(`.tmp-*`) can be deleted whenever no process writes to the store. Every read re-hashes the
content, so a corrupted or truncated file is never handed out as a checkpoint.

Hashes arrive from the network, so a name is checked to be exactly 64 lowercase hex digits
before it is turned into a path: nothing else can name a file, let alone one outside `root`.

Not thread-safe by itself: the coordinator hands all its store work (verifying and writing uploads,
reading the blobs asked for) to one thread of its own (`Coordinator.blobs`), which keeps the writes
in order and the quota's count of bytes with a single writer; the loop only asks a blob's `size`.
The content given to `put` and `verify_put` may be any bytes-like buffer (the coordinator passes a
view of the received frame, not a copy of it).

This module knows nothing of what a blob holds (checking a checkpoint's format is
`policies.checkpoint`'s job), nor of the database or sockets. It imports the standard library
only, so that a worker's checkpoint cache can use `BlobCache` without pulling in the coordinator.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import tempfile
import threading
from pathlib import Path
from typing import Callable

log = logging.getLogger(__name__)

_SHA256_HEX = re.compile(r"[0-9a-f]{64}")


class StoreError(Exception):
    """Something is wrong with a blob; the message names it and says what to do."""


class InvalidHashError(StoreError, ValueError):
    """A string that is not a SHA-256 hex digest was given as a blob's name."""


class HashMismatchError(StoreError):
    """Content offered under a hash does not have that hash; nothing was stored."""

    def __init__(self, sha256: str, actual: str, size_bytes: int):
        super().__init__(sha256, actual, size_bytes)
        self.sha256, self.actual, self.size_bytes = sha256, actual, size_bytes

    def __str__(self) -> str:
        return (f"checkpoint {self.sha256}: the {self.size_bytes} bytes received hash to {self.actual}; "
                f"nothing was stored. The blob was damaged in transit or by its sender: send it again.")


DEFAULT_STORE_QUOTA_BYTES = 100 * 1024**3
"""`coordinator serve --store-quota`'s default: 100 GiB of checkpoints"""


class StoreFullError(StoreError):
    """Storing a blob would take the store over its quota; nothing was stored."""


class BlobNotFoundError(StoreError, LookupError):
    """No blob of that hash is stored."""


class CorruptBlobError(StoreError):
    """A stored blob's content no longer matches its name (bit rot, a truncated file, tampering)."""

    def __init__(self, sha256: str, path: Path, remedy: str):
        super().__init__(sha256, path, remedy)
        self.sha256, self.path, self.remedy = sha256, path, remedy

    def __str__(self) -> str:
        return f"checkpoint {self.sha256} is corrupt: the content of {self.path} does not match its hash. {self.remedy}"


def sha256_hex(data: bytes) -> str:
    """The name of `data` in a store: its SHA-256 as 64 lowercase hex digits."""
    return hashlib.sha256(data).hexdigest()


def check_sha256(sha256: object) -> str:
    """`sha256` if it is a valid blob name (64 lowercase hex digits), else InvalidHashError."""
    if not isinstance(sha256, str) or not _SHA256_HEX.fullmatch(sha256):
        shown = repr(sha256) if len(repr(sha256)) <= 80 else repr(sha256)[:80] + "..."
        raise InvalidHashError(f"{shown} is not a checkpoint hash (64 lowercase hex digits of SHA-256)")
    return sha256


class BlobStore:
    """The coordinator's store: blobs by SHA-256 under `root`, verified on every read."""

    _CORRUPT_REMEDY = ("Delete the file; the checkpoint is usable again once a worker that still holds it "
                       "uploads it, otherwise re-run the task that produced it.")

    def __init__(self, root: Path, create: bool = True):
        """A store at `root`, created (with its parents) if missing, unless `create` is False: then only
        checked, so that a caller can refuse a bad store before it creates anything else. StoreError
        (one line: what is wrong, what to do) when `root` is a file or cannot be written."""
        self.root = Path(root)
        # The nearest part of the path that exists decides: it must be a writable directory. access(2)
        # answers EROFS (read-only mount) and EPERM (immutable) to root too, who ignores the mode bits.
        existing = self.root
        while not existing.exists() and existing != existing.parent:
            existing = existing.parent
        if existing == self.root and not self.root.is_dir():
            raise StoreError(f"the checkpoint store {self.root} is a file, not a directory: give a directory "
                             "(created if missing)")
        if not existing.is_dir():
            raise StoreError(f"cannot create the checkpoint store {self.root}: {existing} is a file, not a directory; "
                             "give another path")
        if not os.access(existing, os.W_OK | os.X_OK):
            what = (f"the checkpoint store {self.root} is not writable" if existing == self.root else
                    f"cannot create the checkpoint store {self.root}: {existing} is not writable")
            raise StoreError(f"{what} (a read-only file system or permissions): give a writable directory")
        if create:
            try:
                self.root.mkdir(parents=True, exist_ok=True)
            except OSError as error:  # a file system that refuses it (/proc, a full disk, ...)
                raise StoreError(f"cannot create the checkpoint store {self.root}: {error.strerror}; give a writable "
                                 "directory") from None

    def path(self, sha256: str) -> Path:
        """Where the blob named `sha256` is (or would be) kept."""
        check_sha256(sha256)
        return self.root / sha256[:2] / sha256[2:]

    def has(self, sha256: str) -> bool:
        """Whether a blob of that name is stored (its content is checked by `get`, not here)."""
        return self.path(sha256).is_file()

    def size(self, sha256: str) -> int:
        """Bytes of the blob named `sha256` as stored, 0 when there is none (one stat, no read)."""
        try:
            return self.path(sha256).stat().st_size
        except FileNotFoundError:
            return 0

    def put(self, data: bytes) -> str:
        """Store `data` and return its hash; storing the same content again writes nothing."""
        sha256 = sha256_hex(data)
        self._write(sha256, data)
        return sha256

    def verify_put(self, sha256: str, data: bytes) -> None:
        """Store `data` claimed to have hash `sha256`, after checking the claim (HashMismatchError)."""
        check_sha256(sha256)
        actual = sha256_hex(data)
        if actual != sha256:
            raise HashMismatchError(sha256, actual, len(data))
        self.check_room(sha256, len(data))
        self._write(sha256, data)

    # --- the quota (`coordinator serve --store-quota`) ------------------------------------------------

    quota_bytes: int | None = None
    """the most bytes of blobs the store may hold; None (a worker's cache, tests): no limit"""
    _used_bytes: int = 0
    _count_lock = threading.Lock()
    """guards `_used_bytes`: the blob thread writes while the loop deletes pruned versions"""

    def set_quota(self, quota_bytes: int | None) -> None:
        """Limit the store to `quota_bytes` of blobs (None: no limit), counting what it holds now."""
        self.quota_bytes = quota_bytes
        self._used_bytes = sum(entry.stat().st_size for folder in self.root.glob("??") if folder.is_dir()
                               for entry in os.scandir(folder) if entry.is_file() and not entry.name.startswith("."))

    @property
    def used_bytes(self) -> int:
        """Bytes of blobs stored, as counted since `set_quota` (0 without a quota)."""
        return self._used_bytes

    def check_room(self, sha256: str, size_bytes: int) -> None:
        """StoreFullError unless a blob of `size_bytes` named `sha256` fits the quota (one already stored fits)."""
        if self.quota_bytes is None or self._used_bytes + size_bytes <= self.quota_bytes or self.has(sha256):
            return
        raise StoreFullError(f"the checkpoint store {self.root} is full: it holds {self._used_bytes:,} bytes of its "
                             f"quota of {self.quota_bytes:,} (coordinator serve --store-quota), and this checkpoint "
                             f"of {size_bytes:,} bytes was not stored; the operator must raise the quota or free space")

    def delete(self, sha256: str) -> int:
        """Remove the blob named `sha256` (a spread job's superseded version, `coordinator.phases`); the
        bytes freed, 0 if there was none. Safe beside the blob thread's writes of other blobs."""
        path = self.path(sha256)
        try:
            size = path.stat().st_size
            path.unlink()
        except FileNotFoundError:
            return 0
        with self._count_lock:
            self._used_bytes -= size
        return size

    def get(self, sha256: str) -> bytes:
        """The blob named `sha256`, re-hashed: BlobNotFoundError, or CorruptBlobError if it no longer matches."""
        path = self.path(sha256)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise BlobNotFoundError(f"checkpoint {sha256} is not in the store at {self.root}") from None
        if sha256_hex(data) != sha256:
            raise CorruptBlobError(sha256, path, self._CORRUPT_REMEDY)
        return data

    def _write(self, sha256: str, data: bytes) -> None:
        path = self.path(sha256)
        # The name promises the content, so an intact existing blob is left alone, but a damaged one
        # is replaced: uploading a checkpoint again is how a corrupt copy gets repaired.
        try:
            if sha256_hex(path.read_bytes()) == sha256:
                return
        except FileNotFoundError:
            pass
        path.parent.mkdir(exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            # Concurrent writers of the same blob both rename files of identical content: either wins.
            replaced = path.stat().st_size if path.exists() else 0
            os.replace(tmp, path)
            with self._count_lock:
                self._used_bytes += len(data) - replaced
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        # The rename is durable only once the directory entry is on disk, so that a blob recorded
        # in the database after this returns survives a power loss.
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


class BlobCache(BlobStore):
    """A worker's local copy of the checkpoints it uses. Same layout and checks as `BlobStore`, but a
    cached blob found corrupt is deleted, so the caller can simply fetch it again."""

    _CORRUPT_REMEDY = "It was deleted from the cache; fetch it again from the coordinator."

    def get(self, sha256: str) -> bytes:
        """The cached blob: BlobNotFoundError, or CorruptBlobError after deleting a corrupt copy."""
        try:
            return super().get(sha256)
        except CorruptBlobError as e:
            e.path.unlink(missing_ok=True)
            log.warning("%s", e)
            raise

    def get_or_fetch(self, sha256: str, fetch: Callable[[str], bytes]) -> bytes:
        """The blob from the cache, or else from `fetch(sha256)`, verified and cached.

        A corrupt cached copy is deleted and fetched again; fetched bytes that do not match the
        hash raise HashMismatchError, naming the checkpoint, and are not cached.
        """
        try:
            return self.get(sha256)
        except (BlobNotFoundError, CorruptBlobError):
            pass
        data = fetch(sha256)
        self.verify_put(sha256, data)
        return data
