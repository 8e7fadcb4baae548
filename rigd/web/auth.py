"""The page's login: a PBKDF2-SHA256 password hash in config, and short-lived sessions.

``[web] password_hash`` is ``pbkdf2_sha256$ITERATIONS$SALT_HEX$HASH_HEX``; make one with
``python -m rigd.web.auth`` (it reads the password from standard input). A login gives a
random session token in an HttpOnly, SameSite=Strict cookie, valid for ``session_s``;
control requests must also come from the page's own origin. Nothing here blocks the loop
for long: a hash check is ~``ITERATIONS`` rounds of SHA-256 and runs on a thread.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import sys
import time

from rigd.errors import ConfigError

SCHEME = "pbkdf2_sha256"
ITERATIONS = 200_000


def hash_password(password: str, iterations: int = ITERATIONS, salt: bytes | None = None) -> str:
    """A ``password_hash`` value for ``password``."""
    salt = salt if salt is not None else secrets.token_bytes(16)
    digest = hashlib.pbkdf2_hmac("sha256", password.encode(), salt, iterations)
    return f"{SCHEME}${iterations}${salt.hex()}${digest.hex()}"


def parse_hash(value: str) -> tuple[int, bytes, bytes]:
    """``(iterations, salt, digest)`` of a ``password_hash``. Raises ConfigError."""
    parts = value.split("$")
    try:
        if len(parts) != 4 or parts[0] != SCHEME:
            raise ValueError
        iterations, salt, digest = int(parts[1]), bytes.fromhex(parts[2]), bytes.fromhex(parts[3])
        if iterations < 1000 or len(salt) < 8 or len(digest) != 32:
            raise ValueError
    except ValueError:
        raise ConfigError(f"password_hash must be {SCHEME}$ITERATIONS(>=1000)$SALT_HEX"
                          "(>=8 bytes)$SHA256_HEX (python -m rigd.web.auth)") from None
    return iterations, salt, digest


def check_password(password: str, stored: str) -> bool:
    """Whether ``password`` matches ``stored`` (constant time in the digest)."""
    iterations, salt, digest = parse_hash(stored)
    got = hashlib.pbkdf2_hmac("sha256", password.encode(), salt, iterations)
    return hmac.compare_digest(got, digest)


class Sessions:
    """Session tokens and when each expires (monotonic s); at most ``limit`` kept."""

    def __init__(self, lifetime_s: float, limit: int = 64) -> None:
        self.lifetime_s = lifetime_s
        self.limit = limit
        self._until: dict[str, float] = {}

    def new(self) -> str:
        """A fresh token (the oldest is forgotten past ``limit``)."""
        self._expire()
        while len(self._until) >= self.limit:
            del self._until[min(self._until, key=self._until.__getitem__)]
        token = secrets.token_urlsafe(32)
        self._until[token] = time.monotonic() + self.lifetime_s
        return token

    def valid(self, token: str | None) -> bool:
        """Whether ``token`` is a live session."""
        if not token:
            return False
        until = self._until.get(token)
        return until is not None and until > time.monotonic()

    def end(self, token: str | None) -> None:
        """Log ``token`` out."""
        if token:
            self._until.pop(token, None)

    def _expire(self) -> None:
        now = time.monotonic()
        for t in [t for t, until in self._until.items() if until <= now]:
            del self._until[t]


if __name__ == "__main__":
    print(hash_password(sys.stdin.readline().rstrip("\n")))
