"""Face users: scrypt password hashes (PHC style) and their verification, in constant time.

A hash looks like ``$scrypt$ln=15,r=8,p=1$<salt b64>$<hash b64>``: ``2**ln`` is scrypt's CPU/
memory cost N. Passwords are never stored, logged or echoed; only hashes live in the config.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from gateway.config import PASSWORD_HASH_PATTERN, USER_NAME_PATTERN
from gateway.errors import ConfigError

DEFAULT_LN = 15
"""log2 of scrypt's N for new hashes (32768: about 50 ms and 32 MiB a check)."""

_HASH_RE = re.compile(PASSWORD_HASH_PATTERN)
_NAME_RE = re.compile(USER_NAME_PATTERN)
_PARAMS_RE = re.compile(r"^\$scrypt\$ln=(\d+),r=(\d+),p=(\d+)\$([^$]+)\$([^$]+)$")
_DK_LEN = 32


def hash_password(password: str, *, ln: int = DEFAULT_LN, r: int = 8, p: int = 1) -> str:
    """A new salted scrypt hash of ``password`` (PHC style string)."""
    if not password:
        raise ValueError("empty password")
    if not 10 <= ln <= 20:
        raise ValueError("ln must be 10..20")
    salt = os.urandom(16)
    dk = hashlib.scrypt(
        password.encode("utf-8"),
        salt=salt,
        n=1 << ln,
        r=r,
        p=p,
        maxmem=256 * (1 << ln) * r + (1 << 20),
        dklen=_DK_LEN,
    )
    b64 = base64.b64encode
    return f"$scrypt$ln={ln},r={r},p={p}${b64(salt).decode()}${b64(dk).decode()}"


def verify_password(password: str, encoded: str) -> bool:
    """True if ``password`` matches the hash; a malformed hash never matches (never raises)."""
    m = _PARAMS_RE.match(encoded)
    if m is None or _HASH_RE.match(encoded) is None:
        return False
    ln, r, p = (int(m.group(i)) for i in (1, 2, 3))
    if not (10 <= ln <= 20 and 1 <= r <= 32 and 1 <= p <= 16):
        return False
    try:
        salt = base64.b64decode(m.group(4), validate=True)
        want = base64.b64decode(m.group(5), validate=True)
        if len(want) != _DK_LEN or len(salt) < 16:
            return False  # a truncated hash must not match on its prefix
        got = hashlib.scrypt(
            password.encode("utf-8"),
            salt=salt,
            n=1 << ln,
            r=r,
            p=p,
            maxmem=256 * (1 << ln) * r + (1 << 20),
            dklen=len(want),
        )
    except (ValueError, MemoryError):
        return False
    return hmac.compare_digest(got, want)


@dataclass(frozen=True)
class UserTable:
    """User name -> password hash. Checking an unknown user costs as much as a known one."""

    hashes: dict[str, str]

    def check(self, name: str | None, password: str | None) -> bool:
        """True if ``name`` exists and ``password`` is its password."""
        if name is None or password is None:
            return False
        encoded = self.hashes.get(name)
        if encoded is None:
            verify_password(password, _DUMMY_HASH)  # same cost: no user enumeration by timing
            return False
        return verify_password(password, encoded)


_DUMMY_HASH = (
    "$scrypt$ln=15,r=8,p=1$AAAAAAAAAAAAAAAAAAAAAA==$AAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAA="
)


def parse_users_file(text: str, source: str) -> dict[str, str]:
    """``name:hash`` lines (``#`` comments, blank lines allowed) -> {name: hash}.

    Raises:
        ConfigError: naming the file and line of every bad entry (never echoing a hash).
    """
    users: dict[str, str] = {}
    problems: list[str] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        name, sep, encoded = line.partition(":")
        if not sep:
            problems.append(f"{source}:{number}: expected 'name:password_hash'")
        elif _NAME_RE.match(name) is None:
            problems.append(f"{source}:{number}: bad user name")
        elif _HASH_RE.match(encoded) is None:
            problems.append(
                f"{source}:{number}: user {name!r}: not a password hash "
                "(make one with `reclaimer-gateway face --hash-password`)"
            )
        elif name in users:
            problems.append(f"{source}:{number}: user {name!r} listed twice")
        else:
            users[name] = encoded
    if problems:
        raise ConfigError(problems)
    return users


def load_users(inline: Iterable[tuple[str, str]], users_file: Path | None) -> UserTable:
    """The user table from the config's users and the optional users file.

    Raises:
        ConfigError: the file is unreadable or malformed, or a user is defined twice.
    """
    users = dict(inline)
    if users_file is not None:
        try:
            text = users_file.read_text(encoding="utf-8")
        except OSError as e:
            raise ConfigError([f"face.opcua.users_file: {users_file}: {e.strerror}"]) from e
        except UnicodeDecodeError as e:
            raise ConfigError([f"face.opcua.users_file: {users_file}: not UTF-8 text"]) from e
        for name, encoded in parse_users_file(text, str(users_file)).items():
            if name in users:
                raise ConfigError(
                    [f"face.opcua.users_file: {users_file}: user {name!r} is also in the config"]
                )
            users[name] = encoded
    return UserTable(users)
