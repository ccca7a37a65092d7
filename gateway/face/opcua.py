"""The face's OPC UA server (asyncua): a browsable, read-only view of the gateway and its devices.

Address space (namespace = ``face.opcua.application_uri``)::

    Objects/Reclaimer/                      folder
        Gateway, Encoder, LoadCell, Valve, Plc   one object per device
            <Variable>                      NodeId "ns=N;s=<Object>.<Variable>", read-only,
                                            Description, and for analog values the
                                            EngineeringUnits (EUInformation) and EURange
                                            properties; State, TripCode, ModeRequest and
                                            NmtState are enumerations (DataTypes below)
    Types: GatewayState, TripCode, PlcMode, NmtState enumerations;
           TripEventType and ResetEventType (subtypes of BaseEventType) with TripCode,
           GatewayState, PreviousState and Cause, emitted by the Gateway object and Server.

Every value carries its quality: Good while its frame is fresh, UncertainLastUsableValue once
older than ``face.stale_after_s``, BadNoCommunication once older than
``face.no_communication_after_s`` or before any frame; the SourceTimestamp is when the face
received the frame.

Security: only SignAndEncrypt endpoints of the configured policies; only user-name tokens
(anonymous is rejected); the client's application certificate must be in ``pki/trusted``
(refused ones are saved in ``pki/rejected``); the permission ruleset lets a logged-in user
browse, read and subscribe, never write, call or change the address space. A session on an
unencrypted channel is refused: without the channel's certificate there is no user.
"""

from __future__ import annotations

import datetime
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from importlib.metadata import version
from pathlib import Path
from typing import Any

from asyncua import Server, ua
from asyncua.common.node import Node
from asyncua.common.utils import ServiceError
from asyncua.crypto.permission_rules import PermissionRuleset, User, UserRole
from asyncua.server.event_generator import EventGenerator
from cryptography import x509
from cryptography.hazmat.primitives import hashes

from drivers.heartbeat import NmtState
from drivers.plc import PlcMode
from gateway.face.auth import UserTable
from gateway.face.model import DEVICES, FaceEvent, FaceState, Kind, Quality, VarSpec, View
from gateway.face.pki import Pki, load_certificate, private_dir, write_private
from gateway.safety import State, TripCode

log = logging.getLogger(__name__)

POLICIES: dict[str, ua.SecurityPolicyType] = {
    "Basic256Sha256": ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt,
    "Aes128Sha256RsaOaep": ua.SecurityPolicyType.Aes128Sha256RsaOaep_SignAndEncrypt,
    "Aes256Sha256RsaPss": ua.SecurityPolicyType.Aes256Sha256RsaPss_SignAndEncrypt,
}
"""Config name -> the only mode offered for it (SignAndEncrypt)."""

OBJECT_NAMES = {
    "gateway": "Gateway",
    "encoder": "Encoder",
    "loadcell": "LoadCell",
    "valve": "Valve",
    "plc": "Plc",
}

ENUM_TYPE_NAMES: dict[type[IntEnum], str] = {
    State: "GatewayState",
    TripCode: "TripCode",
    PlcMode: "PlcMode",
    NmtState: "NmtState",
}

_READ_ONLY_SERVICES = frozenset(
    ua.NodeId(i)
    for i in (
        ua.ObjectIds.CreateSessionRequest_Encoding_DefaultBinary,
        ua.ObjectIds.CloseSessionRequest_Encoding_DefaultBinary,
        ua.ObjectIds.ActivateSessionRequest_Encoding_DefaultBinary,
        ua.ObjectIds.ReadRequest_Encoding_DefaultBinary,
        ua.ObjectIds.BrowseRequest_Encoding_DefaultBinary,
        ua.ObjectIds.BrowseNextRequest_Encoding_DefaultBinary,
        ua.ObjectIds.GetEndpointsRequest_Encoding_DefaultBinary,
        ua.ObjectIds.FindServersRequest_Encoding_DefaultBinary,
        ua.ObjectIds.TranslateBrowsePathsToNodeIdsRequest_Encoding_DefaultBinary,
        ua.ObjectIds.CreateSubscriptionRequest_Encoding_DefaultBinary,
        ua.ObjectIds.ModifySubscriptionRequest_Encoding_DefaultBinary,
        ua.ObjectIds.DeleteSubscriptionsRequest_Encoding_DefaultBinary,
        ua.ObjectIds.TransferSubscriptionsRequest_Encoding_DefaultBinary,
        ua.ObjectIds.CreateMonitoredItemsRequest_Encoding_DefaultBinary,
        ua.ObjectIds.ModifyMonitoredItemsRequest_Encoding_DefaultBinary,
        ua.ObjectIds.DeleteMonitoredItemsRequest_Encoding_DefaultBinary,
        ua.ObjectIds.PublishRequest_Encoding_DefaultBinary,
        ua.ObjectIds.RepublishRequest_Encoding_DefaultBinary,
        ua.ObjectIds.CloseSecureChannelRequest_Encoding_DefaultBinary,
        ua.ObjectIds.SetMonitoringModeRequest_Encoding_DefaultBinary,
        ua.ObjectIds.SetPublishingModeRequest_Encoding_DefaultBinary,
        ua.ObjectIds.RegisterNodesRequest_Encoding_DefaultBinary,
        ua.ObjectIds.UnregisterNodesRequest_Encoding_DefaultBinary,
    )
)


class ReadOnlyRuleset(PermissionRuleset):  # type: ignore[misc]
    """Logged-in users may browse, read and subscribe; nobody may write, call methods,
    update history or change the address space."""

    def check_validity(self, user: User | None, action_type_id: ua.NodeId, body: Any) -> bool:
        """True if ``user`` may make this request."""
        if user is None or user.role != UserRole.User:
            return False
        return action_type_id in _READ_ONLY_SERVICES


def fingerprint(cert: x509.Certificate) -> bytes:
    """SHA-256 fingerprint of a certificate."""
    return cert.fingerprint(hashes.SHA256())


class TrustList:
    """The trusted client certificates of ``pki/trusted`` (re-read when the directory changes);
    refused certificates are saved in ``pki/rejected`` as ``<sha256>.der``."""

    def __init__(self, pki: Pki) -> None:
        self.pki = pki
        self._stamp: tuple[tuple[str, int, int], ...] | None = None
        self._trusted: dict[bytes, x509.Certificate] = {}

    def _reload(self) -> None:
        entries = []
        for p in sorted(self.pki.trusted.iterdir()):
            try:
                st = p.stat()
            except OSError:
                continue
            entries.append((p.name, st.st_mtime_ns, st.st_size))
        stamp = tuple(entries)
        if stamp == self._stamp:
            return
        trusted: dict[bytes, x509.Certificate] = {}
        for name, _, _ in entries:
            path = self.pki.trusted / name
            try:
                cert = load_certificate(path.read_bytes())
            except (OSError, ValueError) as e:
                log.warning("pki/trusted/%s: not a certificate (%s); ignored", name, e)
                continue
            trusted[fingerprint(cert)] = cert
        self._trusted, self._stamp = trusted, stamp
        log.info("trust list: %d client certificate(s)", len(trusted))

    def is_trusted(self, cert: x509.Certificate) -> bool:
        """True if ``cert`` is in the trust list and valid now."""
        self._reload()
        if fingerprint(cert) not in self._trusted:
            return False
        now = datetime.datetime.now(datetime.UTC)
        return bool(cert.not_valid_before_utc <= now <= cert.not_valid_after_utc)

    def reject(self, cert: x509.Certificate) -> Path:
        """Save a refused certificate for review; return its path."""
        from cryptography.hazmat.primitives.serialization import Encoding

        path = self.pki.rejected / f"{fingerprint(cert).hex()}.der"
        if not path.exists():
            write_private(path, cert.public_bytes(Encoding.DER))
        return path

    async def validate(self, cert: x509.Certificate, app: ua.ApplicationDescription) -> None:
        """asyncua's certificate validator hook (CreateSession). Raises ServiceError."""
        if not self.is_trusted(cert):
            path = self.reject(cert)
            subject = cert.subject.rfc4514_string()
            log.warning(
                "refused client certificate %s (%s); saved as %s - move it to %s to trust it",
                subject,
                getattr(app, "ApplicationUri", "?"),
                path,
                self.pki.trusted,
            )
            raise ServiceError(ua.StatusCodes.BadCertificateUntrusted)


class FaceUserManager:
    """asyncua user manager: a known user with the right password, on a channel whose peer
    certificate is trusted (so never on an unencrypted channel). Passwords are never logged."""

    def __init__(self, users: UserTable, trust: TrustList) -> None:
        self.users = users
        self.trust = trust

    def get_user(
        self,
        iserver: Any,
        username: str | None = None,
        password: str | None = None,
        certificate: Any = None,
    ) -> User | None:
        """The user, or None (BadUserAccessDenied)."""
        del iserver
        if certificate is None:
            log.warning("refused login %r: no client certificate (unencrypted channel)", username)
            return None
        try:
            cert = (
                certificate
                if isinstance(certificate, x509.Certificate)
                else x509.load_der_x509_certificate(bytes(certificate))
            )
        except ValueError:
            return None
        if not self.trust.is_trusted(cert):
            log.warning("refused login %r: untrusted client certificate", username)
            return None
        if not self.users.check(username, password):
            log.warning("refused login %r: wrong user name or password", username)
            return None
        log.info("login %r", username)
        return User(role=UserRole.User, name=username)


def _status(q: Quality) -> ua.StatusCode:
    if q is Quality.GOOD:
        return ua.StatusCode(ua.StatusCodes.Good)
    if q is Quality.UNCERTAIN:
        return ua.StatusCode(ua.StatusCodes.UncertainLastUsableValue)
    return ua.StatusCode(ua.StatusCodes.BadNoCommunication)


_VARIANT = {
    Kind.DOUBLE: ua.VariantType.Double,
    Kind.BOOL: ua.VariantType.Boolean,
    Kind.UINT: ua.VariantType.UInt32,
    Kind.ENUM: ua.VariantType.Int32,
}

_DATATYPE = {
    Kind.DOUBLE: ua.NodeId(ua.ObjectIds.Double),
    Kind.BOOL: ua.NodeId(ua.ObjectIds.Boolean),
    Kind.UINT: ua.NodeId(ua.ObjectIds.UInt32),
}


def _zero(kind: Kind) -> Any:
    return {Kind.DOUBLE: 0.0, Kind.BOOL: False, Kind.UINT: 0, Kind.ENUM: 0}[kind]


@dataclass
class _Served:
    spec: VarSpec
    node: Node
    last: tuple[Any, int] | None = None  # (value, status code) last written


async def _make_enum(server: Server, idx: int, name: str, enum: type[IntEnum]) -> Node:
    edef = ua.EnumDefinition()
    values = []
    for m in enum:
        f = ua.EnumField()
        f.Name = m.name
        f.Value = int(m)
        f.DisplayName = ua.LocalizedText(m.name)
        edef.Fields.append(f)
        v = ua.EnumValueType()
        v.Value = int(m)
        v.DisplayName = ua.LocalizedText(m.name)
        v.Description = ua.LocalizedText(m.name)
        values.append(v)
    dtype = await server.nodes.enum_data_type.add_data_type(ua.NodeId(name, idx), name)
    await dtype.write_data_type_definition(edef)
    await dtype.add_property(
        0,
        "EnumValues",
        ua.Variant(values, ua.VariantType.ExtensionObject),
        datatype=ua.NodeId(ua.ObjectIds.EnumValueType),
    )
    return dtype


class OpcUaFace:
    """The OPC UA server of the face.

    Args:
        state: the face's knowledge (fed by the bus listener).
        specs: the served values.
        endpoint: ``opc.tcp://address:port/path``.
        application_uri: the server's ApplicationUri (and namespace).
        policies: security policy names (SignAndEncrypt only).
        pki: the PKI directory (own certificate made already).
        users: the user table.
    """

    def __init__(
        self,
        state: FaceState,
        specs: Sequence[VarSpec],
        *,
        endpoint: str,
        application_uri: str,
        policies: Sequence[str],
        pki: Pki,
        users: UserTable,
        address_space_cache: Path | None = None,
    ) -> None:
        self.state = state
        self.specs = list(specs)
        self.endpoint = endpoint
        self.application_uri = application_uri
        self.policies = [POLICIES[p] for p in policies]
        self.pki = pki
        self.trust = TrustList(pki)
        self.users = users
        self.address_space_cache = address_space_cache
        self.server: Server | None = None
        self._served: list[_Served] = []
        self._events: list[tuple[EventGenerator, EventGenerator]] = []
        self._event_types: dict[str, Node] = {}
        self._events_seen = 0
        self.objects: dict[str, Node] = {}

    async def start(self) -> None:
        """Build the address space and listen."""
        server = Server(user_manager=FaceUserManager(self.users, self.trust))
        await server.init(self._shelf())
        server.set_endpoint(self.endpoint)
        server.set_server_name("reclaimer-gateway face")
        await server.set_application_uri(self.application_uri)
        server.product_uri = "urn:reclaimer-gateway"
        server.manufacturer_name = "reclaimer-gateway"
        server.application_type = ua.ApplicationType.Server
        server.set_security_policy(self.policies, permission_ruleset=ReadOnlyRuleset())
        server.set_identity_tokens([ua.UserNameIdentityToken])
        await server.load_certificate(str(self.pki.cert))
        await server.load_private_key(str(self.pki.key))
        server.set_certificate_validator(self.trust.validate)
        idx = await server.register_namespace(self.application_uri)
        enum_types = {
            e: await _make_enum(server, idx, name, e) for e, name in ENUM_TYPE_NAMES.items()
        }
        await server.load_data_type_definitions()
        root = await server.nodes.objects.add_folder(
            ua.NodeId("Reclaimer", idx), ua.QualifiedName("Reclaimer", idx)
        )
        await root.write_attribute(
            ua.AttributeIds.Description,
            ua.DataValue(
                ua.Variant(ua.LocalizedText("bucket/disk reclaimer"), ua.VariantType.LocalizedText)
            ),
        )
        for device, text in DEVICES.items():
            name = OBJECT_NAMES[device]
            obj = await root.add_object(ua.NodeId(name, idx), ua.QualifiedName(name, idx))
            await _describe(obj, text)
            self.objects[device] = obj
        for spec in self.specs:
            self._served.append(await self._add_variable(idx, spec, enum_types))
        await self._add_events(server, idx, enum_types)
        self.server = server
        await server.start()
        # Values start as BadNoCommunication until their first frame.
        await self.refresh()
        log.info("OPC UA on %s (%s)", self.endpoint, ", ".join(p.name for p in self.policies))

    def _shelf(self) -> Path | None:
        """The address-space cache file (per asyncua version), its directory made 0700."""
        d = self.address_space_cache
        if d is None:
            return None
        private_dir(d)
        return d / f"asyncua-{version('asyncua')}-standard-address-space"

    async def _add_variable(
        self, idx: int, spec: VarSpec, enum_types: dict[type[IntEnum], Node]
    ) -> _Served:
        obj = self.objects[spec.device]
        node_id = ua.NodeId(f"{OBJECT_NAMES[spec.device]}.{spec.browse}", idx)
        qname = ua.QualifiedName(spec.browse, idx)
        vt = _VARIANT[spec.kind]
        if spec.kind is Kind.ENUM:
            assert spec.enum is not None
            datatype = enum_types[spec.enum].nodeid
        else:
            datatype = _DATATYPE[spec.kind]
        node = await obj.add_variable(
            node_id, qname, ua.Variant(_zero(spec.kind), vt), vt, datatype
        )
        await _describe(node, spec.description)
        if spec.unit is not None:
            eu = ua.EUInformation()
            eu.NamespaceUri = "http://www.opcfoundation.org/UA/units/un/cefact"
            eu.UnitId = spec.unit.unit_id
            eu.DisplayName = ua.LocalizedText(spec.unit.display)
            eu.Description = ua.LocalizedText(spec.unit.description)
            await node.add_property(
                ua.NodeId(f"{node_id.Identifier}.EngineeringUnits", idx),
                "EngineeringUnits",
                ua.Variant(eu, ua.VariantType.ExtensionObject),
                datatype=ua.NodeId(ua.ObjectIds.EUInformation),
            )
            if spec.lo is not None and spec.hi is not None:
                rng = ua.Range()
                rng.Low = float(spec.lo)
                rng.High = float(spec.hi)
                await node.add_property(
                    ua.NodeId(f"{node_id.Identifier}.EURange", idx),
                    "EURange",
                    ua.Variant(rng, ua.VariantType.ExtensionObject),
                    datatype=ua.NodeId(ua.ObjectIds.Range),
                )
        return _Served(spec, node)

    async def _add_events(
        self, server: Server, idx: int, enum_types: dict[type[IntEnum], Node]
    ) -> None:
        props = [
            ("TripCode", ua.VariantType.Int32, enum_types[TripCode].nodeid),
            ("GatewayState", ua.VariantType.Int32, enum_types[State].nodeid),
            ("PreviousState", ua.VariantType.Int32, enum_types[State].nodeid),
            ("Cause", ua.VariantType.String),
        ]
        gw = self.objects["gateway"]
        for kind, name in (("trip", "TripEventType"), ("reset", "ResetEventType")):
            etype = await server.create_custom_event_type(
                idx, name, ua.ObjectIds.BaseEventType, props
            )
            self._event_types[kind] = etype
            on_gw = await server.get_event_generator(etype, gw)
            on_server = await server.get_event_generator(etype, ua.ObjectIds.Server)
            for g in (on_gw, on_server):
                g.event.SourceNode = gw.nodeid
                g.event.SourceName = "Gateway"
                g.event.Severity = 800 if kind == "trip" else 300
            self._events.append((on_gw, on_server))

    @property
    def event_types(self) -> dict[str, Node]:
        """Event type nodes by kind ("trip", "reset")."""
        return dict(self._event_types)

    async def refresh(self, view: View | None = None) -> None:
        """Write every value whose value or quality changed; emit new trip/reset events."""
        server = self.server
        if server is None:
            return
        v = view if view is not None else self.state.view()
        for served in self._served:
            spec = served.spec
            slot = v.slots.get(spec.source)
            q = self.state.quality(spec.source, slot, v.now_s)
            if slot is None or slot.reading is None:
                value: Any = _zero(spec.kind)
            else:
                value = _value(spec, v, slot.reading)
            code = _status(q)
            key = (value, code.value)
            if key == served.last:
                continue
            served.last = key
            ts = (
                datetime.datetime.fromtimestamp(slot.rx_wall_s, datetime.UTC)
                if slot is not None and slot.reading is not None
                else None
            )
            dv = ua.DataValue(
                ua.Variant(value, _VARIANT[spec.kind]),
                StatusCode=code,
                SourceTimestamp=ts,
                ServerTimestamp=datetime.datetime.now(datetime.UTC),
            )
            await server.write_attribute_value(served.node.nodeid, dv)
        self._events_seen, fresh = self.state.events_since(self._events_seen)
        for event in fresh:
            await self._emit(event)

    async def _emit(self, event: FaceEvent) -> None:
        gens = self._events[0] if event.kind == "trip" else self._events[1]
        when = datetime.datetime.fromtimestamp(event.wall_time_s, datetime.UTC)
        for g in gens:
            g.event.TripCode = ua.Variant(int(event.code), ua.VariantType.Int32)
            g.event.GatewayState = ua.Variant(int(event.state), ua.VariantType.Int32)
            g.event.PreviousState = ua.Variant(int(event.previous_state), ua.VariantType.Int32)
            g.event.Cause = ua.Variant(event.message, ua.VariantType.String)
            await g.trigger(time_attr=when, message=event.message)
        log.info("event: %s", event.message)

    async def stop(self) -> None:
        """Close every session and stop listening."""
        if self.server is not None:
            await self.server.stop()
            self.server = None

    @property
    def port(self) -> int | None:
        """The TCP port actually bound (useful with port 0)."""
        bs = None if self.server is None else self.server.bserver
        if bs is None or bs.hostname is None:
            return None
        return int(bs.port)


def _value(spec: VarSpec, view: View, reading: Any) -> Any:
    if spec.counter and spec.key in view.totals:
        total = view.totals[spec.key]
        return total & 0xFFFFFFFF
    raw = spec.get(reading)
    if spec.kind is Kind.DOUBLE:
        return float(raw)
    if spec.kind is Kind.BOOL:
        return bool(raw)
    return int(raw)


async def _describe(node: Node, text: str) -> None:
    await node.write_attribute(
        ua.AttributeIds.Description,
        ua.DataValue(ua.Variant(ua.LocalizedText(text), ua.VariantType.LocalizedText)),
    )
