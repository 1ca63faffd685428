"""Packet security: keys, HMAC group keys, ECDSA P-256 signatures and certificates, freshness, the replay
window, bounded decoder state, hostile inputs to the receiver, and authentication from the env.

Each fix is tested by the attack that broke it (issue 15): the test first builds the attack, then checks
that it is rejected and counted, and that honest traffic is unaffected.
"""

from __future__ import annotations

import copy
import gc
import struct
import tracemalloc
import zlib

import numpy as np
import pytest
from conftest import assert_identical

from refpts_env.comm.auth import HmacAuth, ReplayWindow
from refpts_env.comm.codec import FORMAT_CACHE_SIZE, HEADER_BYTES, Codec, CodecConfig, MessageError
from refpts_env.comm.framing import HEADER, MAGIC, VERSION
from refpts_env.comm.keys import MIN_KEY_BYTES, check_key, hkdf_sha256, insecure_key_from_seed, key_from_secret
from refpts_env.comm.message import LEVELS, Fields, RefPtsMessage
from refpts_env.comm.receiver import Receiver
from refpts_env.comm.security import build_credentials
from refpts_env.config import ConfigError
from refpts_env.types import ObjectSet, Pose

crypto = pytest.importorskip("cryptography")  # the ecdsa scheme's one dependency

from refpts_env.comm import signing  # noqa: E402  (needs cryptography for key generation only)

FIELDS = LEVELS["pos_vel"]


def objects(n: int, seed: int = 0) -> ObjectSet:
    rng = np.random.default_rng(seed)
    return ObjectSet(
        pos=rng.uniform(-80, 80, (n, 3)),
        vel=rng.uniform(-20, 20, (n, 2)),
        size=rng.uniform(1, 5, (n, 3)),
        yaw=rng.uniform(-3, 3, n),
        score=rng.uniform(0.5, 1, n),
        cls=rng.integers(0, 7, n).astype(np.int16),
    )


def msg(sender: int, seq: int, t: float, n: int = 5) -> RefPtsMessage:
    return RefPtsMessage(sender, seq, t, Pose(10.0, -5.0, 0.3), FIELDS, objects(n, seq))


def reseal_crc(packet: bytes, trailer: int) -> bytes:
    """Recompute the CRC of a packet whose header or records were altered (the trailer kept as is)."""
    b = bytearray(packet)
    end = len(b) - trailer - 4
    b[end : end + 4] = zlib.crc32(bytes(b[:end])).to_bytes(4, "little")
    return bytes(b)


def signed_body(codec: Codec, packet: bytes) -> bytes:
    """A packet without its security trailer: header + records + CRC (what the trailer signs)."""
    n, fields = struct.unpack_from("<H", packet, 14)[0], Fields(packet[3] & 7)
    return packet[: HEADER_BYTES + n * codec.bytes_per_object(fields) + 4]


# ------------------------------------------------------------------- keys


def test_keys_minimum_length_and_sources(monkeypatch: pytest.MonkeyPatch) -> None:
    for short in (b"", b"k", b"x" * (MIN_KEY_BYTES - 1)):
        with pytest.raises(ConfigError, match="at least 16 bytes"):
            check_key(short)
        with pytest.raises(ConfigError, match="at least 16 bytes"):
            HmacAuth(short, 8)
        with pytest.raises(ConfigError, match="at least 16 bytes"):
            Codec(CodecConfig(auth=True), {0: short})
    with pytest.raises(ConfigError, match="bytes"):
        check_key("a str is not a key of sixteen")
    # HKDF against RFC 5869 test case 1.
    ikm, salt = bytes([0x0B] * 22), bytes(range(13))
    okm = hkdf_sha256(ikm, bytes(range(0xF0, 0xFA)), 42, salt)
    assert okm.hex().startswith("3cb25f25faacd57a90434f64d0362f2a2d2d0a90cf1a5a4c5db02d56ecc4c5bf34007208d5b887185865")
    # "secret": derived from the user secret in the environment, deterministic per secret.
    cfg = CodecConfig(auth=True, key_source="secret", secret_env="REFPTS_TEST_SECRET")
    monkeypatch.delenv("REFPTS_TEST_SECRET", raising=False)
    with pytest.raises(ConfigError, match="REFPTS_TEST_SECRET is not set"):
        build_credentials(cfg, 2)
    monkeypatch.setenv("REFPTS_TEST_SECRET", "short")
    with pytest.raises(ConfigError, match="at least 16 bytes"):
        build_credentials(cfg, 2)
    monkeypatch.setenv("REFPTS_TEST_SECRET", "correct horse battery staple")
    assert key_from_secret(b"correct horse battery staple", "a") == key_from_secret(
        b"correct horse battery staple", "a"
    )
    assert key_from_secret(b"correct horse battery staple", "a") != key_from_secret(
        b"correct horse battery stable", "a"
    )
    body = b"some packet body"
    t1 = build_credentials(cfg, 2)[0].signer.seal(body, 0, 0.0)  # type: ignore[union-attr]
    assert build_credentials(cfg, 2)[1].signer.seal(body, 0, 0.0) == t1  # type: ignore[union-attr]
    monkeypatch.setenv("REFPTS_TEST_SECRET", "another secret, also long")
    assert build_credentials(cfg, 2)[0].signer.seal(body, 0, 0.0) != t1  # type: ignore[union-attr]


def test_keys_are_not_derivable_from_the_seed() -> None:
    """The old derive_keys was SHA-256(label, seed, id): anyone knowing the seed had every key. Random keys
    differ between two builds with the same seed; only the documented insecure mode repeats them."""
    body = b"x" * 40
    for scheme in ("hmac", "ecdsa"):
        rnd = CodecConfig(auth=True, auth_scheme=scheme)
        a, b = (build_credentials(rnd, 3, seed=7)[1].signer for _ in range(2))
        assert a.seal(body, 1, 0.0) != b.seal(body, 1, 0.0)  # type: ignore[union-attr]
        weak = CodecConfig(auth=True, auth_scheme=scheme, key_source="insecure_seed")
        a, b = (build_credentials(weak, 3, seed=7)[1].signer for _ in range(2))
        assert a.seal(body, 1, 0.0) == b.seal(body, 1, 0.0)  # type: ignore[union-attr]
        c = build_credentials(weak, 3, seed=8)[1].signer
        assert c.seal(body, 1, 0.0) != a.seal(body, 1, 0.0)  # type: ignore[union-attr]
        with pytest.raises(ConfigError, match="needs the episode seed"):
            build_credentials(weak, 3)
    assert insecure_key_from_seed(7, "x") == insecure_key_from_seed(7, "x") != insecure_key_from_seed(7, "y")


# ------------------------------------------------------------------- HMAC group key


def test_hmac_group_key_rejects_outsiders_and_counts_overhead() -> None:
    cfg = CodecConfig(auth=True, tag_bytes=16, max_payload_bytes=400)
    codec = Codec(cfg)
    creds = build_credentials(cfg, 3)
    good = codec.encode(msg(1, 0, 0.0, n=40), creds[1].signer, now=0.0)
    plain = Codec(CodecConfig(max_payload_bytes=400 - 16)).encode(msg(1, 0, 0.0, n=40))
    assert [len(p) for p in good] == [len(p) + 16 for p in plain]  # the tag is counted in every packet
    outsider = Codec(cfg, b"an outsider's own key").encode(msg(1, 1, 0.0), now=0.0)
    altered = reseal_crc(bytes(good[0][: HEADER_BYTES + 3]) + b"\x7f" + good[0][HEADER_BYTES + 4 :], 16)
    rx = Receiver(codec, creds[0].verifier, own_id=0, senders=range(3))
    assert len(rx.accept_many(good, now=0.05)[0].objects) == 40
    for bad in (outsider[0], altered):
        assert rx.accept(bad, now=0.05) is None
    assert rx.counts["auth_failed"] == 2 and rx.counts["accepted"] == len(good)
    # Insiders hold the group key: they can sign as anyone (documented), but not as the receiver itself
    # nor as an agent that does not exist.
    as_two = codec.encode(msg(2, 0, 0.0), creds[1].signer, now=0.0)
    assert rx.accept(as_two[0], now=0.05) is not None
    assert rx.accept(codec.encode(msg(0, 0, 0.0), creds[1].signer)[0], now=0.05) is None
    assert rx.accept(codec.encode(msg(9, 0, 0.0), creds[1].signer)[0], now=0.05) is None
    assert rx.counts["own_id"] == 1 and rx.counts["unknown_sender"] == 1


def test_freshness_rejects_old_timestamps_under_new_sequence_numbers() -> None:
    """A key holder resending an old timestamp under a new seq passed the window; the clock stops it."""
    cfg = CodecConfig(auth=True, max_time_delta_s=1.1, max_future_s=0.05)
    codec = Codec(cfg)
    creds = build_credentials(cfg, 2)
    rx = Receiver(codec, creds[0].verifier, own_id=0, senders=range(2))
    assert rx.accept(codec.encode(msg(1, 0, 10.0), creds[1].signer)[0], now=10.05) is not None
    old = codec.encode(msg(1, 1, 8.0), creds[1].signer)[0]  # new seq, timestamp 2 s old
    assert Receiver(codec, creds[0].verifier).accept(old) is not None  # without a clock it passes
    assert rx.accept(old, now=10.1) is None and rx.counts["stale"] == 1
    ahead = codec.encode(msg(1, 2, 10.5), creds[1].signer)[0]  # from the future
    assert rx.accept(ahead, now=10.1) is None and rx.counts["stale"] == 2
    assert rx.accept(codec.encode(msg(1, 3, 9.2), creds[1].signer)[0], now=10.1) is not None  # 0.9 s: fresh
    off = Receiver(Codec(CodecConfig(auth=True, max_time_delta_s=0.0)), creds[0].verifier)
    assert off.accept(old, now=10.1) is not None  # 0 disables the age check


# ------------------------------------------------------------------- ECDSA


def test_ecdsa_sizes_certificate_once_a_second_and_deterministic_bytes() -> None:
    cfg = CodecConfig(auth=True, auth_scheme="ecdsa", key_source="insecure_seed", cert_interval_s=1.0)
    codec = Codec(cfg)
    assert codec.header_bytes() == 36 + 82 and cfg.trailer_bytes == (82, 190)
    assert signing.CERT_BYTES == 116 and signing.TRAILER_CERT_BYTES - signing.TRAILER_DIGEST_BYTES == 108
    creds = build_credentials(cfg, 2, seed=3)
    rx = Receiver(codec, creds[1].verifier, own_id=1, senders=range(2))
    sizes = []
    for k in range(11):  # 5 Hz for 2 s: the certificate goes at t = 0, 1.0 and 2.0
        t = round(0.2 * k, 6)
        pk = codec.encode(msg(0, k, t, n=3), creds[0].signer, now=t)
        sizes.append(len(pk[0]))
        assert rx.accept(pk[0], now=t + 0.05) is not None
    base = 36 + 3 * codec.bytes_per_object(FIELDS)
    assert sizes == [base + (190 if k in (0, 5, 10) else 82) for k in range(11)]
    assert codec.message_bytes(3, FIELDS) == base + 82
    # Deterministic RFC 6979 signatures: the insecure seed mode gives byte-identical packets.
    again = build_credentials(cfg, 2, seed=3)
    assert codec.encode(msg(0, 0, 0.0), again[0].signer, now=0.0) == codec.encode(
        msg(0, 0, 0.0), build_credentials(cfg, 2, seed=3)[0].signer, now=0.0
    )


def test_ecdsa_rejects_forged_altered_unknown_and_insider_spoofing() -> None:
    cfg = CodecConfig(auth=True, auth_scheme="ecdsa", cert_interval_s=1.0)
    codec = Codec(cfg)
    creds = build_credentials(cfg, 3)
    rx = Receiver(codec, creds[0].verifier, own_id=0, senders=range(3))
    # Before any certificate: a digest-signed packet cannot be checked yet.
    first = codec.encode(msg(1, 0, 0.0), creds[1].signer, now=0.0)[0]  # carries the certificate
    later = codec.encode(msg(1, 1, 0.2), creds[1].signer, now=0.2)[0]  # digest only
    assert rx.accept(later, now=0.25) is None and rx.counts["unknown_cert"] == 1
    assert rx.accept(first, now=0.05) is not None and rx.accept(later, now=0.25) is not None
    # Altered: a record byte flipped, CRC recomputed: the signature fails.
    altered = reseal_crc(
        first[: HEADER_BYTES + 1] + bytes([first[HEADER_BYTES + 1] ^ 1]) + first[HEADER_BYTES + 2 :], 190
    )
    assert rx.accept(altered, now=0.3) is None and rx.counts["auth_failed"] == 1
    # Insider spoofing: agent 2 signs a packet whose header claims sender 1, with its own key and certificate.
    body = codec.encode(msg(1, 2, 0.4), creds[1].signer, now=0.4)[0]
    head = body[: len(body) - 82]  # header + records + CRC of a message "from 1"
    spoofed = head + creds[2].signer.seal(head, 2, 0.4)  # type: ignore[union-attr]
    assert rx.accept(spoofed, now=0.45) is None and rx.counts["bad_cert"] == 1
    # ... or attaching agent 1's certificate (public, learnt from the air) but signing with its own key.
    cert1 = creds[1].signer.certificate  # type: ignore[union-attr]
    fake = bytes((1, signing.KIND_CERT)) + cert1 + struct.pack("<Q", 400_000)
    fake_sig = creds[2].signer._key.sign(head + fake)  # type: ignore[union-attr]
    assert rx.accept(head + fake + fake_sig, now=0.45) is None and rx.counts["auth_failed"] == 2
    # An attacker's own authority: its certificate is not trusted.
    rogue = build_credentials(cfg, 3)[1].signer
    rogue_pk = codec.encode(msg(1, 3, 0.6), rogue, now=0.6)[0]
    assert rx.accept(rogue_pk, now=0.65) is None and rx.counts["bad_cert"] == 2
    # The honest sender is unaffected by all of this.
    assert rx.accept(codec.encode(msg(1, 4, 0.8), creds[1].signer, now=0.8)[0], now=0.85) is not None
    assert rx.counts["accepted"] == 3
    # A sender's credentials sign only for itself.
    with pytest.raises(MessageError) as e:
        codec.encode(msg(2, 0, 0.0), creds[1].signer)
    assert e.value.reason == "unknown_sender"
    # Stale generation time (signed, so a replayer cannot refresh it).
    stale = codec.encode(msg(1, 5, 0.0), creds[1].signer, now=0.0)[0]
    assert rx.accept(stale, now=2.0) is None and rx.counts["stale"] == 1


# ------------------------------------------------------------------- replay window


def test_replay_window_poisoning_by_one_forged_seq_is_recovered() -> None:
    """Auth off: one injected packet with seq newest + 2**31 - 1 used to make the window reject every later
    packet of that sender. Now the sender's next frame (a newer timestamp) re-anchors the window."""
    codec = Codec(CodecConfig(replay_window=64))
    honest = [codec.encode(msg(1, k, 0.2 * k))[0] for k in range(6)]
    poison = codec.encode(msg(1, 2 + 2**31 - 1, 0.4))[0]  # same time as honest frame 2
    # The attack, on the window without timestamps (the old behaviour): locked out for good.
    old = ReplayWindow(64)
    assert old.check_and_update(1, 2, 0) and old.check_and_update(1, 2 + 2**31 - 1, 0)
    assert not any(old.check_and_update(1, k, 0) for k in range(3, 200))
    rx = Receiver(codec, own_id=0, senders=range(3))
    assert all(rx.accept(p) is not None for p in honest[:3])
    assert rx.accept(poison) is not None  # indistinguishable from the sender without auth
    assert all(rx.accept(p) is not None for p in honest[3:])  # ... but it no longer locks the sender out
    assert rx.accept(honest[4]) is None and rx.accept(honest[1]) is None  # replays are still replays
    assert rx.counts["replay"] == 2


def test_replay_window_memory_is_bounded() -> None:
    w = ReplayWindow(8, max_senders=4)
    for s in range(100):
        assert w.check_and_update(s, 0, 0, 0)
    assert w.n_senders == 4
    rx = Receiver(Codec(CodecConfig()), own_id=0, senders=range(3))
    for s in range(3, 200):  # CRC-valid packets of agents that do not exist never reach the window
        rx.accept(Codec(CodecConfig()).encode(msg(s, 0, 0.0))[0])
    assert rx.counts["unknown_sender"] == 197 and rx._window.n_senders == 0  # type: ignore[union-attr]


# ------------------------------------------------------------------- hostile inputs


def bad_header(qdim: int, flags: int, n: int = 0) -> bytes:
    """A 36-byte packet with a valid magic and version but a wrong CRC."""
    head = HEADER.pack(MAGIC, (VERSION << 4) | 1, flags, 1, 0, 0, 1, n, qdim, 0, 0, 0, 0)
    return head + b"\0\0\0\0"


def test_layout_cache_is_bounded_under_a_flood_of_bad_headers() -> None:
    """About a million 36-byte headers with a bad CRC and varying query dim used to leave ~786k cache
    entries (+270 MB). Now only packets that passed length and CRC are cached, in a bounded cache."""
    codec = Codec(CodecConfig())
    rx = Receiver(codec)
    packets = [bad_header(q, 0x04 if q else 0x00) for q in range(1, 20001)]  # 20k distinct headers
    rx.accept_many(packets[:100])  # warm up (first-use allocations are not growth)
    gc.collect()
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    rx.accept_many(packets)
    gc.collect()
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    assert grown < 100_000, grown  # bytes: flat (the old cache grew ~270 B per distinct header: ~5 MB here)
    for _ in range(4):
        rx.accept_many(packets)
    assert rx.rejected == 100_100 == rx.counts["checksum"] + rx.counts["out_of_range"]
    assert len(codec._combos) == 0 and len(codec._formats) <= FORMAT_CACHE_SIZE
    # CRC-valid distinct headers (an attacker can compute a CRC) still cannot grow it past the bound.
    for q in range(1, 500):
        rx.accept(reseal_crc(bad_header(q, 0x04, n=0), 0))
    assert len(codec._combos) <= FORMAT_CACHE_SIZE


def test_wrong_types_are_message_errors_or_counted() -> None:
    codec = Codec(CodecConfig())
    for bad in (None, 5, "RP..", [b"x"], object()):
        with pytest.raises(MessageError) as e:
            codec.check_packet(bad)  # type: ignore[arg-type]
        assert e.value.reason == "bad_type"
    for bad in (None, 5, b"RP", (b"x",), [None]):
        with pytest.raises(MessageError) as e:
            codec.decode_checked(bad)  # type: ignore[arg-type]
        assert e.value.reason == "bad_type"
    with pytest.raises(MessageError) as e:
        codec.encode(None)  # type: ignore[arg-type]
    assert e.value.reason == "bad_type"
    rx = Receiver(codec)
    assert rx.accept_many(b"not a list of packets") == [] and rx.counts["bad_type"] == 1  # was one per byte
    assert rx.accept_many(None) == [] and rx.accept_many(7) == [] and rx.counts["bad_type"] == 3  # type: ignore[arg-type]
    assert rx.accept_many([None, 3, "x"]) == [] and rx.counts["bad_type"] == 6  # type: ignore[list-item]
    assert rx.accept(None) is None and rx.counts["bad_type"] == 7  # type: ignore[arg-type]


def test_receiver_rejects_own_id_and_unknown_senders_without_raising() -> None:
    """A CRC-valid packet claiming the receiver's own id crashed fusion (ValueError in env.step); one
    from an agent id that does not exist was accepted and fused."""
    codec = Codec(CodecConfig())
    rx = Receiver(codec, own_id=0, senders=range(3))
    assert rx.accept_many(codec.encode(msg(0, 0, 0.0))) == [] and rx.counts["own_id"] == 1
    assert rx.accept_many(codec.encode(msg(7, 0, 0.0))) == [] and rx.counts["unknown_sender"] == 1
    assert len(rx.accept_many(codec.encode(msg(2, 0, 0.0)))) == 1
    with pytest.raises(ConfigError):
        Receiver(codec, own_id=-1)


# ------------------------------------------------------------------- the env


SCENARIOS = ("intersection", "highway", "merge", "occluded_stop")


@pytest.mark.parametrize("scheme", ["hmac", "ecdsa"])
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_auth_runs_on_every_scenario(make_env, scenario: str, scheme: str) -> None:
    """``parallel_env(scen, codec={"auth": True})`` (the README's example) used to raise ConfigError."""
    env = make_env(scenario, codec={"auth": True, "auth_scheme": scheme})
    env.reset(seed=2)
    for _ in range(6):
        env.step({a: env.action_space(a).sample() * 0 for a in env.agents})
    counts = [r.counts for r in env.pipeline.receivers]
    assert sum(c["accepted"] for c in counts) > 0
    assert all(c["auth_failed"] == c["bad_cert"] == c["auth_missing"] == 0 for c in counts)


def _run(make_env, scheme: str, attack: bool, frames: int = 12) -> tuple[list, list]:
    """Frames of the intersection with an attacker injecting bad packets into every receiver's inbox."""
    env = make_env(
        "intersection", codec={"auth": scheme != "none", "auth_scheme": scheme if scheme != "none" else "hmac"}
    )
    env.reset(seed=5)
    pipe = env.pipeline
    codec, creds = pipe.codec, pipe.credentials
    captured: list[list[tuple[float, bytes]]] = [[] for _ in pipe.receivers]
    expect: dict[str, int] = {}

    def inject(j: int, honest: list[bytes], now: float) -> list[bytes]:
        bad: list[tuple[str, bytes]] = []
        t = now - 0.05
        signer = creds[1].signer
        h = honest[0]
        n_obj = struct.unpack_from("<H", h, 14)[0]
        trailer = len(h) - HEADER_BYTES - 4 - n_obj * codec.bytes_per_object(Fields(h[3] & 7))
        if scheme != "none":
            outsider = Codec(codec.cfg, b"outsider key, not the group's") if scheme == "hmac" else codec
            osigner = None if scheme == "hmac" else build_credentials(codec.cfg, 3)[1].signer
            bad.append(
                ("auth_failed" if scheme == "hmac" else "bad_cert", outsider.encode(msg(1, 99, t), osigner, now=t)[0])
            )
            flipped = bytearray(honest[0])
            flipped[22] ^= 0x01  # the sender's claimed x position
            bad.append(("auth_failed", reseal_crc(bytes(flipped), trailer)))
        mine = captured[j]
        if len(mine) > 1:  # the previous frame's packet: within the window; the first one: too old
            bad.append(("replay", mine[-2][1]))
            if now - mine[0][0] > codec.cfg.max_time_delta_s + 0.05:
                bad.append(("stale", mine[0][1]))
        if scheme != "ecdsa":  # insiders (or anyone, without auth) claiming the receiver's id / a non-agent
            bad.append(("own_id", codec.encode(msg(j, 5, t), signer, now=t)[0]))
            bad.append(("unknown_sender", codec.encode(msg(9, 5, t), signer, now=t)[0]))
        else:  # an insider (agent 1, with its own key and certificate) signing as agent 2
            head = signed_body(codec, codec.encode(msg(2, 5, t), build_credentials(codec.cfg, 3)[2].signer, now=t)[0])
            insider = copy.copy(signer)  # a copy, so the honest sender's certificate timing stays as it is
            insider._last_cert = None  # attach its certificate: every receiver can check who signed
            bad.append(("bad_cert", head + insider.seal(head, 1, t)))
        for reason, _ in bad:
            expect[reason] = expect.get(reason, 0) + 1
        return honest + [p for _, p in bad]

    for j, rx in enumerate(pipe.receivers):
        orig = rx.accept_many

        def wrapped(packets, now=None, j=j, orig=orig):
            packets = list(packets)
            if packets:
                captured[j].append((now - 0.05, packets[0]))
            return orig(inject(j, packets, now) if attack and packets else packets, now)

        rx.accept_many = wrapped
    fused, tracks = [], []
    for _ in range(frames):
        env.step({a: env.action_space(a).sample() * 0 for a in env.agents})
        rec = env.record
        fused.append([a.fused.objects.pos.copy() if a.fused is not None else None for a in rec.agents])
        tracks.append([a.tracks.objects.pos.copy() if a.tracks is not None else None for a in rec.agents])
    env.close()  # libsumo: one simulation per process
    counts = {}
    for rx in pipe.receivers:
        for k, v in rx.counts.items():
            counts[k] = counts.get(k, 0) + v
    if attack:
        for reason, n in expect.items():
            assert counts[reason] == n, (reason, counts[reason], n)
    return [fused, tracks], [counts["accepted"]]


@pytest.mark.parametrize("scheme", ["none", "hmac", "ecdsa"])
def test_injected_attacks_rejected_and_counted_honest_traffic_unaffected(make_env, scheme: str) -> None:
    clean, acc_clean = _run(make_env, scheme, attack=False)
    hit, acc_hit = _run(make_env, scheme, attack=True)
    assert acc_hit == acc_clean  # every honest packet still accepted
    for a, b in zip(clean, hit, strict=True):
        for fa, fb in zip(a, b, strict=True):
            for x, y in zip(fa, fb, strict=True):
                assert (x is None and y is None) or np.array_equal(x, y)


def test_ecdsa_bytes_on_the_channel_include_the_trailer(make_env) -> None:
    sent: list[list[int]] = [[], []]
    for k, codec in enumerate(({}, {"auth": True, "auth_scheme": "ecdsa"})):
        env = make_env("intersection", codec=codec)
        env.reset(seed=4)
        ch = env.pipeline.channel
        send = ch.send

        def rec(now, src, packets, measured_at, send=send, k=k):
            sent[k].extend(len(p) for p in packets)
            return send(now, src, packets, measured_at=measured_at)

        ch.send = rec
        for _ in range(8):
            env.step({a: env.action_space(a).sample() * 0 for a in env.agents})
        env.close()
    assert len(sent[0]) == len(sent[1]) > 0
    extra = sorted(b - a for a, b in zip(sent[0], sent[1], strict=True))
    # 82 B per packet; 190 B in each sender's first packet (8 frames < 1 s: one certificate each).
    assert set(extra) == {82, 190} and extra.count(190) == 3


def test_hmac_auth_changes_bytes_not_what_the_env_computes(make_env) -> None:
    """Authentication changes what is on the air (bytes), not what the env computes from honest traffic."""
    obs = []
    for codec in ({}, {"auth": True}):
        env = make_env("highway", codec=codec)
        env.reset(seed=3)
        for _ in range(5):
            o, *_ = env.step({x: env.action_space(x).sample() * 0 for x in env.agents})
        obs.append(o)
        env.close()
    assert_identical(obs[0], obs[1])
