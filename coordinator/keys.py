"""CURVE keys: the key directory of `coordinator keys init|add-client|set-permission|list|revoke`, and the
authenticator through which `coordinator serve --keys DIR` lets in exactly its authorized clients.

A key directory (default `keys/`) holds, in `zmq.auth`'s certificate format:

    server.key               the coordinator's public key: every client gets a copy (--server-key)
    server.key_secret        the coordinator's keypair; it never leaves the coordinator's machine
    clients/NAME.key_secret  the keypair issued to client NAME (a worker host, a person running
                             `pbrl`): handed to that client alone (--client-key)
    clients/NAME.key         its public half
    authorized/NAME.key      the public keys the coordinator lets in; `revoke NAME` removes one.
                             Its `metadata` section holds the key's permission (`permission = "worker"`,
                             "user" or "admin", `coordinator.access`); a file without one (every
                             key issued before permissions existed) is a "user" key

Permissions: `add-client NAME --permission worker|user|admin` (default user) writes the permission into
authorized/NAME.key; `set-permission NAME PERMISSION` rewrites that file in place (same key, new permission: how an
operator migrates a worker key issued before permissions existed), `list` shows each client's permission.
The ZMQ "User-Id" of every message on a connection is the client's public key
(`Authenticator.curve_user_id`), and the coordinator asks for each message who that key is now
(`Authenticator.who`: its name and permission as DIR/authorized/ says, the directory looked at every
`RECHECK_S` and its certificates read again only when it changed). So a permission follows the key,
not the name: a changed permission counts within `RECHECK_S` on connections already open, and a
revoked or replaced key has none from then on, even on its open connection. A permission that is not
one of the three refuses the key, logged.

Secret files are written 0600, into directories created 0700; a keypair is written in a private
temporary directory and renamed into place, so that no secret is ever readable by others and an
interrupted command leaves no half-written pair.

The authenticator reads authorized/ afresh at every CURVE handshake: `add-client` and `revoke`
apply without a restart. A revoked key's connection already open stays up until it closes, but
every message on it is refused (`forbidden`: its permission is unknown). Every refusal is logged at
WARNING with the peer's address and the key it offered (pyzmq logs them at DEBUG).

Imports zmq, `contract.protocol` and `coordinator.access`. Workers read their keys with `protocol.CurveKeys` (they may
import only the protocol from here), so the certificate parser lives there.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import re
import tempfile
import time
from pathlib import Path
from typing import Callable

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator
from zmq.utils import z85

from contract.protocol import read_certificate
from coordinator.access import DEFAULT_PERMISSION, Permission

log = logging.getLogger(__name__)

DEFAULT_KEYS_DIR = "keys"
SERVER_KEY = "server.key"
SERVER_SECRET = "server.key_secret"
CLIENTS = "clients"
AUTHORIZED = "authorized"

_CLIENT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")


class KeysError(ValueError):
    """A key directory that cannot be used or changed as asked; the message says why and what to do."""


class BadClientName(KeysError):
    """A client name that cannot be a file name of the key directory."""


class BadPermission(KeysError):
    """A permission that is not one of `coordinator.access.Permission`."""


@dataclasses.dataclass(frozen=True)
class ClientKey:
    """A client of a key directory, as `coordinator keys list` shows it."""

    name: str
    authorized: bool
    """whether authorized/NAME.key exists: False for a revoked client"""
    public_key: str
    """Z85 text; what the coordinator's log names when it refuses or admits the client"""
    permission: str = "-"
    """its permission (authorized/NAME.key's), "-" for a revoked client, or why it cannot be read"""


def init_keys(keys_dir: str | os.PathLike, force: bool = False) -> Path:
    """Create the server keypair and the empty clients/ and authorized/; returns server.key's path.

    An existing server key is replaced only with `force`: every client then needs the new one.
    """
    root = Path(keys_dir)
    existing = [root / name for name in (SERVER_KEY, SERVER_SECRET) if (root / name).exists()]
    if existing and not force:
        raise KeysError(f"{existing[0]} exists: {root} already has a server key. Give --force to replace it "
                        f"(every client then needs the new {SERVER_KEY})")
    root.mkdir(mode=0o700, parents=True, exist_ok=True)
    (root / AUTHORIZED).mkdir(exist_ok=True)
    (root / CLIENTS).mkdir(mode=0o700, exist_ok=True)
    _create_keypair(root, "server")
    return root / SERVER_KEY


def add_client(keys_dir: str | os.PathLike, name: str, force: bool = False,
               permission: Permission | str = DEFAULT_PERMISSION) -> Path:
    """Issue client NAME a keypair and authorize it with `permission`; returns the secret file to hand to
    the client.

    An existing NAME gets a new keypair only with `force` (its old key is then refused).
    """
    root = _initialized(keys_dir)
    _check_name(name)
    permission = _check_permission(permission)
    secret = root / CLIENTS / f"{name}.key_secret"
    authorized = root / AUTHORIZED / f"{name}.key"
    if (secret.exists() or authorized.exists()) and not force:
        raise KeysError(f"a client named {name!r} exists in {root}: choose another name, or give --force to issue "
                        "it a new keypair (its old one is then refused)")
    public, secret = _create_keypair(root / CLIENTS, name)
    _write_authorized(authorized, read_certificate(public)[0], permission)
    return secret


def set_permission(keys_dir: str | os.PathLike, name: str, permission: Permission | str) -> Permission:
    """Give authorized client NAME `permission`, keeping its key (it counts from the client's next
    connection); returns its previous permission."""
    root = _initialized(keys_dir)
    _check_name(name)
    permission = _check_permission(permission)
    authorized = root / AUTHORIZED / f"{name}.key"
    public, _ = _read_key_file(authorized, f"no authorized client named {name!r} in {root / AUTHORIZED} "
                                           f"(`coordinator keys list --dir {root}` shows the clients)")
    try:
        before = read_permission(authorized)
    except ValueError:
        before = None
    _write_authorized(authorized, public, permission)
    return before


def read_permission(path: str | os.PathLike) -> Permission:
    """The permission in a certificate's `metadata` section (`permission = "worker"`); `DEFAULT_PERMISSION` when it
    has none. Raises OSError for an unreadable file, ValueError for a permission that is not one."""
    section = None
    with open(path, "rb") as f:
        for line in f:
            text = line.decode(errors="replace").rstrip()
            if not text.strip() or text.lstrip().startswith("#"):
                continue
            if not text[0].isspace():
                section = text.strip()
                continue
            key, sep, value = text.partition("=")
            # "role" is how key directories made before the permission had its name spell it
            if section == "metadata" and sep and key.strip() in ("permission", "role"):
                value = value.strip().strip("\"'")
                try:
                    return Permission(value)
                except ValueError:
                    raise ValueError(f"{os.fspath(path)}: permission {value!r} is not one of "
                                     f"{', '.join(map(str, Permission))}") from None
    return DEFAULT_PERMISSION


def revoke_client(keys_dir: str | os.PathLike, name: str) -> None:
    """Remove NAME from authorized/ (its keypair stays in clients/, so `list` shows it revoked)."""
    root = _initialized(keys_dir)
    _check_name(name)
    try:
        (root / AUTHORIZED / f"{name}.key").unlink()
    except FileNotFoundError:
        raise KeysError(f"no authorized client named {name!r} in {root / AUTHORIZED} "
                        f"(`coordinator keys list --dir {root}` shows the clients)") from None


def list_clients(keys_dir: str | os.PathLike) -> list[ClientKey]:
    """Every client issued here or authorized here, by name."""
    root = _initialized(keys_dir)
    authorized = {path.name.removesuffix(".key"): path for path in (root / AUTHORIZED).glob("*.key")}
    issued = {path.name.removesuffix(".key"): path for path in (root / CLIENTS).glob("*.key")}
    clients = []
    for name in sorted(authorized.keys() | issued.keys()):
        try:
            public_key = read_certificate(authorized.get(name) or issued[name])[0].decode()
        except (OSError, ValueError) as error:
            public_key = f"unreadable: {error}"
        permission = "-"
        if name in authorized:
            try:
                permission = str(read_permission(authorized[name]))
            except (OSError, ValueError) as error:
                permission = f"unreadable: {error}"
        clients.append(ClientKey(name, name in authorized, public_key, permission))
    return clients


def load_server_keypair(keys_dir: str | os.PathLike) -> tuple[bytes, bytes]:
    """(public, secret) of the coordinator, Z85 text, from DIR/server.key_secret, checked to be a pair."""
    path = Path(keys_dir) / SERVER_SECRET
    public, secret = _read_key_file(path, f"{keys_dir} has no server key ({path} is missing): create one with "
                                          f"`coordinator keys init --dir {keys_dir}`")
    if secret is None:
        raise KeysError(f"{path} holds no secret key; it must be the {SERVER_SECRET} that `coordinator keys init` "
                        "wrote")
    if zmq.curve_public(secret) != public:
        raise KeysError(f"{path} is damaged: its public key is not the one of its secret key. Restore it, or run "
                        f"`coordinator keys init --dir {keys_dir} --force` and give every client the new {SERVER_KEY}")
    if not (Path(keys_dir) / AUTHORIZED).is_dir():
        raise KeysError(f"{keys_dir} has no {AUTHORIZED}/ directory of client keys; `coordinator keys init` makes it")
    return public, secret


def authorized_keys(keys_dir: str | os.PathLike) -> dict[bytes, str]:
    """Z85 public key -> client name, for every certificate in DIR/authorized/; unreadable ones are
    logged and skipped (they authorize nobody)."""
    return {public: name for public, (name, _) in authorized_clients(keys_dir).items()}


def authorized_clients(keys_dir: str | os.PathLike) -> dict[bytes, tuple[str, Permission]]:
    """Z85 public key -> (client name, permission), for every certificate in DIR/authorized/; unreadable
    ones, and ones with a permission that is not one, are logged and skipped (they authorize nobody)."""
    keys = {}
    for path in sorted((Path(keys_dir) / AUTHORIZED).glob("*.key")):
        try:
            public, _ = read_certificate(path)
            permission = read_permission(path)
        except (OSError, ValueError) as error:
            log.error("ignoring %s: %s", path, error)
            continue
        keys[public] = (path.name.removesuffix(".key"), permission)
    return keys


class RefusalLog:
    """Warnings about refused connections, at most `per_window` lines every `window_s`: a flood of
    refused handshakes costs a few lines, then one saying how many more were not logged."""

    def __init__(self, logger: logging.Logger, per_window: int = 20, window_s: float = 10.0,
                 clock: Callable[[], float] = time.monotonic):
        self.logger, self.per_window, self.window_s, self.clock = logger, per_window, window_s, clock
        self._started, self._logged, self._dropped = -math.inf, 0, 0

    def warning(self, message: str, *args: object) -> None:
        now = self.clock()
        if now - self._started >= self.window_s:
            if self._dropped:
                self.logger.warning("%d more refused connections in %g s were not logged", self._dropped,
                                    self.window_s)
            self._started, self._logged, self._dropped = now, 0, 0
        if self._logged < self.per_window:
            self._logged += 1
            self.logger.warning(message, *args)
        else:
            self._dropped += 1


RECHECK_S = 0.5
"""how often, at most, the coordinator looks whether DIR/authorized/ changed (a revoked key loses
its permission on its open connections within this long)"""


class Authenticator(ThreadAuthenticator):
    """pyzmq's ZAP handler thread, admitting the CURVE clients whose key is in DIR/authorized/.

    Start it before the CURVE socket binds: libzmq admits every client that knows the server key
    when no ZAP handler is running. It serves the sockets of the context it is given.
    """

    def __init__(self, context: zmq.Context, keys_dir: str | os.PathLike):
        super().__init__(context)
        self.keys_dir = Path(keys_dir)
        self._peer_address = "an unknown address"
        self.clients: dict[str, tuple[str, Permission]] = {}
        """Z85 public key -> (name, permission) of every authorized key, as DIR/authorized/ was last
        read: at each handshake, and by `who` when the directory changed"""
        self._names: dict[str, str] = {}
        """Z85 public key -> name of every key admitted since the start, revoked ones included (for logs)"""
        self._read_listing: frozenset | None = None
        self._checked_at = -math.inf
        self._admitted: tuple[bytes, str] | None = None
        """(Z85 key, name) of the client the callback just admitted, for `curve_user_id`"""
        self._refusals = RefusalLog(log)
        # pyzmq asks a credentials provider `callback(domain, key)`; this object is its own.
        self.configure_curve_callback("*", credentials_provider=self)

    async def handle_zap_message(self, msg: list[bytes]) -> None:
        # The callback is not told who is connecting. ZAP requests are handled one at a time in this
        # thread, so the address of the one in hand is noted here (frame 3 of a ZAP request, RFC 27).
        if len(msg) > 3:
            self._peer_address = msg[3].decode(errors="replace")
        await super().handle_zap_message(msg)

    def callback(self, domain: str, client_key: bytes) -> bool:
        """Whether the client with this Z85 public key may connect; refusals are logged."""
        self._admitted = None
        try:
            self._read_clients()
            name, permission = self.clients.get(client_key.decode(), (None, None))
        except Exception:
            # An exception would end the authenticator's thread, and every later handshake would
            # wait forever for its answer: refuse this one and keep serving.
            log.exception("could not read the authorized keys in %s; refusing %s", self.keys_dir / AUTHORIZED,
                          self._peer_address)
            return False
        if name is None:
            self._refusals.warning("refused a connection from %s: its client key %s is not in %s (`coordinator "
                                   "keys add-client NAME` issues and authorizes a key)", self._peer_address,
                                   client_key.decode(), self.keys_dir / AUTHORIZED)
            return False
        self._names[client_key.decode()] = name
        self._admitted = (client_key, name)
        log.info("client %s (permission %s) connected from %s", name, permission, self._peer_address)
        return True

    def curve_user_id(self, client_public_key: bytes) -> str:
        """The ZMQ User-Id of an admitted client's connection: its Z85 public key, so that every
        message is known by the key that sent it, not by a name a new key may take (pyzmq calls this
        right after `callback` admitted the key, in the same thread)."""
        return z85.encode(client_public_key).decode()

    def who(self, user_id: str) -> tuple[str, Permission | None]:
        """(name, permission) of the key behind a connection's User-Id, as DIR/authorized/ says now:
        the permission is None for a key revoked (or replaced) since its handshake, which may then
        do nothing. Re-reads the certificates when the directory changed, looking (a listing, not a
        read) at most every `RECHECK_S`."""
        now = time.monotonic()
        if now - self._checked_at >= RECHECK_S:
            self._checked_at = now
            try:
                if self._listing() != self._read_listing:
                    self._read_clients()
            except OSError as error:  # keep the last reading; the next look tries again
                log.error("could not read the authorized keys in %s: %s", self.keys_dir / AUTHORIZED, error)
        found = self.clients.get(user_id)
        if found is None:
            return self._names.get(user_id, "?"), None
        return found

    def _listing(self) -> frozenset:
        """What identifies the directory's state: each file's name and inode (`coordinator keys`
        writes a certificate under a new name and renames it, so every change gives a new inode)."""
        with os.scandir(self.keys_dir / AUTHORIZED) as entries:
            return frozenset((entry.name, entry.inode()) for entry in entries)

    def _read_clients(self) -> None:
        # Listed first: a change made while the files are read is read again next time.
        listing = self._listing()
        self.clients = {key.decode(): client for key, client in authorized_clients(self.keys_dir).items()}
        self._read_listing = listing


def _read_key_file(path: Path, missing: str) -> tuple[bytes, bytes | None]:
    """`read_certificate(path)`, a KeysError saying `missing` when there is no such file, or why it
    cannot be read."""
    try:
        return read_certificate(path)
    except FileNotFoundError:
        raise KeysError(missing) from None
    except (OSError, ValueError) as error:
        raise KeysError(f"cannot read {path}: {error}") from None


def _initialized(keys_dir: str | os.PathLike) -> Path:
    root = Path(keys_dir)
    if not (root / SERVER_SECRET).exists():
        raise KeysError(f"{root} is not a key directory (no {SERVER_SECRET}): run `coordinator keys init --dir {root}` "
                        "first")
    return root


def _check_permission(permission: Permission | str) -> Permission:
    try:
        return Permission(permission)
    except ValueError:
        raise BadPermission(f"bad permission {permission!r}: one of {', '.join(map(str, Permission))}") from None


def _write_authorized(path: Path, public: bytes, permission: Permission) -> None:
    """authorized/NAME.key: the public key and its permission, in zmq's certificate format. Written under a
    name the authenticator ignores, then renamed: it never reads half a file."""
    partial = path.with_name(f".{path.name}.partial")
    partial.write_text(
        "#   ZeroMQ CURVE Public Certificate, authorized by `coordinator keys`\n"
        "#   permission: what this client may do (worker, user or admin);\n"
        "#   `coordinator keys set-permission` changes it\n"
        "\n"
        "metadata\n"
        f'    permission = "{permission}"\n'
        "curve\n"
        f'    public-key = "{public.decode()}"\n')
    os.replace(partial, path)


def _check_name(name: str) -> None:
    if not _CLIENT_NAME.fullmatch(name):
        raise BadClientName(f"bad client name {name!r}: use 1 to 64 letters, digits, '.', '_' or '-', starting with a "
                        "letter or digit (it becomes a file name)")


def _create_keypair(directory: Path, name: str) -> tuple[Path, Path]:
    """A new keypair as directory/NAME.key and directory/NAME.key_secret (0600), replacing any there."""
    # mkdtemp makes the directory 0700: the secret is private from its first byte.
    with tempfile.TemporaryDirectory(dir=directory, prefix=".new-") as private:
        public, secret = zmq.auth.create_certificates(private, name)
        os.chmod(secret, 0o600)
        os.replace(secret, directory / f"{name}.key_secret")
        os.replace(public, directory / f"{name}.key")
    return directory / f"{name}.key", directory / f"{name}.key_secret"
