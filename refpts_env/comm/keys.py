"""Key material for V2V authentication: where keys come from, and how long they must be.

Three sources (``CodecConfig.key_source``):

* ``"random"`` (default): the operating system's CSPRNG (:func:`secrets.token_bytes`), fresh for every
  episode. Nobody, the experimenter included, can derive the keys from anything they know.
* ``"secret"``: HKDF-SHA256 (RFC 5869) of a user secret of at least :data:`MIN_KEY_BYTES` bytes, read
  from the environment variable ``CodecConfig.secret_env`` (never from a scenario file, which would
  publish it), with a per-purpose label. The same secret gives the same keys: a fleet provisioned once.
* ``"insecure_seed"``: HKDF of the episode seed. **Insecure by design**: whoever knows the seed has every
  key. Only for tests and studies that need byte-identical packets across runs; never for a claim about
  security.

Every key that enters the codec is checked by :func:`check_key` (bytes-like, at least 16 bytes).
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets

from refpts_env.config import ConfigError

#: Shortest key (or user secret) accepted: 128 bits.
MIN_KEY_BYTES = 16
#: Length of the keys made here (HMAC-SHA256 group keys; P-256 scalars are derived from 32 bytes too).
KEY_BYTES = 32
#: Where ``key_source = "secret"`` reads the user secret by default.
SECRET_ENV = "REFPTS_V2V_SECRET"
#: ``CodecConfig.key_source`` values.
KEY_SOURCES: tuple[str, ...] = ("random", "secret", "insecure_seed")

_LABEL = b"refpts-env/v2v/"


def check_key(key: object, what: str = "key") -> bytes:
    """``key`` as bytes, if it is bytes-like and at least :data:`MIN_KEY_BYTES` long.

    Raises:
        ConfigError: naming ``what``, for a non-bytes value or a short key.
    """
    if not isinstance(key, (bytes, bytearray, memoryview)):
        raise ConfigError(f"{what} must be bytes, got {type(key).__name__}")
    key = bytes(key)
    if len(key) < MIN_KEY_BYTES:
        raise ConfigError(f"{what} must be at least {MIN_KEY_BYTES} bytes, got {len(key)}")
    return key


def hkdf_sha256(ikm: bytes, info: bytes, length: int = KEY_BYTES, salt: bytes = b"") -> bytes:
    """HKDF-SHA256 (RFC 5869): extract with ``salt``, expand to ``length`` bytes for ``info``."""
    if not 1 <= length <= 255 * 32:
        raise ValueError(f"length must be in [1, 8160], got {length}")
    prk = hmac.new(salt or bytes(32), ikm, hashlib.sha256).digest()
    out, block, i = b"", b"", 1
    while len(out) < length:
        block = hmac.new(prk, block + info + bytes([i]), hashlib.sha256).digest()
        out += block
        i += 1
    return out[:length]


def random_key(n_bytes: int = KEY_BYTES) -> bytes:
    """``n_bytes`` (>= 16) from the operating system's CSPRNG."""
    if n_bytes < MIN_KEY_BYTES:
        raise ValueError(f"n_bytes must be >= {MIN_KEY_BYTES}, got {n_bytes}")
    return secrets.token_bytes(n_bytes)


def read_secret(env_var: str = SECRET_ENV) -> bytes:
    """The user secret in environment variable ``env_var`` (UTF-8), checked by :func:`check_key`.

    Raises:
        ConfigError: the variable is unset or shorter than 16 bytes.
    """
    value = os.environ.get(env_var)
    if value is None:
        raise ConfigError(
            f'CodecConfig.key_source is "secret" but the environment variable {env_var} is not set '
            f"(put a secret of at least {MIN_KEY_BYTES} bytes there)"
        )
    return check_key(value.encode(), f"the secret in ${env_var}")


def key_from_secret(secret: bytes, label: str, n_bytes: int = KEY_BYTES) -> bytes:
    """Key for purpose ``label`` derived from a user secret (HKDF-SHA256, labelled)."""
    return hkdf_sha256(check_key(secret, "secret"), _LABEL + label.encode(), n_bytes)


def insecure_key_from_seed(seed: int, label: str, n_bytes: int = KEY_BYTES) -> bytes:
    """INSECURE test key: HKDF of the episode seed (anyone who knows the seed has it). See the module doc."""
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return hkdf_sha256(seed.to_bytes(32, "little"), _LABEL + b"insecure-seed/" + label.encode(), n_bytes)


__all__ = [
    "KEY_BYTES",
    "KEY_SOURCES",
    "MIN_KEY_BYTES",
    "SECRET_ENV",
    "check_key",
    "hkdf_sha256",
    "insecure_key_from_seed",
    "key_from_secret",
    "random_key",
    "read_secret",
]
