"""MAVLink 2 signing: the key file, and a signature check that verifies the signature BEFORE it
trusts the packet's timestamp.

pymavlink's stock `MAVLink.check_signature` records a packet's (link, system, component) timestamp
before the HMAC comparison, so a single unsigned-but-well-formed packet with a forged huge timestamp
makes every genuine packet after it look like a replay: one packet, no key needed, and the daemon
is cut off from its autopilot. Both the flight link and the sim autopilot use this check instead.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import stat
import types
from pathlib import Path

from mavrl_deploy.mavlink.errors import SigningKeyError

# A new (link, system, component) stream may start at most this far (10 us units = 60 s) before the
# newest timestamp we know: older is a recorded session played back (MAVLink signing spec: 1 minute).
NEW_STREAM_WINDOW = 6_000_000


def check_signature_strict(signing, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
    """True iff the 6-byte signature of `msgbuf` matches `signing.secret_key` and its timestamp is new.

    `signing` is pymavlink's MAVLinkSigning state; only a packet that passes the HMAC may move the
    stream's timestamp or the link's clock."""
    digest = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
    if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
        return False
    link_id = msgbuf[-13]
    timestamp = int.from_bytes(bytes(msgbuf[-12:-6]), "little")
    stream = (link_id, src_system, src_component)
    last = signing.stream_timestamps.get(stream)
    if last is not None and timestamp <= last:
        return False        # a replay (or a reordered duplicate)
    if last is None and timestamp + NEW_STREAM_WINDOW < signing.timestamp:
        return False        # a new stream far in the past
    signing.stream_timestamps[stream] = timestamp
    signing.timestamp = max(signing.timestamp, timestamp)
    return True


def install_strict_check(mav) -> None:
    """Replace `check_signature` on one pymavlink MAVLink parser instance with the strict check."""
    def _check(self, msgbuf, srcSystem, srcComponent):  # noqa: N803 - pymavlink's argument names
        return check_signature_strict(self.signing, msgbuf, srcSystem, srcComponent)

    mav.check_signature = types.MethodType(_check, mav)


def load_signing_key(path: str | Path) -> bytes:
    """Read a MAVLink 2 signing secret: 32 raw bytes, or 64 hex digits. The file must be a regular
    file readable by its owner only (like an ssh key): group/other permissions are refused. The key
    itself never appears in an error message or a log."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError as exc:
        raise SigningKeyError(f"{path}: cannot read the MAVLink signing key: {exc.strerror}") from exc
    if not stat.S_ISREG(st.st_mode):
        raise SigningKeyError(f"{path}: the MAVLink signing key must be a regular file")
    if st.st_mode & 0o077:
        raise SigningKeyError(f"{path}: the MAVLink signing key has mode {stat.S_IMODE(st.st_mode):04o}; "
                              f"expected 0600 or stricter (run: chmod 600 {path})")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"{path}: cannot read the MAVLink signing key: {exc.strerror}") from exc
    if hasattr(os, "getuid") and st.st_uid not in (0, os.getuid()):
        raise SigningKeyError(f"{path}: the MAVLink signing key is owned by uid {st.st_uid}, not by this user "
                              f"(uid {os.getuid()}) or root; another user could replace it")
    key = None
    if len(raw) == 32:
        key = raw
    else:
        text = raw.strip()
        if len(text) == 64:
            try:
                key = bytes.fromhex(text.decode("ascii"))
            except (UnicodeDecodeError, ValueError):
                pass
    if key is None:
        raise SigningKeyError(f"{path}: the MAVLink signing key is {len(raw)} bytes; expected 32 raw bytes or 64 hex digits")
    check_key_strength(key, path)
    return key


# A random 32-byte key holds about 25 distinct byte values; one with this few is a placeholder (all zero, a
# repeated pattern) that anyone can guess.
MIN_DISTINCT_KEY_BYTES = 8


def check_key_strength(key: bytes, where: str | Path = "signing key") -> None:
    """Refuse a guessable key: all one byte, or a short repeated pattern (SigningKeyError, key not shown)."""
    distinct = len(set(key))
    if distinct < MIN_DISTINCT_KEY_BYTES:
        what = "all zero" if not any(key) else f"only {distinct} distinct byte value(s)"
        raise SigningKeyError(f"{where}: the MAVLink signing key is {what}: a placeholder anyone can guess; make a "
                              "random one: head -c 32 /dev/urandom > KEY && chmod 600 KEY")
