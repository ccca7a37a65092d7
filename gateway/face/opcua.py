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

Under attack (:class:`FaceProcessor`, one per connection): passwords are checked on a worker
thread, never on the event loop, one login at a time per client address, which waits
``face.opcua.login_delay_initial_s`` after a failure, doubling with each further one up to
``login_delay_max_s``; at most ``max_sessions`` sessions (BadTooManySessions beyond); the
RSA work of new channels and sessions is done one per loop iteration; a channel asking for a
policy or mode not offered gets an OPC UA Error (BadSecurityPolicyRejected /
BadSecurityModeRejected) at once. Every refusal is one WARNING line, at most 10 a minute for
each kind (the rest counted).
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime
import hmac
import logging
import socket
import weakref
from collections.abc import AsyncIterator, Sequence
from contextvars import ContextVar
from dataclasses import dataclass, field
from enum import IntEnum
from importlib.metadata import version
from pathlib import Path
from typing import Any

from asyncua import Server, ua
from asyncua.common.node import Node
from asyncua.common.utils import ServiceError
from asyncua.crypto import uacrypto
from asyncua.crypto.permission_rules import PermissionRuleset, User, UserRole
from asyncua.crypto.security_policies import SecurityPolicyNone
from asyncua.server.binary_server_asyncio import BinaryServer, OPCUAProtocol
from asyncua.server.event_generator import EventGenerator
from asyncua.server.internal_session import SessionState
from asyncua.server.uaprocessor import UaProcessor
from asyncua.ua.ua_binary import nodeid_from_binary, struct_from_binary, uatcp_to_binary
from cryptography import x509
from cryptography.hazmat.primitives import hashes

from drivers.heartbeat import NmtState
from drivers.plc import PlcMode
from gateway.face.auth import LoginThrottle, PasswordChecker, RefusalLog, UserTable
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


MAX_REJECTED = 100
"""Refused client certificates kept in ``pki/rejected`` for review; beyond, none is saved."""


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

    def reject(self, cert: x509.Certificate) -> Path | None:
        """Save a refused certificate for review; return its path, or None when
        ``pki/rejected`` already holds :data:`MAX_REJECTED` files (self-signed certificates
        cost an attacker nothing: they must not fill the disk)."""
        from cryptography.hazmat.primitives.serialization import Encoding

        path = self.pki.rejected / f"{fingerprint(cert).hex()}.der"
        if path.exists():
            return path
        if sum(1 for _ in self.pki.rejected.glob("*.der")) >= MAX_REJECTED:
            return None
        write_private(path, cert.public_bytes(Encoding.DER))
        return path

    def refusal(self, cert: x509.Certificate, app: Any) -> str | None:
        """None if ``cert`` is trusted; else save it in ``pki/rejected`` and say why (one line)."""
        if self.is_trusted(cert):
            return None
        path = self.reject(cert)
        where = (
            f"saved as {path} - move it to {self.pki.trusted} to trust it"
            if path is not None
            else f"not saved: {self.pki.rejected} holds {MAX_REJECTED} certificates already"
        )
        return (
            f"refused client certificate {cert.subject.rfc4514_string()} "
            f"({getattr(app, 'ApplicationUri', '?')}); {where}"
        )

    async def validate(self, cert: x509.Certificate, app: ua.ApplicationDescription) -> None:
        """asyncua's certificate validator hook (CreateSession). Raises ServiceError."""
        why = self.refusal(cert, app)
        if why is not None:
            log.warning("%s", why)
            raise ServiceError(ua.StatusCodes.BadCertificateUntrusted)


@dataclass(frozen=True)
class Login:
    """The outcome of one ActivateSession's login, decided before asyncua's (synchronous)
    activation runs: ``user`` is None when refused, with the status code to answer."""

    username: str | None
    password: str | None = field(repr=False)  # never in a log line or a traceback
    user: User | None
    refusal: int = ua.StatusCodes.Good


_LOGIN: ContextVar[Login | None] = ContextVar("face_login", default=None)
"""The login decided for the ActivateSession being processed (per connection task)."""


class FaceUserManager:
    """asyncua user manager: a known user with the right password, on a channel whose peer
    certificate is trusted (so never on an unencrypted channel). Passwords are never logged.

    The decision is made by :meth:`authenticate` (a coroutine: scrypt runs on a worker thread,
    after the client's throttle); asyncua's synchronous :meth:`get_user` only returns it.
    """

    def __init__(
        self,
        users: UserTable,
        trust: TrustList,
        *,
        throttle: LoginThrottle | None = None,
        refusals: RefusalLog | None = None,
    ) -> None:
        self.users = users
        self.trust = trust
        self.passwords = PasswordChecker(
            users, throttle if throttle is not None else LoginThrottle(0.5, 30.0)
        )
        self.refusals = refusals if refusals is not None else RefusalLog(log)

    async def authenticate(
        self,
        client: str,
        username: str | None,
        password: str | None,
        certificate: bytes | x509.Certificate | None,
    ) -> Login:
        """Decide a login from ``client`` (its peer address), never blocking the event loop."""
        refuse = self.refusals.refuse
        denied = Login(username, password, None, ua.StatusCodes.BadUserAccessDenied)
        shown = _shown(username)
        if not certificate:
            refuse(
                "login",
                "refused login %s from %s: no client certificate (unencrypted channel)",
                shown,
                client,
            )
            return denied
        try:
            cert = (
                certificate
                if isinstance(certificate, x509.Certificate)
                else x509.load_der_x509_certificate(bytes(certificate))
            )
        except ValueError:
            refuse("login", "refused login %s from %s: unreadable certificate", shown, client)
            return denied
        if not self.trust.is_trusted(cert):
            refuse("login", "refused login %s from %s: untrusted client certificate", shown, client)
            return denied
        if not await self.passwords.check(client, username, password):
            failures = self.passwords.throttle.failures(client)
            refuse(
                "login",
                "refused login %s from %s: wrong user name or password "
                "(%d in a row; next login from there waits %.1f s)",
                shown,
                client,
                failures,
                self.passwords.throttle.delay_s(failures),
            )
            return denied
        log.info("login %s from %s", shown, client)
        return Login(username, password, User(role=UserRole.User, name=username))

    def get_user(
        self,
        iserver: Any,
        username: str | None = None,
        password: str | None = None,
        certificate: Any = None,
    ) -> User | None:
        """The user :meth:`authenticate` let in for this activation, or None
        (BadUserAccessDenied). Never checks a password itself (that would block the loop)."""
        del iserver, certificate
        login = _LOGIN.get()
        if login is None or login.user is None or login.username != username:
            return None
        if password is None or login.password is None:
            return None
        if not hmac.compare_digest(password.encode(), login.password.encode()):
            return None
        return login.user

    def close(self) -> None:
        """Stop the password worker thread."""
        self.passwords.close()


def _clip(text: str, limit: int = 200) -> str:
    """``text`` for a log line: control characters escaped, at most ``limit`` characters."""
    text = text.encode("unicode_escape").decode("ascii")
    return text if len(text) <= limit else text[:limit] + "..."


def _shown(username: str | None) -> str:
    """A user name as logs show it: quoted, escaped, at most 64 characters (a client's
    choice, so never trusted to be short or printable)."""
    if username is None:
        return "(no user name)"
    text = repr(username[:64])
    return text if len(username) <= 64 else text + "..."


def _peer_host(name: Any) -> str:
    """The address of a transport's peer name (``(host, port, ...)``)."""
    if isinstance(name, tuple) and name:
        return str(name[0])
    return str(name)


_CREATE_SESSION = ua.NodeId(ua.ObjectIds.CreateSessionRequest_Encoding_DefaultBinary)
_ACTIVATE_SESSION = ua.NodeId(ua.ObjectIds.ActivateSessionRequest_Encoding_DefaultBinary)
_NO_SESSION_NEEDED = frozenset(
    ua.NodeId(i)
    for i in (
        ua.ObjectIds.CreateSessionRequest_Encoding_DefaultBinary,
        ua.ObjectIds.CloseSessionRequest_Encoding_DefaultBinary,
        ua.ObjectIds.ActivateSessionRequest_Encoding_DefaultBinary,
        ua.ObjectIds.FindServersRequest_Encoding_DefaultBinary,
        ua.ObjectIds.GetEndpointsRequest_Encoding_DefaultBinary,
        ua.ObjectIds.RegisterServerRequest_Encoding_DefaultBinary,
        ua.ObjectIds.RegisterServer2Request_Encoding_DefaultBinary,
        ua.ObjectIds.CloseSecureChannelRequest_Encoding_DefaultBinary,
    )
)


class SessionGuard:
    """What the face's connections share: the user manager, the session limit and the live
    sessions, the handshake turn, and the refusal log.

    Args:
        users: the user manager (decides logins).
        max_sessions: sessions (created, not yet closed) allowed at once.
    """

    def __init__(self, users: FaceUserManager, max_sessions: int) -> None:
        self.users = users
        self.max_sessions = max_sessions
        self.refusals = users.refusals
        self._sessions: weakref.WeakSet[Any] = weakref.WeakSet()
        self._handshake = asyncio.Lock()

    @contextlib.asynccontextmanager
    async def handshake_turn(self) -> AsyncIterator[None]:
        """Take the face's handshake turn: the RSA work of opening a channel or a session
        (several ms each, on the event loop inside asyncua) is done one at a time, each in an
        event-loop iteration of its own, so a burst of new connections cannot hold the loop
        (the value refresh, every other client) for all of their handshakes in a row."""
        async with self._handshake:
            await asyncio.sleep(0)  # holding the turn: the others queue up, the loop goes round
            yield

    def live_sessions(self) -> int:
        """Sessions created and not closed (activated or not)."""
        return sum(1 for s in self._sessions if s.state != SessionState.Closed)

    def track(self, session: Any) -> None:
        """Count a new session against the limit."""
        self._sessions.add(session)


class FaceProcessor(UaProcessor):  # type: ignore[misc]
    """asyncua's per-connection processor, guarded: a session limit at CreateSession; logins
    decided off the event loop (throttled per client) before asyncua's synchronous
    ActivateSession; secure channels with a policy or mode not offered refused with an OPC UA
    Error message (not left hanging); every refusal one WARNING line."""

    def __init__(self, iserver: Any, transport: Any, limits: Any, guard: SessionGuard) -> None:
        super().__init__(iserver, transport, limits)
        self.guard = guard
        self.client = _peer_host(self.name)
        self._factories: list[Any] = []

    def set_policies(self, policies: list[Any]) -> None:
        """The offered policies (kept to check what a client asks for)."""
        self._factories = list(policies)
        super().set_policies(policies)

    def _offered(self, uri: str, mode: Any = None) -> bool:
        if uri == SecurityPolicyNone.URI and mode in (None, ua.MessageSecurityMode.None_):
            return True  # discovery (GetEndpoints); a session there never gets a user
        return any(f.matches(uri, mode) for f in self._factories)

    def _refuse_channel(self, code: int, reason: str) -> bool:
        self.guard.refusals.refuse(
            "secure channel", "refused secure channel from %s: %s", self.client, reason
        )
        err = ua.ErrorMessage(ua.StatusCode(code), reason)
        self._transport.write(uatcp_to_binary(ua.MessageType.Error, err))
        return False  # the connection is closed

    async def process(self, header: Any, body: Any) -> bool:
        """One message; an OpenSecureChannel takes its handshake turn (see
        :meth:`SessionGuard.handshake_turn`), and one the face cannot accept is answered with an
        Error message and the connection closed (no traceback, no client left hanging)."""
        if header.MessageType != ua.MessageType.SecureOpen:
            try:
                return bool(await super().process(header, body))
            except Exception as e:  # unreadable (asyncua answers what it can read itself)
                log.debug("message from %s not processed", self.client, exc_info=True)
                return self._refuse_channel(
                    ua.StatusCodes.BadSecurityChecksFailed,
                    f"unreadable message ({_clip(f'{type(e).__name__}: {e}')})",
                )
        async with self.guard.handshake_turn():
            return await self._open_channel(header, body)

    async def _open_channel(self, header: Any, body: Any) -> bool:
        if self._connection.is_open():  # a renewal: the policy was chosen at the first open
            return bool(await super().process(header, body))
        try:
            algo = struct_from_binary(ua.AsymmetricAlgorithmHeader, body.copy(header.body_size))
            uri = algo.SecurityPolicyURI
        except Exception:
            return self._refuse_channel(
                ua.StatusCodes.BadDecodingError, "malformed OpenSecureChannel"
            )
        if not self._offered(uri):
            return self._refuse_channel(
                ua.StatusCodes.BadSecurityPolicyRejected,
                f"security policy {_clip(str(uri))} not offered",
            )
        try:
            return bool(await super().process(header, body))
        except _ModeRefusedError as e:
            return self._refuse_channel(
                ua.StatusCodes.BadSecurityModeRejected,
                f"security mode {e.mode} of {uri} not offered (only SignAndEncrypt)",
            )
        except Exception as e:
            log.debug("OpenSecureChannel from %s not processed", self.client, exc_info=True)
            return self._refuse_channel(
                ua.StatusCodes.BadSecurityChecksFailed, _clip(f"{type(e).__name__}: {e}")
            )

    def open_secure_channel(self, algohdr: Any, seqhdr: Any, body: Any) -> None:
        """asyncua's, after checking the requested security mode is offered."""
        if not self._connection.is_open():
            request = struct_from_binary(ua.OpenSecureChannelRequest, body.copy())
            mode = request.Parameters.SecurityMode
            if not self._offered(algohdr.SecurityPolicyURI, mode):
                raise _ModeRefusedError(getattr(mode, "name", str(mode)))
        super().open_secure_channel(algohdr, seqhdr, body)

    def _fault(self, requesthdr: Any, seqhdr: Any, code: int) -> None:
        response = ua.ServiceFault()
        response.ResponseHeader.ServiceResult = ua.StatusCode(code)
        self.send_response(requesthdr.RequestHandle, seqhdr, response)

    async def process_message(self, seqhdr: Any, body: Any) -> bool:
        """One service request; CreateSession and ActivateSession are guarded first."""
        peek = body.copy()
        try:
            typeid = nodeid_from_binary(peek)
            requesthdr = struct_from_binary(ua.RequestHeader, peek)
        except Exception:
            return bool(await super().process_message(seqhdr, body))
        if typeid == _CREATE_SESSION:
            return await self._create_session(requesthdr, seqhdr, body, peek)
        if typeid == _ACTIVATE_SESSION:
            return await self._activate_session(requesthdr, seqhdr, body, peek)
        session = self.session
        if typeid not in _NO_SESSION_NEEDED and session is not None and not session.is_activated():
            self.guard.refusals.refuse(
                "session", "refused request from %s: session not activated (no login)", self.client
            )
            self._fault(requesthdr, seqhdr, ua.StatusCodes.BadSessionNotActivated)
            return True
        return bool(await super().process_message(seqhdr, body))

    async def _create_session(self, requesthdr: Any, seqhdr: Any, body: Any, peek: Any) -> bool:
        guard = self.guard
        try:
            params = struct_from_binary(ua.CreateSessionParameters, peek)
        except Exception:
            return bool(await super().process_message(seqhdr, body))
        # A session needs the channel's own certificate, trusted: the one the client proved it
        # holds the key of when the channel opened. ClientCertificate is only a claim (anyone
        # can paste a trusted client's public certificate there), and an unencrypted channel
        # (offered for discovery) has no certificate: either would hold a slot of
        # max_sessions without a login.
        peer = getattr(self._connection.security_policy, "peer_certificate", None)
        if not peer:
            guard.refusals.refuse(
                "session",
                "refused session from %s: its channel carries no client certificate "
                "(unencrypted channels are for discovery only)",
                self.client,
            )
            self._fault(requesthdr, seqhdr, ua.StatusCodes.BadSecurityModeInsufficient)
            return True
        try:
            cert = x509.load_der_x509_certificate(bytes(peer))
            claimed = (
                x509.load_der_x509_certificate(bytes(params.ClientCertificate))
                if params.ClientCertificate
                else cert
            )
        except ValueError:
            guard.refusals.refuse(
                "certificate", "refused session from %s: unreadable certificate", self.client
            )
            self._fault(requesthdr, seqhdr, ua.StatusCodes.BadCertificateInvalid)
            return True
        if claimed != cert:
            guard.refusals.refuse(
                "certificate",
                "refused session from %s: its ClientCertificate is not its channel's",
                self.client,
            )
            self._fault(requesthdr, seqhdr, ua.StatusCodes.BadCertificateInvalid)
            return True
        why = guard.users.trust.refusal(cert, params.ClientDescription)
        if why is not None:
            guard.refusals.refuse("certificate", "%s (from %s)", why, self.client)
            self._fault(requesthdr, seqhdr, ua.StatusCodes.BadCertificateUntrusted)
            return True
        # In the handshake turn (the server signs the client's nonce): the count and the new
        # session are one step, so sessions opened at once cannot all pass the limit.
        async with guard.handshake_turn():
            before = self.session
            if before is not None and before.state == SessionState.Created:
                # asyncua keeps one session per channel: a second CreateSession would orphan
                # a first never activated (no timeout then: never closed, holding a slot).
                await before.close_session(True)
            live = guard.live_sessions()
            if live >= guard.max_sessions:
                guard.refusals.refuse(
                    "session",
                    "refused session from %s: %d sessions open (face.opcua.max_sessions)",
                    self.client,
                    live,
                )
                self._fault(requesthdr, seqhdr, ua.StatusCodes.BadTooManySessions)
                return True
            result = bool(await super().process_message(seqhdr, body))
            if self.session is not None and self.session is not before:
                guard.track(self.session)
        return result

    async def _activate_session(self, requesthdr: Any, seqhdr: Any, body: Any, peek: Any) -> bool:
        try:
            params = struct_from_binary(ua.ActivateSessionParameters, peek)
        except Exception:
            return bool(await super().process_message(seqhdr, body))
        session = self.session or self.iserver.lookup_external_session(
            requesthdr.AuthenticationToken
        )
        token = params.UserIdentityToken
        refusals = self.guard.refusals
        if session is None:
            refusals.refuse("login", "refused login from %s: no such session", self.client)
            self._fault(requesthdr, seqhdr, ua.StatusCodes.BadSessionIdInvalid)
            return True
        if not isinstance(token, ua.UserNameIdentityToken):
            refusals.refuse(
                "login",
                "refused login from %s: %s (only user name and password)",
                self.client,
                "anonymous" if _is_anonymous(token) else type(token).__name__,
            )
            self._fault(requesthdr, seqhdr, ua.StatusCodes.BadIdentityTokenRejected)
            return True
        try:
            username, password = self.iserver.decrypt_user_token(session, token)
        except Exception:
            refusals.refuse("login", "refused login from %s: unreadable user token", self.client)
            self._fault(requesthdr, seqhdr, ua.StatusCodes.BadIdentityTokenInvalid)
            return True
        peer_cert = self._connection.security_policy.peer_certificate
        login = await self.guard.users.authenticate(self.client, username, password, peer_cert)
        if login.user is None:
            self._fault(requesthdr, seqhdr, login.refusal)
            if not session.is_activated():
                await session.close_session(True)  # a refused session holds no slot
            return True
        ctx = _LOGIN.set(login)
        try:
            return bool(await super().process_message(seqhdr, body))
        finally:
            _LOGIN.reset(ctx)


class _ModeRefusedError(Exception):
    def __init__(self, mode: str) -> None:
        super().__init__(mode)
        self.mode = mode


def _is_anonymous(token: Any) -> bool:
    if isinstance(token, ua.AnonymousIdentityToken):
        return True
    return isinstance(token, ua.ExtensionObject) and token.TypeId == ua.NodeId(ua.ObjectIds.Null)


class _FaceProtocol(OPCUAProtocol):  # type: ignore[misc]
    """asyncua's connection protocol with a :class:`FaceProcessor`."""

    processor: Any

    def __init__(self, guard: SessionGuard, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.guard = guard

    def connection_made(self, transport: Any) -> None:
        super().connection_made(transport)
        if self.processor is not None:  # None: refused at asyncua's max_connections
            guarded = FaceProcessor(self.iserver, self.transport, self.limits, self.guard)
            guarded.set_policies(self.policies)
            self.processor = guarded


class _FaceBinaryServer(BinaryServer):  # type: ignore[misc]
    def __init__(self, guard: SessionGuard, *args: Any) -> None:
        super().__init__(*args)
        self.guard = guard

    def _make_protocol(self) -> _FaceProtocol:
        return _FaceProtocol(
            self.guard,
            iserver=self.iserver,
            policies=self._policies,
            clients=self.clients,
            closing_tasks=self.closing_tasks,
            limits=self.limits,
        )


class FaceServer(Server):  # type: ignore[misc]
    """asyncua's Server whose connections go through a :class:`SessionGuard`."""

    def __init__(self, guard: SessionGuard) -> None:
        super().__init__(user_manager=guard.users)
        self.guard = guard

    async def start(self) -> None:
        """Listen (asyncua 2.1's ``Server.start`` with the guarded binary server)."""
        if self.iserver.certificate is not None:
            uacrypto.check_certificate(
                self.iserver.certificate, self._application_uri, socket.gethostname()
            )
        await self._setup_server_nodes()
        await self.iserver.start()
        try:
            host, port = self._get_bind_socket_info()
            self.bserver = _FaceBinaryServer(self.guard, self.iserver, host, port, self.limits)
            self.bserver.set_policies(self._policies)
            await self.bserver.start()
        except Exception:
            await self.iserver.stop()
            raise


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
        max_sessions: sessions allowed at once (more are refused, BadTooManySessions).
        login_delay_initial_s: a client's delay after its first failed login, s (doubling
            with each further failure in a row).
        login_delay_max_s: the cap on that delay, s.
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
        max_sessions: int = 20,
        login_delay_initial_s: float = 0.5,
        login_delay_max_s: float = 30.0,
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
        self.max_sessions = max_sessions
        self.throttle = LoginThrottle(login_delay_initial_s, login_delay_max_s)
        self.refusals = RefusalLog(log)
        self.guard: SessionGuard | None = None
        self.server: Server | None = None
        self._served: list[_Served] = []
        self._events: list[tuple[EventGenerator, EventGenerator]] = []
        self._event_types: dict[str, Node] = {}
        self._events_seen = 0
        self.objects: dict[str, Node] = {}

    async def start(self) -> None:
        """Build the address space and listen."""
        manager = FaceUserManager(
            self.users, self.trust, throttle=self.throttle, refusals=self.refusals
        )
        self.guard = SessionGuard(manager, self.max_sessions)
        server = FaceServer(self.guard)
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
        if self.guard is not None:
            self.guard.users.close()
            self.guard = None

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
