"""The simulated autopilot's UDP side: one socket, one MAVLink parser per peer, optional MAVLink 2 signing.

It answers every address it hears from (besides the configured `send_to`), like PX4's UDP links.
With signing on, everything sent is signed, an unsigned, wrongly signed or replayed message is
dropped and counted, and a peer gets telemetry only after one message of it passed the check.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

from mavrl_deploy.mavlink.signing import check_signature_strict
from sim_bridge.px4.ids import COMPONENT_ID, SYSTEM_ID

# MAVLink 2 signing: 32-byte secret; timestamps count 10 us since 2015-01-01 (mavlink.io message signing).
SIGNING_KEY_BYTES = 32
SIGNING_EPOCH_UNIX_S = 1420070400
# Talkers remembered at once: the stalest is forgotten rather than the table growing without bound.
MAX_PEERS = 32


class SigningMAVLink(mavlink.MAVLink):
    """pymavlink's parser with the signature checked before the replay timestamp is recorded."""

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:  # noqa: N803
        return check_signature_strict(self.signing, msgbuf, srcSystem, srcComponent)


def make_signing(key: bytes):
    """One signing state for our sender and every peer's parser (MAVLink: the timestamp we send is the
    newest we have seen or made)."""
    if not isinstance(key, (bytes, bytearray)) or len(key) != SIGNING_KEY_BYTES:
        size = len(key) if isinstance(key, (bytes, bytearray)) else type(key).__name__
        raise ValueError(f"sim autopilot: the MAVLink signing key must be {SIGNING_KEY_BYTES} bytes (got {size})")
    signing = mavlink.MAVLinkSigning()
    signing.secret_key = bytes(key)
    signing.sign_outgoing = True
    signing.allow_unsigned_callback = None
    signing.timestamp = int((max(time.time(), SIGNING_EPOCH_UNIX_S) - SIGNING_EPOCH_UNIX_S) * 100_000)
    return signing


@dataclass
class Peer:
    addr: tuple[str, int]
    parser: mavlink.MAVLink
    is_gcs: bool = False
    last_heard_s: float = -1.0
    authenticated: bool = False     # signing on: at least one message from it passed the signature check
    link: str = "onboard"           # which of the autopilot's links it talks on ("onboard", "gcs")
    seen: set = field(default_factory=set)  # (system, component) ids heard from it, for PX4's forwarding rule


class UdpTransport:
    """Non-blocking UDP: `receive(now_s)` yields (message, peer) for what arrived; `send` packs and sends."""

    def __init__(self, listen: tuple[str, int], send_to: tuple[str, int] | None,
                 signing_key: bytes | None = None, name: str = "onboard") -> None:
        self.name = name
        self.mav = mavlink.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
        self.signing = make_signing(signing_key) if signing_key is not None else None
        if self.signing is not None:
            self.mav.signing = self.signing
        self.bad_data = 0               # datagrams or frames that did not parse (garbage, CRC, length)
        self.signature_rejected = 0     # unsigned, wrongly signed or replayed messages while signing is on
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind(listen)
        except OSError as exc:
            self._sock.close()
            raise OSError(f"sim autopilot: cannot listen on UDP {listen[0]}:{listen[1]}: {exc.strerror} "
                          "(is PX4 SITL or another `mavrl sim` running? pick another port)") from exc
        self._sock.setblocking(False)
        self.listen_addr: tuple[str, int] = self._sock.getsockname()
        self.send_to = tuple(send_to) if send_to is not None else None
        self.peers: dict[tuple[str, int], Peer] = {}
        if self.send_to is not None:
            self.peer(self.send_to)

    def close(self) -> None:
        self._sock.close()

    def peer(self, addr: tuple[str, int]) -> Peer:
        peer = self.peers.get(addr)
        if peer is None:
            if len(self.peers) >= MAX_PEERS:
                stale = min((p for p in self.peers.values() if p.addr != self.send_to), key=lambda p: p.last_heard_s)
                del self.peers[stale.addr]
            if self.signing is not None:
                parser = SigningMAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
                parser.signing = self.signing
            else:
                parser = mavlink.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
            parser.robust_parsing = True
            peer = Peer(addr, parser, authenticated=self.signing is None or addr == self.send_to, link=self.name)
            self.peers[addr] = peer
        return peer

    def receive(self, now_s: float) -> Iterator[tuple[object, Peer]]:
        """Every message waiting on the socket that parsed (and passed signing), with its peer."""
        while True:
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ICMP port unreachable from an earlier send, reported here on some systems
                continue
            peer = self.peer(addr)
            peer.last_heard_s = now_s
            try:
                msgs = peer.parser.parse_buffer(data) or []
            except Exception:  # noqa: BLE001 - pymavlink raises plain Exception on garbage; PX4 ignores it
                self.bad_data += 1
                continue
            for msg in msgs:
                if isinstance(msg, mavlink.MAVLink_bad_data):
                    if "signature" in str(getattr(msg, "reason", "")).lower():
                        self.signature_rejected += 1
                    else:
                        self.bad_data += 1
                    continue
                if isinstance(msg, mavlink.MAVLink_unknown):
                    # An id this dialect lacks: pymavlink returns it before any CRC or signature check.
                    self.bad_data += 1
                    continue
                if self.signing is not None:
                    peer.authenticated = True
                yield msg, peer

    def send(self, msg, gcs_only: bool = False, peer: Peer | None = None) -> None:
        """To `peer`, or to every authenticated peer (ground stations only with gcs_only)."""
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.send_raw(buf, gcs_only, [peer] if peer is not None else None)

    def send_raw(self, buf: bytes, gcs_only: bool = False, peers: list[Peer] | None = None) -> None:
        """Bytes as they are (a forwarded message keeps its sender's ids and signature) to `peers`, or to every
        authenticated peer (ground stations only with gcs_only)."""
        targets = peers if peers is not None else list(self.peers.values())
        for p in targets:
            if (gcs_only and not p.is_gcs) or not p.authenticated:
                continue
            try:
                self._sock.sendto(buf, p.addr)
            except OSError:  # nobody listening there (yet): UDP, like PX4, just drops it
                pass
