"""The mission's link and security tables: ``[zenoh]`` (with ``tls``, user/password and the allowed
senders), ``[mqtt]`` (with ``tls``) and ``[security]`` (MAVLink 2 signing key files).
docs/security.md describes what each protects; ``swarmgcs.config`` re-exports them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, ValidationInfo, field_validator, model_validator

from swarmgcs.config_types import EndpointStr, FileStr, PrefixStr, SenderList
from swarmgcs.config_types import StrictModel as _Strict

__all__ = ["AllowedSenders", "Mqtt", "MqttTls", "Security", "Zenoh", "ZenohTls"]


class ZenohTls(_Strict):
    """Mutual TLS on every Zenoh link (``tls/...`` endpoints): PEM files (docs/security.md)."""

    root_ca: FileStr  # the CA that signed every peer's certificate
    cert: FileStr  # this node's certificate (presented when listening and when connecting)
    key: FileStr  # its private key
    verify_name: bool = True  # the peer certificate must name the host connected to (SAN)


class AllowedSenders(_Strict):
    """Which ``sender`` may publish each key (anything else is rejected and counted).

    ``agent_state`` absent: ``uav/<id>/state`` only from ``agent-<ids>`` whose ids include id
    (what ``swarmgcs agent`` sends)."""

    target_truth: SenderList = Field(default_factory=lambda: ["sitl_stub"])
    vehicle_truth: SenderList = Field(default_factory=lambda: ["sitl_stub"])
    clock: SenderList = Field(default_factory=lambda: ["sitl_stub"])
    agent_state: SenderList | None = None


class Zenoh(_Strict):
    """Zenoh session (default: loopback peer, multicast scouting off).

    ``tls``: mutual TLS (every endpoint ``tls/...``, plain links refused); ``user`` with
    ``password`` or ``password_file``: Zenoh's user/password authentication of the links this
    node opens; ``users_file`` (``user:password`` lines): who may open a link to this node's
    listeners. Both are Zenoh's own transport features (swarmgcs/bus.py ``zenoh_config``)."""

    prefix: PrefixStr = "swarm"  # key expressions are <prefix>/<mission name>/...: no wildcards
    mode: Literal["peer", "client"] = "peer"
    listen: Annotated[list[EndpointStr], Field(max_length=64)] = Field(default_factory=list)
    connect: Annotated[list[EndpointStr], Field(max_length=64)] = Field(default_factory=list)
    multicast_scouting: bool = False
    tls: ZenohTls | None = None
    user: Annotated[str, Field(min_length=1, max_length=128, pattern=r"^[^:\s]+$")] | None = None
    password: Annotated[str, Field(min_length=1, max_length=1000, pattern=r"^\S+$")] | None = None
    password_file: FileStr | None = None  # its first line is the password
    users_file: FileStr | None = None
    allowed_senders: AllowedSenders = Field(default_factory=AllowedSenders)

    @model_validator(mode="after")
    def _check_auth(self) -> Zenoh:
        if self.password is not None and self.password_file is not None:
            raise ValueError("give password or password_file, not both")
        if (self.password is not None or self.password_file is not None) and self.user is None:
            raise ValueError("password needs user")
        if self.user is not None and self.password is None and self.password_file is None:
            raise ValueError("user needs password or password_file")
        if self.tls is not None:
            for key in ("listen", "connect"):
                for k, ep in enumerate(getattr(self, key)):
                    if not ep.startswith("tls/"):
                        raise ValueError(f"{key}[{k}] = {ep!r}: with tls set every endpoint must be tls/HOST:PORT")
        if self.password_file is not None and not self.password_text():
            raise ValueError("password_file: its first line (the password) is empty")
        if self.multicast_scouting and (self.tls is not None or self.user is not None):
            raise ValueError("multicast_scouting must be off on an authenticated bus (scouting is unauthenticated)")
        return self

    @property
    def authenticated(self) -> bool:
        return self.tls is not None or self.user is not None or self.users_file is not None

    def password_text(self) -> str | None:
        """The password (from ``password`` or the first line of ``password_file``); never logged."""
        if self.password is not None:
            return self.password
        if self.password_file is None:
            return None
        lines = Path(self.password_file).read_text(encoding="utf-8", errors="replace").splitlines()
        return lines[0].strip() if lines else ""


class MqttTls(_Strict):
    """TLS to the MQTT broker: ``ca`` verifies it (system CAs when absent); ``cert`` + ``key``:
    this client's certificate (mutual TLS)."""

    ca: FileStr | None = None
    cert: FileStr | None = None
    key: FileStr | None = None

    @model_validator(mode="after")
    def _pair(self) -> MqttTls:
        if (self.cert is None) != (self.key is None):
            raise ValueError("cert and key go together")
        return self


class Mqtt(_Strict):
    """MQTT telemetry out / operator commands in."""

    host: Annotated[str, Field(min_length=1, max_length=253, pattern=r"^[A-Za-z0-9_.:\[\]-]+$")] = "127.0.0.1"
    port: Annotated[int, Field(ge=1, le=65535)] = 1883
    username: Annotated[str, Field(max_length=1000)] | None = None
    password: Annotated[str, Field(max_length=1000)] | None = None
    # true: TLS, the broker verified against ca_file (or the system CAs); a table: TLS with
    # {ca, cert, key} (cert + key: a client certificate for brokers that require one)
    tls: bool | MqttTls = False
    ca_file: Annotated[str, Field(min_length=1, max_length=1000)] | None = None
    state_rate_hz: Annotated[float, Field(gt=0.0, le=50.0)] = 5.0
    queue_size: Annotated[int, Field(ge=1, le=100000)] = 1000
    topic_prefix: PrefixStr = "swarmgcs"  # topics are <prefix>/<mission name>/...: no wildcards


class Security(_Strict):
    """Link authentication. ``mavlink_key_file``: a file of exactly 32 raw bytes (``swarmgcs keys new
    PATH`` makes one, mode 0600), the MAVLink 2 signing key of every vehicle link without a key of
    its own (``[[vehicles]] mavlink_key_file``); ``~`` is expanded, a relative path is relative to
    the working directory. Every key file is checked at load (it must exist and hold 32 bytes)
    unless ``create_key`` is true: then ``swarmgcs start`` and ``swarmgcs keys provision`` create
    missing ones at first use. The bundled simulator signs each vehicle with its key (``[sitl]
    signing_key_hex`` unset). Only paths are ever held here, printed or logged, never a key."""

    create_key: bool = False
    mavlink_key_file: Annotated[str, Field(min_length=1, max_length=1000)] | None = None

    @field_validator("mavlink_key_file")
    @classmethod
    def _key_file(cls, v: str | None, info: ValidationInfo) -> str | None:
        if v is not None and not info.data.get("create_key", False):
            from swarmgcs.mavlink.keys import read_key_file

            read_key_file(v)  # KeyFileError (a ValueError) names the path, never the key
        return v
