"""Service settings: one ``BaseSettings`` class, from flags or ``SHAPDRIVE_*`` variables."""

from __future__ import annotations

import ipaddress
import re
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

LOOPBACK = frozenset({"127.0.0.1", "::1", "localhost"})
WILDCARDS = frozenset({"0.0.0.0", "::", ""})
"""Bind addresses that mean every interface: no one name a request would give."""
_NAME = re.compile(r"[A-Za-z0-9._-]+")


class Settings(BaseSettings):
    """How the service runs. Secure by default: loopback, no CORS, size limits."""

    model_config = SettingsConfigDict(env_prefix="SHAPDRIVE_", extra="ignore")

    analysis: Path = Path("out/demo/analysis")
    """The analysis folder written by ``shapdrive analyze``."""
    compare_with: Path | None = None
    """A second analysis; ``GET /compare`` then answers how the two differ."""
    host: str = "127.0.0.1"
    """Bind address. Anything but loopback requires :attr:`api_key`."""
    port: int = Field(default=8000, ge=1, le=65535)
    api_key: SecretStr | None = None
    """Checked on every request but ``/healthz`` (header ``X-API-Key`` or ``Authorization:
    Bearer``). Env: ``SHAPDRIVE_API_KEY``."""
    batch_cap: int = Field(default=1024, ge=1, le=100_000)
    """Most states in one ``/explain/batch`` call."""
    max_body_bytes: int = Field(default=1 << 20, ge=1024)
    """Largest request body [bytes]; larger gets 413."""
    cors_origins: list[str] = Field(default_factory=list)
    """Origins allowed by CORS; empty (the default) turns CORS off."""
    trusted_hosts: list[str] = Field(default_factory=list)
    """Host names a request may give in its ``Host`` header besides the loopback names and
    the bound address (:meth:`trusted_names`); any other gets 400, so that a web page
    cannot reach the service by rebinding its own name to this machine (DNS rebinding).
    Env: ``SHAPDRIVE_TRUSTED_HOSTS``, a JSON list."""
    compute: Literal["hybrid", "process", "inline"] = "hybrid"
    """Where explanations are computed (see :mod:`service.compute`): ``hybrid`` (the event
    loop and one compute process share the work), ``process`` (compute processes only) or
    ``inline`` (the event loop only)."""
    compute_workers: int = Field(default=2, ge=1, le=64)
    """Compute processes with ``compute = "process"`` (hybrid uses one beside the loop).
    Env: ``SHAPDRIVE_COMPUTE_WORKERS``."""
    compute_timeout: float = Field(default=300.0, gt=0)
    """Seconds a compute process may hold one job [s]. Past it the process is taken for
    hung, killed and replaced, and its job computed once more; a job that times out twice
    is answered 503. The default is far above the largest batch's time (BENCHMARKS.md).
    Env: ``SHAPDRIVE_COMPUTE_TIMEOUT``."""

    @field_validator("trusted_hosts")
    @classmethod
    def _bare_names(cls, names: list[str]) -> list[str]:
        """A name alone: a port, a scheme or a path would never match a ``Host``."""
        for name in names:
            if not (_NAME.fullmatch(name) or _ipv6(name.removeprefix("[").removesuffix("]"))):
                raise ValueError(
                    f"trusted host {name!r} is not a host name: give the name alone "
                    "(no scheme, port or path), e.g. --trusted-host my.box"
                )
        return names

    def trusted_names(self) -> frozenset[str]:
        """The names the service answers to: loopback's, the bound address unless it is a
        wildcard, and :attr:`trusted_hosts`."""
        bound = frozenset() if self.host in WILDCARDS else frozenset({self.host})
        return LOOPBACK | bound | frozenset(self.trusted_hosts)

    def require_key_off_loopback(self) -> None:
        if self.host not in LOOPBACK and self.api_key is None:
            raise ValueError(
                f"binding {self.host} exposes the service beyond this machine: give an API key "
                "with --api-key or SHAPDRIVE_API_KEY, or bind 127.0.0.1"
            )


def _ipv6(text: str) -> bool:
    try:
        ipaddress.IPv6Address(text)
    except ValueError:
        return False
    return True


@lru_cache
def get_settings() -> Settings:
    return Settings()
