"""Console sessions over the accounts file (:mod:`safetaxi.files.accounts`).

Sessions are random 256-bit tokens held in memory (a restart logs everyone
out), sent as an HttpOnly, SameSite=Strict cookie, expiring after ``ttl_s``. A
password hashed with older argon2 parameters is re-hashed on the next
successful login.
"""
from __future__ import annotations

import os
import secrets
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from argon2.exceptions import InvalidHashError, VerificationError, VerifyMismatchError

from safetaxi.files.accounts import HASHER, Account, AccountError, load_accounts, save_accounts

# a fixed hash to verify against for unknown users (same cost: no user enumeration by timing)
_DUMMY_HASH = HASHER.hash("not a password of anyone")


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
            HASHER.verify(acc.password_hash if acc else _DUMMY_HASH, password)
        except (VerifyMismatchError, VerificationError, InvalidHashError):
            return None
        if acc is None:
            return None
        if HASHER.check_needs_rehash(acc.password_hash):
            new = Account(acc.username, acc.role, HASHER.hash(password))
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


__all__ = ["AccountError", "Session", "Authenticator"]
