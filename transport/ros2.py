"""ROS 2 through rmw_zenoh, with no ROS install: the keys, liveliness tokens, attachment and CDR
payload that a ROS 2 node using ``rmw_zenoh_cpp`` sends and expects.

Checked byte by byte against the rmw_zenoh sources of the Zenoh 1.x generation (the only one a
zenoh-python 1.x session can talk to: Humble 0.1+, Jazzy 0.2+, Kilted, Rolling), read with the
search tool (ros2/rmw_zenoh ``liveliness_utils.cpp``, ``attachment_helpers.cpp``,
``rmw_subscription_data.cpp``):

- topic key: ``<domain>/<topic without leading or trailing '/'>/<dds type>/<type hash>``, the
  dds type ``geometry_msgs::msg::dds_::Twist_``, the hash ``RIHS01_<sha256 hex>`` (Jazzy and
  later) or ``TypeHashNotSupported`` (Humble);
- liveliness token: ``@ros2_lv/<domain>/<zid>/<nid>/<id>/<MP|MS|NN>/<enclave>/<namespace>/
  <node>/<topic>/<type>/<hash>/<qos>``, every '/' inside a part replaced by '%';
- attachment (mandatory: a subscriber drops a sample without one), zenoh's ext serializer:
  int64 sequence number, int64 source timestamp [ns], the publisher's GID as a sequence of
  uint8 (a LEB128 length, then the bytes; 16 bytes from Jazzy on, 24 in Humble's rmw);
- payload: CDR with its 4-byte encapsulation header (little endian: 00 01 00 00), made and read
  here with ``rosbags`` (the ROS message tools' serialization, pure Python).

Which generation and distribution a robot runs is read from its subscriber's token (type and
hash), never assumed: see ``Endpoint.parse`` and ``gid_size``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache

from lcv.errors import ConfigError, WireError
from lcv.lazy import sha256

ADMIN_SPACE = "@ros2_lv"
NO_TYPE_HASH = "TypeHashNotSupported"  # Humble: rmw_zenoh puts this where the hash would be
DEFAULT_QOS = "::,:,:,:,,"  # rmw_zenoh's token for the default QoS (every field at its default)
TOKEN_PARTS = 13
ENTITY_KINDS = {"NN": "node", "MP": "publisher", "MS": "subscription", "SS": "service", "SC": "client"}
CDR_LE = b"\x00\x01\x00\x00"
_TYPE = re.compile(r"^([A-Za-z0-9_]+)/(msg|srv|action)/([A-Za-z0-9_]+)$")
_DDS_TYPE = re.compile(r"^([A-Za-z0-9_]+)::(msg|srv|action)::dds_::([A-Za-z0-9_]+)_$")


def dds_type(ros_type: str) -> str:
    """``geometry_msgs/msg/Twist`` -> ``geometry_msgs::msg::dds_::Twist_`` (rmw_zenoh's type name)."""
    m = _TYPE.match(ros_type)
    if m is None:
        raise ConfigError(f"ROS type {ros_type!r}: expected package/msg/Name")
    return f"{m[1]}::{m[2]}::dds_::{m[3]}_"


def ros_type(dds: str) -> str:
    """The inverse of ``dds_type``."""
    m = _DDS_TYPE.match(dds)
    if m is None:
        raise WireError(f"type {dds!r} is not an rmw_zenoh type name (package::msg::dds_::Name_)")
    return f"{m[1]}/{m[2]}/{m[3]}"


def mangle(part: str) -> str:
    return part.replace("/", "%")


def demangle(part: str) -> str:
    return part.replace("%", "/")


def topic_key(domain: int, topic: str, dds: str, type_hash: str) -> str:
    """The zenoh key a ROS 2 topic's samples travel on."""
    return f"{domain}/{topic.strip('/')}/{dds}/{type_hash}"


def gid_size(type_hash: str) -> int:
    """Bytes of a GID in the attachment: RMW_GID_STORAGE_SIZE is 24 in Humble's rmw, 16 later."""
    return 24 if type_hash == NO_TYPE_HASH else 16


@dataclass(frozen=True)
class Endpoint:
    """One entity of the ROS graph as its liveliness token says (kind: MP, MS or NN)."""

    domain: int
    zid: str
    nid: str
    id: str
    kind: str
    enclave: str
    namespace: str
    node: str
    topic: str = ""
    dds_type: str = ""
    type_hash: str = ""
    qos: str = DEFAULT_QOS

    def token(self) -> str:
        parts = [
            ADMIN_SPACE,
            str(self.domain),
            self.zid,
            self.nid,
            self.id,
            self.kind,
            mangle(self.enclave),
            mangle(self.namespace),
            mangle(self.node),
        ]
        if self.kind != "NN":
            parts += [mangle(self.topic), mangle(self.dds_type), mangle(self.type_hash), self.qos]
        return "/".join(parts)

    @property
    def key(self) -> str:
        return topic_key(self.domain, self.topic, self.dds_type, self.type_hash)

    @classmethod
    def parse(cls, token: str) -> Endpoint:
        """An endpoint from its liveliness token; WireError for a token of another format (an
        rmw_zenoh older than its Zenoh 1.x generation, or not rmw_zenoh at all)."""
        parts = token.split("/")
        if parts[0] != ADMIN_SPACE or len(parts) < 9 or parts[5] not in ENTITY_KINDS or not parts[1].isdigit():
            raise WireError(
                f"liveliness token {token!r} is not an rmw_zenoh entity of the Zenoh 1.x "
                f"generation (@ros2_lv/<domain>/<zid>/<nid>/<id>/<kind>/...)"
            )
        kind = parts[5]
        if kind != "NN" and len(parts) != TOKEN_PARTS:
            raise WireError(f"liveliness token {token!r}: {len(parts)} parts, rmw_zenoh's have {TOKEN_PARTS}")
        topic = parts[9:12] if kind != "NN" else ["", "", ""]
        return cls(
            domain=int(parts[1]),
            zid=parts[2],
            nid=parts[3],
            id=parts[4],
            kind=kind,
            enclave=demangle(parts[6]),
            namespace=demangle(parts[7]),
            node=demangle(parts[8]),
            topic=demangle(topic[0]),
            dds_type=demangle(topic[1]),
            type_hash=demangle(topic[2]),
            qos=parts[12] if kind != "NN" else DEFAULT_QOS,
        )


def node_with(
    kind: str, domain: int, zid: str, node: str, topic: str, dds: str, type_hash: str
) -> tuple[Endpoint, Endpoint]:
    """A node in the root namespace and one publisher (kind MP) or subscription (MS) of it, as
    rmw_zenoh declares them: declare both tokens so the ROS graph shows the entity."""
    n = Endpoint(domain=domain, zid=zid, nid="0", id="0", kind="NN", enclave="/", namespace="/", node=node)
    entity = Endpoint(
        domain=domain,
        zid=zid,
        nid="0",
        id="1",
        kind=kind,
        enclave="/",
        namespace="/",
        node=node,
        topic=topic,
        dds_type=dds,
        type_hash=type_hash,
    )
    return n, entity


def gid_for(token: str, size: int) -> bytes:
    """A stable GID for one of our entities (rmw_zenoh hashes its token with XXH3-128; any stable
    unique bytes serve: subscribers use the GID to tell publishers apart)."""
    return sha256(token.encode()).digest()[:size]


def attachment(sequence: int, stamp_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's attachment: zenoh ext serialization of (int64, int64, array<uint8, N>)."""
    from zenoh.ext import Int64, z_serialize

    return z_serialize((Int64(sequence), Int64(stamp_ns), bytes(gid))).to_bytes()


def parse_attachment(data: bytes | None, size: int) -> tuple[int, int, bytes]:
    """(sequence, stamp [ns], gid) from an attachment, checked as rmw_zenoh checks it (the GID's
    length must be exactly ``size``); WireError otherwise."""
    if data is None:
        raise WireError("sample without an attachment (rmw_zenoh drops these)")
    if len(data) < 17:
        raise WireError(f"attachment of {len(data)} bytes is too short")
    seq = int.from_bytes(data[0:8], "little", signed=True)
    stamp = int.from_bytes(data[8:16], "little", signed=True)
    n, at = _leb128(data, 16)
    if n != size or len(data) < at + n:
        raise WireError(f"attachment GID of {n} bytes ({len(data) - at} present); this distribution's is {size}")
    return seq, stamp, data[at : at + n]


def _leb128(data: bytes, at: int) -> tuple[int, int]:
    value = shift = 0
    while at < len(data) and shift < 64:
        b = data[at]
        at += 1
        value |= (b & 0x7F) << shift
        if not b & 0x80:
            return value, at
        shift += 7
    raise WireError("attachment: unterminated sequence length")


# --- messages (rosbags) ---------------------------------------------------------------------------
TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
DISTROS = ("humble", "jazzy", "kilted", "rolling")


@lru_cache(maxsize=1)
def _typestore():
    """rosbags' ROS 2 message definitions (Twist and TwistStamped are the same in every distribution)."""
    from lcv.extras import require

    require("ros2", what="the ROS 2 driver")
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def type_hash(ros: str, distro: str) -> str:
    """The type hash a distribution puts in keys: RIHS01 from Jazzy on, none in Humble."""
    if distro not in DISTROS:
        raise ConfigError(f"ROS distribution {distro!r}: choose one of {', '.join(DISTROS)}")
    return NO_TYPE_HASH if distro == "humble" else _typestore().hash_rihs01(ros)


def twist_cdr(
    linear: tuple[float, float, float],
    angular: tuple[float, float, float],
    stamped: bool = False,
    stamp_ns: int = 0,
    frame_id: str = "",
) -> bytes:
    """A geometry_msgs Twist (or TwistStamped) as CDR bytes with the encapsulation header."""
    ts = _typestore()
    V, T = ts.types["geometry_msgs/msg/Vector3"], ts.types[TWIST]
    twist = T(linear=V(*map(float, linear)), angular=V(*map(float, angular)))
    if not stamped:
        return bytes(ts.serialize_cdr(twist, TWIST))
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    msg = ts.types[TWIST_STAMPED](
        header=Header(stamp=Time(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id=frame_id), twist=twist
    )
    return bytes(ts.serialize_cdr(msg, TWIST_STAMPED))


def twist_from_cdr(data: bytes, stamped: bool = False) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """(linear, angular) from Twist / TwistStamped CDR bytes; WireError for anything else."""
    if data[:4] != CDR_LE:
        raise WireError(f"CDR payload starts {data[:4].hex()}, expected little-endian CDR ({CDR_LE.hex()})")
    try:
        msg = _typestore().deserialize_cdr(data, TWIST_STAMPED if stamped else TWIST)
    except Exception as e:  # rosbags raises its own errors on short or malformed data
        raise WireError(f"not a {'TwistStamped' if stamped else 'Twist'}: {e}") from None
    t = msg.twist if stamped else msg
    return (t.linear.x, t.linear.y, t.linear.z), (t.angular.x, t.angular.y, t.angular.z)
