"""Local accounts and console sessions.

Accounts file (JSON, written by :func:`add_account`)::

    {"version": 1, "accounts": [
        {"username": "alice", "role": "operator", "password_hash": "$argon2id$v=19$..."},
        {"username": "bob", "role": "viewer", "password_hash": "$argon2id$..."}]}

Passwords are hashed with argon2id (``argon2-cffi``'s ``PasswordHasher``,
its default parameters); a hash made with older parameters is re-hashed on
the next successful login. Roles: ``operator`` (watch and command) and
``viewer`` (watch only). Sessions are random 256-bit tokens held in memory
(a restart logs everyone out), sent as an HttpOnly, SameSite=Strict cookie,
expiring after ``ttl_s``.
"""
from __future__ import annotations

import json
import os
import secrets
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError, VerifyMismatchError

ROLES = ("operator", "viewer")
_hasher = PasswordHasher()
# a fixed hash to verify against for unknown users (same cost: no user enumeration by timing)
_DUMMY_HASH = _hasher.hash("not a password of anyone")


class AccountError(ValueError):
    pass


@dataclass(frozen=True)
class Account:
    username: str
    role: str
    password_hash: str


def load_accounts(path: str | os.PathLike[str]) -> dict[str, Account]:
    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise AccountError(f"accounts file {str(p)!r} does not exist") from None
    except (OSError, ValueError) as exc:
        raise AccountError(f"accounts file {str(p)!r}: {exc}") from None
    out: dict[str, Account] = {}
    if not isinstance(doc, dict) or not isinstance(doc.get("accounts"), list):
        raise AccountError(f"accounts file {str(p)!r}: expected {{\"accounts\": [...]}}")
    for i, a in enumerate(doc["accounts"]):
        try:
            acc = Account(str(a["username"]), str(a["role"]), str(a["password_hash"]))
        except (KeyError, TypeError):
            raise AccountError(f"accounts file {str(p)!r}: accounts[{i}] needs username, role, password_hash") from None
        if acc.role not in ROLES:
            raise AccountError(f"accounts file {str(p)!r}: accounts[{i}].role must be one of {ROLES}")
        out[acc.username] = acc
    return out


def save_accounts(path: str | os.PathLike[str], accounts: dict[str, Account]) -> None:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    doc = {"version": 1, "accounts": [{"username": a.username, "role": a.role, "password_hash": a.password_hash}
                                      for a in accounts.values()]}
    fd, tmp = tempfile.mkstemp(prefix="." + p.name + ".", dir=p.parent)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        json.dump(doc, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.chmod(tmp, 0o600)
    os.replace(tmp, p)


def add_account(path: str | os.PathLike[str], username: str, role: str, password: str) -> Account:
    """Create or replace an account (the accounts file is created if missing)."""
    if role not in ROLES:
        raise AccountError(f"role must be one of {ROLES}, got {role!r}")
    if not username or len(username) > 64 or not username.replace("-", "").replace("_", "").replace(".", "").isalnum():
        raise AccountError(f"bad username {username!r} (letters, digits, - _ . ; up to 64)")
    if len(password) < 8:
        raise AccountError("password must have at least 8 characters")
    try:
        accounts = load_accounts(path)
    except AccountError:
        if Path(path).exists():
            raise
        accounts = {}
    acc = Account(username, role, _hasher.hash(password))
    accounts[username] = acc
    save_accounts(path, accounts)
    return acc


@dataclass
class Session:
    token: str
    username: str
    role: str
    created: float
    expires: float


class Authenticator:
    def __init__(self, accounts_file: str | os.PathLike[str], *, ttl_s: float = 12 * 3600.0,
                 clock=time.time) -> None:
        self.accounts_file = Path(accounts_file)
        self.accounts = load_accounts(self.accounts_file)
        self.ttl_s = ttl_s
        self.clock = clock
        self.sessions: dict[str, Session] = {}
        self._lock = threading.Lock()

    def verify(self, username: str, password: str) -> Account | None:
        acc = self.accounts.get(username)
        try:
            _hasher.verify(acc.password_hash if acc else _DUMMY_HASH, password)
        except (VerifyMismatchError, VerificationError, InvalidHashError):
            return None
        if acc is None:
            return None
        if _hasher.check_needs_rehash(acc.password_hash):
            new = Account(acc.username, acc.role, _hasher.hash(password))
            self.accounts[acc.username] = new
            try:
                save_accounts(self.accounts_file, self.accounts)
            except OSError:
                pass
            acc = new
        return acc

    def login(self, username: str, password: str) -> Session | None:
        acc = self.verify(username, password)
        if acc is None:
            return None
        now = self.clock()
        s = Session(secrets.token_urlsafe(32), acc.username, acc.role, now, now + self.ttl_s)
        with self._lock:
            self.sessions[s.token] = s
        return s

    def session(self, token: str | None) -> Session | None:
        if not token:
            return None
        with self._lock:
            s = self.sessions.get(token)
            if s is None:
                return None
            if self.clock() >= s.expires:
                del self.sessions[token]
                return None
            return s

    def logout(self, token: str | None) -> Session | None:
        with self._lock:
            return self.sessions.pop(token, None) if token else None


__all__ = ["ROLES", "Account", "AccountError", "load_accounts", "save_accounts", "add_account", "Session",
           "Authenticator"]
