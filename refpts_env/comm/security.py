"""Each agent's packet-security credentials for a scenario: what the pipeline hands senders and receivers.

:func:`build_credentials` turns the scenario's :class:`~refpts_env.comm.codec.CodecConfig` and its number of
agents into one :class:`AgentCredentials` per agent, made anew each episode:

* auth off: no credentials (``signer`` and ``verifier`` None).
* ``auth_scheme = "hmac"``: one group key, shared by every agent (:class:`~refpts_env.comm.auth.HmacAuth`):
  outsiders cannot forge or alter packets; insiders can sign as anyone.
* ``auth_scheme = "ecdsa"``: a certificate authority made for the episode issues each agent a P-256 key
  pair and certificate; agent ``i`` holds only its own private key (:class:`~refpts_env.comm.signing.EcdsaSigner`)
  and a verifier that trusts only the authority's public key (:class:`~refpts_env.comm.signing.EcdsaVerifier`),
  learning the others' certificates from the air. The authority's private key is dropped once the
  certificates are issued.

Keys come from ``CodecConfig.key_source`` (:mod:`refpts_env.comm.keys`): the OS's random source by default,
never from the seed unless ``"insecure_seed"`` asks for it.

Use::

    creds = build_credentials(cfg.comm.codec, n_agents, seed=episode_seed)
    packets = codec.encode(msg, creds[i].signer, now=t)
    rx = Receiver(codec, creds[j].verifier, own_id=j, senders=range(n_agents))
"""

from __future__ import annotations

from dataclasses import dataclass

from refpts_env.comm.auth import HmacAuth, PacketSigner, PacketVerifier
from refpts_env.comm.codec import CodecConfig
from refpts_env.comm.keys import insecure_key_from_seed, key_from_secret, random_key, read_secret
from refpts_env.config import ConfigError


@dataclass(frozen=True, eq=False)
class AgentCredentials:
    """One agent's credentials: how it signs what it sends and verifies what it receives.

    Attributes:
        agent_id: the agent's sender id (its index in ``possible_agents``).
        signer: signs this agent's packets (None without auth).
        verifier: verifies packets this agent receives (None without auth; stateful with ECDSA).
    """

    agent_id: int
    signer: PacketSigner | None
    verifier: PacketVerifier | None


def _material(cfg: CodecConfig, label: str, seed: int | None, secret: bytes | None) -> bytes | None:
    """Key material for ``label`` from the configured source (None: let the key generator draw it)."""
    if cfg.key_source == "random":
        return None
    if cfg.key_source == "secret":
        return key_from_secret(secret or read_secret(cfg.secret_env), label)
    if seed is None:
        raise ConfigError('CodecConfig.key_source "insecure_seed" needs the episode seed')
    return insecure_key_from_seed(int(seed), label)


def build_credentials(
    cfg: CodecConfig, n_agents: int, *, seed: int | None = None, secret: bytes | None = None
) -> tuple[AgentCredentials, ...]:
    """Credentials for agents ``0 .. n_agents - 1`` under ``cfg`` (see the module doc).

    Args:
        cfg: the scenario's codec configuration.
        n_agents: number of agents (sender ids ``0 .. n_agents - 1``).
        seed: the episode seed (used only by ``key_source = "insecure_seed"``).
        secret: the user secret for ``key_source = "secret"`` (None: read it from ``cfg.secret_env``).

    Raises:
        ConfigError: a secret is missing or short, the insecure mode has no seed, or ECDSA lacks ``cryptography``.
    """
    if isinstance(n_agents, bool) or not isinstance(n_agents, int) or not 1 <= n_agents <= 32767:
        raise ConfigError(f"n_agents must be an integer in [1, 32767], got {n_agents!r}")
    if not cfg.auth:
        return tuple(AgentCredentials(i, None, None) for i in range(n_agents))
    if cfg.auth_scheme == "hmac":
        key = _material(cfg, "hmac-group-key", seed, secret) or random_key()
        return tuple(
            AgentCredentials(i, HmacAuth(key, cfg.tag_bytes), HmacAuth(key, cfg.tag_bytes)) for i in range(n_agents)
        )
    from refpts_env.comm.signing import CertificateAuthority, EcdsaSigner, EcdsaVerifier

    ca = CertificateAuthority(_material(cfg, "ecdsa-ca", seed, secret))
    window = cfg.max_time_delta_s if cfg.max_time_delta_s > 0 else None
    out = []
    for i in range(n_agents):
        signer = EcdsaSigner(i, ca, _material(cfg, f"ecdsa-agent-{i}", seed, secret), cfg.cert_interval_s)
        verifier = EcdsaVerifier(
            ca.anchor, max_certs=max(16, 2 * n_agents), max_time_delta_s=window, max_future_s=cfg.max_future_s
        )
        out.append(AgentCredentials(i, signer, verifier))
    return tuple(out)


__all__ = ["AgentCredentials", "build_credentials"]
