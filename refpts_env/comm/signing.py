"""ECDSA P-256 packet signatures and certificates, after IEEE 1609.2 / ETSI TS 103 097.

Each sender holds only its own private key and a certificate issued by a certificate authority (CA);
receivers hold only the CA's public key (the trust anchor) and the certificates they learn from packets.
A packet is signed by its sender and names its signer either by the 8-byte digest of its certificate
(HashedId8, the usual case) or by the full certificate, which senders attach about once a second
(``CodecConfig.cert_interval_s``); a receiver that has not yet learnt a digest drops the packet as
``unknown_cert`` until a packet with the certificate arrives, as real stacks do.

Signature trailer, after the CRC32 (covered by the signature, like every byte before it)::

    version u8 (= 1) | signer kind u8 (0 digest, 1 certificate) | HashedId8 (8 B) or certificate (116 B)
    | generation time u64 (microseconds) | signature r || s (64 B)

= 82 B with a digest, 190 B with the certificate (IEEE 1609.2 COER: about 94 B and 223 B, which also wrap
the payload and carry a PSID). Certificate (116 B)::

    version u8 (= 1) | subject sender id u16 | valid from u32 (s) | valid for u32 (s)
    | public key (33 B, compressed P-256 point) | issuer HashedId8 (8 B) | CA signature r || s (64 B)

The certificate binds a key to a sender id: a packet whose header names another sender than its
certificate is ``bad_cert``, so an agent cannot sign as another. Signatures are deterministic (RFC 6979),
so packets are a function of keys and content; the keys themselves come from
:mod:`refpts_env.comm.keys`. The ``cryptography`` package is imported only when keys are made.
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from refpts_env.comm.auth import PacketSigner, PacketVerifier
from refpts_env.comm.framing import FLAG_SIGNED, MAX_SENDER_ID
from refpts_env.comm.keys import check_key, hkdf_sha256
from refpts_env.comm.message import MessageError
from refpts_env.config import ConfigError

VERSION = 1
DIGEST_BYTES = 8
SIGNATURE_BYTES = 64
_CERT_HEAD = struct.Struct("<BHII")  # version, subject, valid from, valid for
POINT_BYTES = 33
CERT_BODY_BYTES = _CERT_HEAD.size + POINT_BYTES + DIGEST_BYTES
#: Certificate length.
CERT_BYTES = CERT_BODY_BYTES + SIGNATURE_BYTES
_TIME = struct.Struct("<Q")
#: Trailer length with a digest signer / with the full certificate.
TRAILER_DIGEST_BYTES = 2 + DIGEST_BYTES + _TIME.size + SIGNATURE_BYTES
TRAILER_CERT_BYTES = 2 + CERT_BYTES + _TIME.size + SIGNATURE_BYTES
KIND_DIGEST = 0
KIND_CERT = 1
#: Subject id of the authority's own (self-signed) certificate.
CA_SUBJECT = 0xFFFF
_P256_ORDER = 0xFFFFFFFF00000000FFFFFFFFFFFFFFFFBCE6FAADA7179E84F3B9CAC2FC632551


def _crypto() -> tuple[Any, Any, Any, Any]:
    try:
        from cryptography.exceptions import InvalidSignature
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.hazmat.primitives.asymmetric.utils import decode_dss_signature, encode_dss_signature
    except ImportError as e:  # pragma: no cover - exercised only without the package
        raise ConfigError(
            'CodecConfig.auth_scheme "ecdsa" needs the cryptography package (pip install "cryptography>=44")'
        ) from e
    return ec, hashes, InvalidSignature, (decode_dss_signature, encode_dss_signature)


def hashed_id8(data: bytes) -> bytes:
    """IEEE 1609.2 HashedId8: the low-order 8 bytes of SHA-256(``data``)."""
    return hashlib.sha256(data).digest()[-DIGEST_BYTES:]


def trailer_length(packet: bytes, start: int) -> int:
    """Length of the signature trailer starting at ``packet[start]`` (from its signer kind).

    Raises:
        MessageError: ``truncated`` when the kind byte is missing, ``bad_fields`` on an unknown version or kind.
    """
    if len(packet) < start + 2:
        raise MessageError("truncated", "packet ends before its signature trailer")
    version, kind = packet[start], packet[start + 1]
    if version != VERSION:
        raise MessageError("bad_fields", f"signature trailer version {version} != {VERSION}")
    if kind == KIND_DIGEST:
        return TRAILER_DIGEST_BYTES
    if kind == KIND_CERT:
        return TRAILER_CERT_BYTES
    raise MessageError("bad_fields", f"unknown signer kind {kind}")


class _Key:
    """A P-256 private key with deterministic (RFC 6979) signing to fixed 64-byte r || s."""

    def __init__(self, material: bytes | None) -> None:
        ec, hashes, _, (decode, _enc) = _crypto()
        if material is None:
            self._sk = ec.generate_private_key(ec.SECP256R1())
        else:  # a scalar in [1, n-1] from 32 bytes of key material
            scalar = int.from_bytes(hkdf_sha256(check_key(material), b"p256-scalar", 48), "big") % (_P256_ORDER - 1)
            self._sk = ec.derive_private_key(scalar + 1, ec.SECP256R1())
        self._algo = ec.ECDSA(hashes.SHA256(), deterministic_signing=True)
        self._decode = decode
        from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

        self.public_point = self._sk.public_key().public_bytes(Encoding.X962, PublicFormat.CompressedPoint)

    def sign(self, data: bytes) -> bytes:
        r, s = self._decode(self._sk.sign(data, self._algo))
        return r.to_bytes(32, "big") + s.to_bytes(32, "big")


class _PublicKey:
    """A P-256 public key that checks fixed 64-byte r || s signatures."""

    def __init__(self, point: bytes) -> None:
        ec, hashes, invalid, (_dec, encode) = _crypto()
        try:
            self._pk = ec.EllipticCurvePublicKey.from_encoded_point(ec.SECP256R1(), point)
        except ValueError:
            raise MessageError("bad_cert", "certificate public key is not a P-256 point") from None
        self._algo = ec.ECDSA(hashes.SHA256())
        self._invalid = invalid
        self._encode = encode

    def verify(self, signature: bytes, data: bytes) -> bool:
        r, s = int.from_bytes(signature[:32], "big"), int.from_bytes(signature[32:], "big")
        if not (0 < r < _P256_ORDER and 0 < s < _P256_ORDER):
            return False
        try:
            self._pk.verify(self._encode(r, s), data, self._algo)
        except self._invalid:
            return False
        return True


@dataclass(frozen=True)
class Certificate:
    """A decoded certificate: who (sender id), which key, valid when, issued by whom."""

    subject: int
    valid_from: int
    valid_for: int
    public_point: bytes
    issuer: bytes
    signature: bytes
    encoded: bytes

    @property
    def digest(self) -> bytes:
        """Its HashedId8."""
        return hashed_id8(self.encoded)

    def valid_at(self, now: float | None) -> bool:
        """Within the validity period at simulation time ``now`` (None: not checked)."""
        return now is None or self.valid_from <= now < self.valid_from + self.valid_for

    @staticmethod
    def decode(data: bytes) -> Certificate:
        """Parse a certificate (structure only; :class:`EcdsaVerifier` checks the issuer's signature).

        Raises:
            MessageError: ``bad_cert`` on a wrong length or version.
        """
        if len(data) != CERT_BYTES:
            raise MessageError("bad_cert", f"certificate is {len(data)} B, expected {CERT_BYTES}")
        version, subject, valid_from, valid_for = _CERT_HEAD.unpack_from(data)
        if version != VERSION:
            raise MessageError("bad_cert", f"certificate version {version} != {VERSION}")
        o = _CERT_HEAD.size
        point, issuer = data[o : o + POINT_BYTES], data[o + POINT_BYTES : CERT_BODY_BYTES]
        return Certificate(subject, valid_from, valid_for, point, issuer, data[CERT_BODY_BYTES:], bytes(data))


class CertificateAuthority:
    """Issues sender certificates (its private key never leaves it; receivers get :attr:`anchor`).

    Args:
        material: 32 bytes of key material to derive the CA key from (``None``: a fresh random key).
    """

    def __init__(self, material: bytes | None = None) -> None:
        self._key = _Key(material)
        self.anchor = self.issue(CA_SUBJECT, self._key.public_point, self_signed=True)

    def issue(
        self, subject: int, public_point: bytes, valid_from: int = 0, valid_for: int = 0xFFFFFFFF, self_signed=False
    ) -> bytes:
        """An encoded certificate binding ``public_point`` to sender id ``subject``, signed by this CA."""
        issuer = bytes(DIGEST_BYTES) if self_signed else self.anchor_digest
        body = _CERT_HEAD.pack(VERSION, subject, valid_from, valid_for) + public_point + issuer
        return body + self._key.sign(body)

    @property
    def anchor_digest(self) -> bytes:
        """HashedId8 of the CA's own certificate (the issuer field of every certificate it issues)."""
        return hashed_id8(self.anchor)


class EcdsaSigner(PacketSigner):
    """One sender's signing credentials: its private key and certificate, nothing of anyone else's.

    Args:
        sender: the sender id the certificate is issued for.
        ca: the issuing authority.
        material: 32 bytes of key material (``None``: a fresh random key).
        cert_interval_s: attach the full certificate to the first packet and then at most this often
            (0: to every packet).
    """

    flag = FLAG_SIGNED

    def __init__(
        self, sender: int, ca: CertificateAuthority, material: bytes | None = None, cert_interval_s: float = 1.0
    ) -> None:
        if not 0 <= sender <= MAX_SENDER_ID:
            raise ConfigError(f"sender must be in [0, {MAX_SENDER_ID}], got {sender!r}")
        self.sender = int(sender)
        self._key = _Key(material)
        self.certificate = ca.issue(self.sender, self._key.public_point)
        self._digest = hashed_id8(self.certificate)
        self.cert_interval_s = float(cert_interval_s)
        self._last_cert: float | None = None

    def seal(self, body: bytes, sender: int, now: float) -> bytes:
        if sender != self.sender:
            raise MessageError("unknown_sender", f"credentials of sender {self.sender} cannot sign for {sender}")
        attach = self._last_cert is None or now - self._last_cert >= self.cert_interval_s or now < self._last_cert
        if attach:
            self._last_cert = now
        signer = (
            bytes((VERSION, KIND_CERT)) + self.certificate if attach else bytes((VERSION, KIND_DIGEST)) + self._digest
        )
        head = signer + _TIME.pack(max(0, round(now * 1e6)))
        return head + self._key.sign(body + head)


class EcdsaVerifier(PacketVerifier):
    """One receiver's verification state: the CA's certificate and a bounded cache of sender certificates.

    Args:
        anchor: the CA's self-signed certificate (its public key is the only thing trusted a priori).
        max_certs: most sender certificates cached (the oldest is forgotten first).
        max_time_delta_s: generation times older than this (or in the future by more than
            ``max_future_s``) are ``stale`` (None: not checked).
        max_future_s: see above.
    """

    flag = FLAG_SIGNED

    def __init__(
        self, anchor: bytes, max_certs: int = 256, max_time_delta_s: float | None = None, max_future_s: float = 0.05
    ) -> None:
        ca = Certificate.decode(anchor)
        self.anchor = bytes(anchor)
        self._ca_key = _PublicKey(ca.public_point)
        if not self._ca_key.verify(ca.signature, anchor[:CERT_BODY_BYTES]):
            raise ConfigError("the trust anchor's self-signature does not verify")
        self._ca_digest = hashed_id8(anchor)
        self.max_certs = int(max_certs)
        self.max_time_delta_s = max_time_delta_s
        self.max_future_s = float(max_future_s)
        self._certs: dict[bytes, tuple[Certificate, _PublicKey]] = {}

    def learn(self, encoded: bytes, now: float | None = None) -> Certificate:
        """Check a certificate against the CA and cache it by digest; return it.

        Raises:
            MessageError: ``bad_cert`` if not issued by the trusted CA, badly signed or not valid at ``now``.
        """
        digest = hashed_id8(encoded)
        hit = self._certs.get(digest)
        if hit is not None:
            if not hit[0].valid_at(now):
                raise MessageError("bad_cert", "certificate not valid now")
            return hit[0]
        cert = Certificate.decode(encoded)
        if cert.issuer != self._ca_digest or cert.subject == CA_SUBJECT:
            raise MessageError("bad_cert", "certificate not issued by the trusted authority")
        if not self._ca_key.verify(cert.signature, encoded[:CERT_BODY_BYTES]):
            raise MessageError("bad_cert", "certificate signature does not verify")
        if not cert.valid_at(now):
            raise MessageError("bad_cert", "certificate not valid now")
        pk = _PublicKey(cert.public_point)
        if len(self._certs) >= self.max_certs:
            del self._certs[next(iter(self._certs))]
        self._certs[digest] = (cert, pk)
        return cert

    def verify(self, packet: bytes, start: int, sender: int, now: float | None) -> None:
        kind = packet[start + 1]
        o = start + 2
        if kind == KIND_CERT:
            cert = self.learn(packet[o : o + CERT_BYTES], now)
            o += CERT_BYTES
            pk = self._certs[cert.digest][1]
        else:
            hit = self._certs.get(packet[o : o + DIGEST_BYTES])
            if hit is None:
                raise MessageError("unknown_cert", f"sender {sender}: certificate digest not known yet")
            cert, pk = hit
            o += DIGEST_BYTES
        if cert.subject != sender:
            raise MessageError("bad_cert", f"packet claims sender {sender}, its certificate is for {cert.subject}")
        (gen_us,) = _TIME.unpack_from(packet, o)
        o += _TIME.size
        if not pk.verify(packet[o:], packet[:o]):
            raise MessageError("auth_failed", f"signature does not verify for sender {sender}")
        if now is not None and self.max_time_delta_s is not None:
            age = now - gen_us * 1e-6
            if age > self.max_time_delta_s or -age > self.max_future_s:
                raise MessageError("stale", f"generation time {gen_us * 1e-6:.3f} s is {age:.3f} s before now")

    @property
    def n_certs(self) -> int:
        """Sender certificates cached."""
        return len(self._certs)


def issue_fleet(
    ca: CertificateAuthority, senders: Iterable[int], materials: dict[int, bytes] | None, cert_interval_s: float
) -> dict[int, EcdsaSigner]:
    """Signing credentials for each sender id (key material per id, or fresh random keys)."""
    return {s: EcdsaSigner(s, ca, None if materials is None else materials[s], cert_interval_s) for s in senders}


__all__ = [
    "CERT_BYTES",
    "TRAILER_CERT_BYTES",
    "TRAILER_DIGEST_BYTES",
    "Certificate",
    "CertificateAuthority",
    "EcdsaSigner",
    "EcdsaVerifier",
    "hashed_id8",
    "issue_fleet",
    "trailer_length",
]
