"""All the codecs of one configuration, built once from the DBC.

:func:`build_codecs` is what the gateway, the simulated plant and the tools call. The result
also routes a frame to its codec by COB-ID (:meth:`Codecs.decode`), which is how the receive
path and the ``decode`` view turn any frame into a reading or an :class:`Invalid`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import can
import cantools.database

from drivers.common import Invalid, load_dbc
from drivers.contracts import Device, Node
from drivers.diag import Diag, GatewayDiagCodec
from drivers.encoder import EncoderCodec, EncoderReading
from drivers.errors import DriverError
from drivers.heartbeat import Heartbeat, HeartbeatCodec
from drivers.loadcell import LoadCellCodec, LoadCellReading
from drivers.plc import (
    GatewayStatus,
    GatewayStatus2,
    GatewayStatusCodec,
    PlcCommand,
    PlcCommandCodec,
)
from drivers.secoc import PlcAuth, PlcAuthCodec
from drivers.valve import ValveCommand, ValveCommandCodec, ValveStatus, ValveStatusCodec

Reading = (
    EncoderReading
    | LoadCellReading
    | ValveCommand
    | ValveStatus
    | PlcCommand
    | PlcAuth
    | GatewayStatus
    | GatewayStatus2
    | Heartbeat
    | Diag
)
"""Every frozen reading a codec can produce."""


class _Decoder(Protocol):
    def decode(self, msg: can.Message) -> Reading | Invalid: ...


@dataclass(frozen=True)
class Codecs:
    """The codecs of every device on the bus, with their frame ids.

    Attributes:
        encoder, loadcell, valve_command, valve_status, plc_command, gateway_status: the codecs.
        heartbeat: heartbeat codec per node name (gateway, encoder, loadcell, valve, plc).
        gateway_diag: the gateway's diagnostic frame (GATEWAY_DIAG).
        plc_auth: the PLC command's SecOC-style authenticator (PLC_AUTH, :mod:`drivers.secoc`);
            routed always, acted on only with ``plc.authentication: secoc``.
        routes: frame id -> (device, codec); every id the gateway knows.
    """

    db: cantools.database.can.Database
    encoder: EncoderCodec
    loadcell: LoadCellCodec
    valve_command: ValveCommandCodec
    valve_status: ValveStatusCodec
    plc_command: PlcCommandCodec
    gateway_status: GatewayStatusCodec
    heartbeat: dict[str, HeartbeatCodec]
    gateway_diag: GatewayDiagCodec
    plc_auth: PlcAuthCodec
    routes: dict[int, tuple[Device, _Decoder]] = field(default_factory=dict)

    def decode(self, msg: can.Message) -> tuple[Device, Reading | Invalid]:
        """Route ``msg`` by id and decode it: ``(device, reading or Invalid)``.

        Unknown ids give ``(Device.UNKNOWN, Invalid)``. Never raises.
        """
        route = None if msg.is_extended_id else self.routes.get(msg.arbitration_id)
        if route is None:
            kind = "extended " if msg.is_extended_id else ""
            return Device.UNKNOWN, Invalid(
                float(msg.timestamp),
                msg.arbitration_id,
                f"unknown {kind}id 0x{msg.arbitration_id:X}",
            )
        name, codec = route
        return name, codec.decode(msg)

    def filters(self, *, plc_auth: bool = True) -> list[dict[str, int | bool]]:
        """python-can ``can_filters`` matching exactly the ids in :attr:`routes` (without
        PLC_AUTH's when ``plc_auth`` is False: ``plc.authentication: none``)."""
        skip = None if plc_auth else self.plc_auth.frame_id
        return [
            {"can_id": fid, "can_mask": 0x7FF, "extended": False}
            for fid in sorted(self.routes)
            if fid != skip
        ]


def build_codecs_from_db(
    db: cantools.database.can.Database, nodes: dict[str, int], counts_per_turn: int
) -> Codecs:
    """Codecs for a loaded DBC, node ids by device name and the encoder resolution."""
    heartbeat = {name: HeartbeatCodec(db, name, node) for name, node in nodes.items()}
    codecs = Codecs(
        db=db,
        encoder=EncoderCodec(db, nodes["encoder"], counts_per_turn),
        loadcell=LoadCellCodec(db, nodes["loadcell"]),
        valve_command=ValveCommandCodec(db, nodes["valve"]),
        valve_status=ValveStatusCodec(db, nodes["valve"]),
        plc_command=PlcCommandCodec(db, nodes["plc"]),
        gateway_status=GatewayStatusCodec(db, nodes["gateway"]),
        heartbeat=heartbeat,
        gateway_diag=GatewayDiagCodec(db, nodes["gateway"]),
        plc_auth=PlcAuthCodec(db, nodes["plc"]),
    )
    # E2E masquerading: a command frame on the other command id must fail its CRC.
    plc_ids, valve_ids = codecs.plc_command.data_id_list, codecs.valve_command.data_id_list
    same = [i for i in range(len(plc_ids)) if plc_ids[i] == valve_ids[i]]
    if same:
        raise DriverError(
            f"DBC: PLC_COMMAND and VALVE_RPDO1 share E2E data id(s) at counter(s) {same}; "
            "their E2E_DataIDList must differ at every counter value"
        )
    routes: dict[int, tuple[Device, _Decoder]] = {
        codecs.encoder.frame_id: (Device.ENCODER, codecs.encoder),
        codecs.loadcell.frame_id: (Device.LOADCELL, codecs.loadcell),
        codecs.valve_command.frame_id: (Device.VALVE_COMMAND, codecs.valve_command),
        codecs.valve_status.frame_id: (Device.VALVE, codecs.valve_status),
        codecs.plc_command.frame_id: (Device.PLC, codecs.plc_command),
        codecs.gateway_status.frame_id: (Device.GATEWAY_STATUS, codecs.gateway_status),
        codecs.gateway_status.frame_id2: (Device.GATEWAY_STATUS, codecs.gateway_status),
        codecs.gateway_diag.frame_id: (Device.GATEWAY_DIAG, codecs.gateway_diag),
    }
    for name, hb in heartbeat.items():
        routes[hb.frame_id] = (Device.heartbeat(Node(name)), hb)
    if codecs.plc_auth.frame_id in routes:
        raise DriverError(
            f"DBC: PLC_AUTH's COB-ID 0x{codecs.plc_auth.frame_id:X} is already "
            f"{routes[codecs.plc_auth.frame_id][0].value}'s"
        )
    routes[codecs.plc_auth.frame_id] = (Device.PLC_AUTH, codecs.plc_auth)
    codecs.routes.update(routes)
    return codecs


class _NodeSettings(Protocol):
    def by_name(self) -> dict[str, int]: ...


class _PlantSettings(Protocol):
    @property
    def encoder_counts_per_turn(self) -> int: ...


class CodecSettings(Protocol):
    """What :func:`build_codecs` reads of a configuration (``gateway.config.GatewayConfig``)."""

    @property
    def dbc_path(self) -> Path:
        """Absolute path of the DBC file."""

    @property
    def nodes(self) -> _NodeSettings:
        """Node ids; ``by_name()`` gives them keyed by device name."""

    @property
    def plant(self) -> _PlantSettings:
        """The plant section; ``encoder_counts_per_turn`` is the encoder resolution."""


def build_codecs(cfg: CodecSettings) -> Codecs:
    """All codecs for a configuration (its DBC, node ids and encoder resolution).

    Raises:
        DriverError: the DBC cannot be loaded or lacks a message or signal.
    """
    db = load_dbc(str(cfg.dbc_path))
    return build_codecs_from_db(db, cfg.nodes.by_name(), cfg.plant.encoder_counts_per_turn)
