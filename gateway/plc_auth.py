"""The SecOC-style authentication of the PLC's commands, as configured (``plc:``).

:func:`plc_auth_settings` turns a configuration into what the receiver needs
(:class:`PlcAuthSettings`, the key read from ``plc.key_file`` and checked by
:func:`gateway.config.read_plc_key`), or None with ``plc.authentication: none``. The frame
layout and the MAC are :mod:`drivers.secoc`; what the receiver does with them is
:mod:`gateway.receiver` (``Receiver``'s ``plc_auth``). The key lives in a
:class:`~drivers.secoc.SecOcKey`, whose ``repr`` hides it: it is never logged, printed or
recorded.
"""

from __future__ import annotations

from dataclasses import dataclass

from drivers.secoc import SecOcKey
from gateway.config import GatewayConfig, PlcAuthentication, read_plc_key
from gateway.errors import ConfigError


@dataclass(frozen=True, slots=True)
class PlcAuthSettings:
    """What the receiver needs to authenticate PLC commands.

    Attributes:
        key: the AES-128 key (hidden in ``repr``).
        timeout_s: a command whose authenticator has not arrived this long after it is not
            trusted, s (``plc.auth_timeout_s``).
    """

    key: SecOcKey
    timeout_s: float = 0.1


def load_plc_key(cfg: GatewayConfig) -> SecOcKey | None:
    """The configured key, or None with ``plc.authentication: none``.

    Raises:
        ConfigError: one ``plc.key_file: ...`` line (missing, wrong mode or size).
    """
    if cfg.plc.authentication != PlcAuthentication.SECOC:
        return None
    path = cfg.plc_key_path
    if path is None:
        raise ConfigError(["plc.key_file: required with plc.authentication: secoc"])
    return SecOcKey(read_plc_key(path))


def plc_auth_settings(cfg: GatewayConfig) -> PlcAuthSettings | None:
    """The receiver's authentication settings, or None with ``plc.authentication: none``.

    Raises:
        ConfigError: the key file is refused (one line).
    """
    key = load_plc_key(cfg)
    return None if key is None else PlcAuthSettings(key, cfg.plc.auth_timeout_s)
