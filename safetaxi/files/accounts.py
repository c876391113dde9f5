"""The SOC's accounts file: local operators and viewers with argon2id password hashes.

Format (JSON, mode 0600, replaced atomically)::

    {"version": 1, "accounts": [
        {"username": "alice", "role": "operator", "password_hash": "$argon2id$v=19$..."},
        {"username": "bob", "role": "viewer", "password_hash": "$argon2id$..."}]}

Passwords are hashed with argon2id (``argon2-cffi``'s ``PasswordHasher``, its
default parameters). Roles: ``operator`` (watch and command) and ``viewer``
(watch only). Written by ``safetaxi soc add-user`` and the HIL harness; read by
the SOC (``soc.auth``), which also re-hashes a password made with older
parameters on the next successful login.
"""
from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from argon2 import PasswordHasher

ROLES = ("operator", "viewer")
#: the one argon2id hasher (its parameters are the file's)
HASHER = PasswordHasher()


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
    acc = Account(username, role, HASHER.hash(password))
    accounts[username] = acc
    save_accounts(path, accounts)
    return acc




__all__ = ["ROLES", "HASHER", "Account", "AccountError", "load_accounts", "save_accounts", "add_account"]
