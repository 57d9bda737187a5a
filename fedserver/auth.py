"""Who is calling, and what they may do: robot identities, credentials and the per-call policy.

A caller's identity always comes from a credential, never from a string it sends:

* ``mtls``: the subject CN of the client certificate the TLS handshake verified against the
  fleet's CA (``fedserver certs robot ID``); its OU is the role.
* ``token``: a per-robot bearer token (``authorization: Bearer fedrl_...`` metadata), issued by
  ``fedserver robots add ID``. Only its SHA-256 is stored, in the state database.
* ``none``: no authentication (an explicit, loudly logged choice for experiments on one
  machine): the identity is the ``client_id`` the caller names, and it may do anything.

Revocation (``fedserver robots revoke ID``) refuses every credential of ``ID`` issued before it:
its token and its certificates. It is read from the database by a running server within a
second, without a restart; the robot is re-admitted by issuing it a new credential.

Roles: a ``robot`` joins, uploads trained updates, leaves, downloads and reads the status, each
only as itself; an ``operator`` uploads the initial model, downloads, reads any robot's status
and may remove a robot from the open round (``Leave`` with its id). Tokens are random 256-bit
secrets, so one SHA-256 (not a slow password hash) is the right check: it costs about a
microsecond per call.
"""

from __future__ import annotations

import contextlib
import hashlib
import secrets
import sqlite3
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from fedrl.ids import ID_RULE, is_valid_id
from fedserver.errors import PermissionDeniedError, UnauthenticatedError

ROLES = ("robot", "operator")
AuthMode = Literal["mtls", "token", "none"]
Action = Literal["join", "leave", "upload_trained", "upload_initial", "download", "status"]
TOKEN_PREFIX = "fedrl_"
_BEARER = "bearer "
_CERT_CACHE = 4096

_SCHEMA = """
CREATE TABLE IF NOT EXISTS identities (
    identity TEXT PRIMARY KEY,
    role TEXT NOT NULL,
    created REAL NOT NULL,
    revoked REAL
);
CREATE TABLE IF NOT EXISTS tokens (
    token_hash TEXT PRIMARY KEY,
    identity TEXT NOT NULL,
    created REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS credential_changes (
    id INTEGER PRIMARY KEY CHECK (id = 0),
    n INTEGER NOT NULL
);
INSERT OR IGNORE INTO credential_changes VALUES (0, 0);
""" + "".join(
    f"CREATE TRIGGER IF NOT EXISTS {table}_{op.lower()} AFTER {op} ON {table} "
    "BEGIN UPDATE credential_changes SET n = n + 1 WHERE id = 0; END;\n"
    for table in ("identities", "tokens")
    for op in ("INSERT", "UPDATE", "DELETE")
)
"""The credential tables, and a counter that triggers bump on every change to them, whichever
program makes it. The state store commits to the same database file many times a second, so
``PRAGMA data_version`` alone cannot tell a running server that the credentials changed:
without the counter it re-read every token twice a second (4 ms for 1,000 robots, 43 ms for
10,000, on the event loop)."""


def check_identity(value: str) -> None:
    """Raise ``ValueError`` unless ``value`` is a valid robot id."""
    if not is_valid_id(value):
        raise ValueError(f"identity {value!r} is invalid: use {ID_RULE}")


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


@dataclass(frozen=True)
class Identity:
    """An authenticated caller."""

    id: str
    role: str
    method: AuthMode


@dataclass(frozen=True)
class PeerCertificate:
    """What the server needs from a verified client certificate."""

    identity: str
    """The subject CN."""
    role: str
    """The subject OU (``robot`` unless it says ``operator``)."""
    not_before: float
    """Issue time (Unix seconds): certificates issued before a revocation are refused."""


@dataclass(frozen=True)
class IdentityRecord:
    """A row of ``fedserver robots list``."""

    identity: str
    role: str
    created: float
    revoked: float | None
    has_token: bool
    last_seen: float | None


@dataclass(frozen=True)
class _Snapshot:
    tokens: dict[str, tuple[str, float]]  # token hash -> (identity, created)
    roles: dict[str, str]
    revoked: dict[str, float]
    generation: int | None = None


class CredentialDB:
    """The credential tables of a state directory's ``state.db`` (its own connection, so the
    ``robots`` commands can change them while the server runs)."""

    def __init__(self, state_dir: Path, *, create: bool = True) -> None:
        """``create=False``: refuse (``ValueError``) a directory without a ``state.db``,
        rather than create one (an admin command given a mistyped ``--state-dir``)."""
        if not create and not (state_dir / "state.db").is_file():
            raise ValueError(
                f"{state_dir} is not a state directory (no state.db): check --state-dir "
                "(`fedserver robots add` or the server creates one)"
            )
        state_dir.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(
            state_dir / "state.db", isolation_level=None, check_same_thread=False, timeout=30
        )
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(_SCHEMA)

    def close(self) -> None:
        self._db.close()

    def add(self, identity: str, role: str = "robot") -> str:
        """Register ``identity`` (or rotate its token); returns the new token (shown once)."""
        check_identity(identity)
        if role not in ROLES:
            raise ValueError(f"role must be one of {', '.join(ROLES)}, got {role!r}")
        token = TOKEN_PREFIX + secrets.token_urlsafe(32)
        now = time.time()
        with self._transaction():
            self._db.execute(
                "INSERT INTO identities VALUES (?, ?, ?, NULL) "
                "ON CONFLICT(identity) DO UPDATE SET role = excluded.role",
                (identity, role, now),
            )
            self._db.execute("DELETE FROM tokens WHERE identity = ?", (identity,))
            self._db.execute(
                "INSERT INTO tokens VALUES (?, ?, ?)", (hash_token(token), identity, now)
            )
        return token

    def revoke(self, identity: str) -> bool:
        """Refuse every credential of ``identity`` issued until now (token and certificates).
        An identity never registered is recorded as revoked too (a certificate issued for it
        is refused); returns whether it was known: registered, or seen by the server."""
        check_identity(identity)
        with self._transaction():
            known = self._db.execute(
                "SELECT 1 FROM identities WHERE identity = ?", (identity,)
            ).fetchone() is not None or self._has_joined(identity)
            self._db.execute(
                "INSERT INTO identities VALUES (?, 'robot', ?, ?) "
                "ON CONFLICT(identity) DO UPDATE SET revoked = excluded.revoked",
                (identity, time.time(), time.time()),
            )
        return known

    @contextlib.contextmanager
    def _transaction(self) -> Iterator[None]:
        """A ``with`` block as one write transaction (BEGIN IMMEDIATE ... COMMIT/ROLLBACK)."""
        self._db.execute("BEGIN IMMEDIATE")
        try:
            yield
            self._db.execute("COMMIT")
        except BaseException:
            self._db.execute("ROLLBACK")
            raise

    def _has_clients(self) -> bool:
        """Whether the state has the server's client registry (it has once a server ran)."""
        return (
            self._db.execute(
                "SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'clients'"
            ).fetchone()
            is not None
        )

    def _has_joined(self, identity: str) -> bool:
        """Whether the server's client registry (if the state has one) knows ``identity``."""
        return self._has_clients() and (
            self._db.execute("SELECT 1 FROM clients WHERE client_id = ?", (identity,)).fetchone()
            is not None
        )

    def records(self) -> list[IdentityRecord]:
        has_clients = self._has_clients()
        seen = "(SELECT last_seen FROM clients c WHERE c.client_id = i.identity)"
        rows = self._db.execute(
            "SELECT identity, role, created, revoked, "
            "EXISTS (SELECT 1 FROM tokens t WHERE t.identity = i.identity AND t.created > "
            "COALESCE(i.revoked, 0)), "
            f"{seen if has_clients else 'NULL'} FROM identities i ORDER BY identity"
        ).fetchall()
        return [IdentityRecord(r[0], r[1], r[2], r[3], bool(r[4]), r[5]) for r in rows]

    def data_version(self) -> int:
        """Changes whenever another connection committed to the database (any table)."""
        return int(self._db.execute("PRAGMA data_version").fetchone()[0])

    def generation(self) -> int | None:
        """Changes whenever the credential tables changed (see ``_SCHEMA``); None if the
        counter is gone (a hand-edited database): then only a full re-read can tell."""
        try:
            row = self._db.execute("SELECT n FROM credential_changes WHERE id = 0").fetchone()
        except sqlite3.OperationalError:
            return None
        return None if row is None else int(row[0])

    def snapshot(self) -> _Snapshot:
        """Every token and identity, read in one transaction with the generation they are."""
        self._db.execute("BEGIN")
        try:
            generation = self.generation()
            tokens = {
                str(h): (str(i), float(c))
                for h, i, c in self._db.execute("SELECT token_hash, identity, created FROM tokens")
            }
            roles: dict[str, str] = {}
            revoked: dict[str, float] = {}
            for identity, role, when in self._db.execute(
                "SELECT identity, role, revoked FROM identities"
            ):
                roles[str(identity)] = str(role)
                if when is not None:
                    revoked[str(identity)] = float(when)
        finally:
            self._db.execute("COMMIT")
        return _Snapshot(tokens, roles, revoked, generation)


class Authenticator:
    """Turns a call's credentials into an :class:`Identity` (see the module docstring)."""

    def __init__(
        self,
        mode: AuthMode,
        db: CredentialDB | None = None,
        *,
        parse_certificate: Callable[[bytes], PeerCertificate] | None = None,
    ) -> None:
        if mode != "none" and db is None:
            raise ValueError(f"auth mode {mode!r} needs the credential database")
        if mode == "mtls" and parse_certificate is None:
            raise ValueError("auth mode 'mtls' needs a certificate parser")
        self.mode = mode
        self._db = db
        self._parse = parse_certificate
        self._version = -1
        self._snap = _Snapshot({}, {}, {})
        self._certs: OrderedDict[bytes, PeerCertificate] = OrderedDict()
        self._revoked: set[str] = set()
        self.refresh()
        self._revoked.clear()  # revoked before this server started: see revocations()

    def close(self) -> None:
        if self._db is not None:
            self._db.close()

    def refresh(self) -> None:
        """Re-read the credentials if they changed (two one-row queries otherwise)."""
        if self._db is None:
            return
        version = self._db.data_version()
        if version == self._version:
            return
        self._version = version
        generation = self._db.generation()
        if generation is not None and generation == self._snap.generation:
            return  # another table changed (the state store's commits)
        old = self._snap.revoked
        self._snap = self._db.snapshot()
        self._revoked |= {i for i, t in self._snap.revoked.items() if old.get(i) != t}

    def take_revoked(self) -> set[str]:
        """Identities revoked since the last call (the server deregisters them)."""
        revoked, self._revoked = self._revoked, set()
        return revoked

    def give_back_revoked(self, identities: set[str]) -> None:
        """Identities :meth:`take_revoked` returned whose deregistration failed (a disk
        error): the next call returns them again."""
        self._revoked |= identities

    def revocations(self) -> dict[str, float]:
        """Every revoked identity, with when it was revoked (seconds since the epoch)."""
        return dict(self._snap.revoked)

    def identify(self, token: str | None, peer_cert: bytes | None) -> Identity:
        """The caller's identity; raises ``UnauthenticatedError`` / ``PermissionDeniedError``.

        ``token`` is the bearer token sent (or None), ``peer_cert`` the PEM of the verified
        client certificate (mTLS). In mode ``none`` the identity is anonymous: ``authorize``
        then lets the call act as whatever client id it names."""
        if self.mode == "none":
            return Identity("", "robot", "none")
        if self.mode == "mtls":
            return self._from_certificate(peer_cert)
        return self._from_token(token)

    def _from_certificate(self, pem: bytes | None) -> Identity:
        if not pem:
            raise UnauthenticatedError("no client certificate: this server requires mTLS")
        cached = self._certs.get(pem)
        if cached is None:
            if self._parse is None:
                raise UnauthenticatedError("this server does not accept client certificates")
            try:
                cached = self._parse(pem)
            except ValueError as exc:
                raise UnauthenticatedError(f"unusable client certificate: {exc}") from exc
            self._certs[pem] = cached
            if len(self._certs) > _CERT_CACHE:
                self._certs.popitem(last=False)
        self._check_revoked(cached.identity, cached.not_before)
        return Identity(cached.identity, cached.role, "mtls")

    def _from_token(self, token: str | None) -> Identity:
        if not token:
            raise UnauthenticatedError(
                "no credential: send this robot's token ([server] token_file; "
                "issued by `fedserver robots add ID`)"
            )
        digest = hash_token(token)
        entry = self._snap.tokens.get(digest)
        if entry is None:
            self.refresh()  # a token issued a moment ago works at once (a cheap query)
            entry = self._snap.tokens.get(digest)
        if entry is None:
            raise UnauthenticatedError("the token is not valid (unknown, or replaced by a newer)")
        identity, issued = entry
        self._check_revoked(identity, issued)
        return Identity(identity, self._snap.roles.get(identity, "robot"), "token")

    def _check_revoked(self, identity: str, issued: float) -> None:
        revoked = self._snap.revoked.get(identity)
        if revoked is not None and issued <= revoked:
            raise PermissionDeniedError(
                f"the credential of {identity!r} was revoked; the operator must issue a new one"
            )


def bearer_token(value: str | None) -> str | None:
    """The token of an ``authorization: Bearer TOKEN`` header value (None if absent)."""
    if value is None:
        return None
    if value[: len(_BEARER)].lower() == _BEARER:
        return value[len(_BEARER) :].strip()
    return None


def authorize(identity: Identity, action: Action, requested: str) -> str:
    """The client id ``identity`` acts as for ``action`` on ``requested`` (a request's
    ``client_id``, empty for "myself"); raises ``PermissionDeniedError`` when not allowed."""
    if identity.method == "none":
        return requested
    target = requested or identity.id
    if identity.role == "operator":
        if action in ("join", "upload_trained"):
            raise PermissionDeniedError(
                f"{identity.id!r} holds an operator credential: operators do not train; "
                "give the robot its own credential"
            )
        return target
    if action == "upload_initial":
        raise PermissionDeniedError(
            "the initial model comes from the operator (fedserver --initial-model, or an "
            "operator credential), never from a robot"
        )
    if target != identity.id:
        raise PermissionDeniedError(
            f"the credential is for {identity.id!r}, but the request names {requested!r}: "
            "a robot acts only as itself"
        )
    return target
