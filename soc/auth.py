"""Console sessions over the accounts file (:mod:`safetaxi.files.accounts`), and what
bounds the work a login can cost.

Sessions are random 256-bit tokens held in memory (a restart logs everyone
out), sent as an HttpOnly, SameSite=Strict cookie (``Secure`` with TLS),
expiring after ``ttl_s``; each has its own CSRF token (:attr:`Session.csrf`),
which every state-changing request must carry in ``X-CSRF-Token``
(``soc.web``). A password hashed with older argon2 parameters is re-hashed on
the next successful login.

Login cost is bounded three ways (an argon2id verification takes ~64 MiB and
~50 ms of one core by design):

* **field lengths**: a username longer than :data:`USERNAME_MAX` or a
  password longer than :data:`PASSWORD_MAX` is refused before any hashing;
* **one hashing pool** (:class:`HashPool`): :data:`HASH_WORKERS` threads, at
  most :data:`HASH_QUEUE` verifications admitted at once (running or
  waiting); beyond that a login is refused at once as "busy" (HTTP 503), so
  concurrent bad logins cost at most ``HASH_WORKERS`` x 64 MiB;
* **throttling with backoff** (:class:`LoginThrottle`), per account name and
  per client address: after ``free`` failures in a row each further failure
  locks that key for ``base_s * 2**(failures - free)`` seconds (at most
  ``max_s``); a locked key is refused at once (HTTP 429, ``Retry-After``)
  without hashing, even with the right password. A success clears the
  account's and the address's counts. Unknown account names are throttled
  exactly like known ones (no user enumeration), and the tables hold at most
  ``max_keys`` keys (the oldest are forgotten first).
"""
from __future__ import annotations

import os
import secrets
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from argon2.exceptions import InvalidHashError, VerificationError, VerifyMismatchError

from safetaxi.files.accounts import HASHER, Account, AccountError, load_accounts, save_accounts

# a fixed hash to verify against for unknown users (same cost: no user enumeration by timing)
_DUMMY_HASH = HASHER.hash("not a password of anyone")

USERNAME_MAX = 64  # characters (the accounts file's own limit)
PASSWORD_MAX = 1024  # characters
HASH_WORKERS = 2  # the machine's cores; each verification holds ~64 MiB while it runs
HASH_QUEUE = 8  # verifications admitted at once (running + waiting)


@dataclass
class Session:
    token: str
    username: str
    role: str
    created: float
    expires: float
    csrf: str = ""


class HashPool:
    """The one pool that runs argon2 (a verification, a re-hash): bounded threads and queue."""

    def __init__(self, workers: int = HASH_WORKERS, queue: int = HASH_QUEUE) -> None:
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="argon2")
        self.limit = queue
        self._lock = threading.Lock()
        self.admitted = 0  # now
        self.running = 0  # now
        self.peak_running = 0
        self.refused = 0

    def submit(self, fn: Callable[[], object]) -> Future | None:
        """``fn`` on the pool, or ``None`` (refused: the queue is full)."""
        with self._lock:
            if self.admitted >= self.limit:
                self.refused += 1
                return None
            self.admitted += 1

        def run() -> object:
            with self._lock:
                self.running += 1
                self.peak_running = max(self.peak_running, self.running)
            try:
                return fn()
            finally:
                with self._lock:
                    self.running -= 1
                    self.admitted -= 1

        return self._pool.submit(run)

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)


@dataclass
class _Failures:
    count: int
    last: float
    locked_until: float


class LoginThrottle:
    """Consecutive failed logins per key, with exponential backoff (see module text)."""

    def __init__(self, *, free: int, base_s: float = 1.0, max_s: float = 300.0, forget_s: float = 3600.0,
                 max_keys: int = 10_000, clock: Callable[[], float] = time.time) -> None:
        self.free, self.base_s, self.max_s, self.forget_s = free, base_s, max_s, forget_s
        self.max_keys = max_keys
        self.clock = clock
        self._keys: dict[str, _Failures] = {}
        self._lock = threading.Lock()

    def wait_s(self, key: str) -> float:
        """Seconds until ``key`` may try again (0: now)."""
        now = self.clock()
        with self._lock:
            f = self._keys.get(key)
            if f is None:
                return 0.0
            if now - f.last > self.forget_s:
                del self._keys[key]
                return 0.0
            return max(0.0, f.locked_until - now)

    def failed(self, key: str) -> float:
        """Count a failure; returns the lock it starts (s; 0 for none)."""
        now = self.clock()
        with self._lock:
            f = self._keys.pop(key, None)  # re-inserted last: the dict's order is the age
            if f is None or now - f.last > self.forget_s:
                f = _Failures(0, now, 0.0)
            f.count += 1
            f.last = now
            lock = 0.0
            if f.count >= self.free:
                lock = min(self.max_s, self.base_s * 2.0 ** (f.count - self.free))
                f.locked_until = now + lock
            self._keys[key] = f
            while len(self._keys) > self.max_keys:
                del self._keys[next(iter(self._keys))]
            return lock

    def succeeded(self, key: str) -> None:
        with self._lock:
            self._keys.pop(key, None)

    def failures(self, key: str) -> int:
        with self._lock:
            f = self._keys.get(key)
            return f.count if f else 0

    def __len__(self) -> int:
        return len(self._keys)


class Authenticator:
    def __init__(self, accounts_file: str | os.PathLike[str], *, ttl_s: float = 12 * 3600.0,
                 clock=time.time) -> None:
        self.accounts_file = Path(accounts_file)
        self.accounts = load_accounts(self.accounts_file)
        self.ttl_s = ttl_s
        self.clock = clock
        self.sessions: dict[str, Session] = {}
        self._lock = threading.Lock()
        self.pool = HashPool()
        self.by_account = LoginThrottle(free=5, clock=lambda: self.clock())
        self.by_address = LoginThrottle(free=20, clock=lambda: self.clock())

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

    def open_session(self, acc: Account) -> Session:
        now = self.clock()
        s = Session(secrets.token_urlsafe(32), acc.username, acc.role, now, now + self.ttl_s,
                    secrets.token_urlsafe(32))
        with self._lock:
            self._expire(now)
            self.sessions[s.token] = s
        return s

    def login(self, username: str, password: str) -> Session | None:
        """Verify and open a session, on the calling thread (no throttling: ``soc.web`` throttles)."""
        acc = self.verify(username, password)
        return None if acc is None else self.open_session(acc)

    def _expire(self, now: float) -> None:
        for token in [t for t, s in self.sessions.items() if now >= s.expires]:
            del self.sessions[token]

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

    def close(self) -> None:
        self.pool.close()


__all__ = ["AccountError", "Session", "Authenticator", "HashPool", "LoginThrottle", "USERNAME_MAX",
           "PASSWORD_MAX", "HASH_WORKERS", "HASH_QUEUE"]
