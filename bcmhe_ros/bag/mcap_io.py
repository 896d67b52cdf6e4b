"""MCAP reading and writing in the conventions of rosbag2 (ROS 2 Jazzy).

A file written here is what ``ros2 bag record -s mcap`` would have written for the same
messages, as far as readers can tell:

* profile ``ros2``; one ``ros2msg`` schema per message type, named ``pkg/msg/Type``, whose text is
  the complete message definition (see :func:`message_definition`);
* one ``cdr`` channel per topic carrying ``offered_qos_profiles`` (the YAML string of rosbag2's
  metadata version 9, see :func:`qos_to_metadata`) and ``topic_type_hash``;
* message ``log_time`` = receive time and ``publish_time`` = send time, both in nanoseconds;
* chunk, message, statistics and summary indexes on, so readers can seek and read topic subsets;
* at close, the Metadata record ``rosbag2`` with ``serialized_metadata`` (rosbag2's bag metadata
  YAML, version 9, ``ros_distro: jazzy``), which ``ros2 bag info`` reads.

No node code lives here: it can be used from a node, a script or a test alike.
"""

from __future__ import annotations

import heapq
import importlib
import io
import json
import os
import re
import sys
import tempfile
import time
from typing import (Any, BinaryIO, Callable, Dict, Iterable, Iterator, List, Optional, Sequence,
                    Tuple, Union)

import yaml
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, ChunkIndex, Message, MessageIndex, Metadata, Schema
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, IndexType, Writer
from rclpy.duration import Duration, Infinite
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from rclpy.serialization import deserialize_message, serialize_message

__all__ = [
    'LIBRARY',
    'DEFAULT_CHUNK_SIZE',
    'DEFAULT_FLUSH_INTERVAL_S',
    'McapWriter',
    'RecordedMessage',
    'get_message_class',
    'message_definition',
    'metadata_to_qos',
    'metadata_to_qos_list',
    'normalize_type_name',
    'qos_to_metadata',
    'read_messages',
    'read_metadata',
    'read_qos',
    'read_raw_messages',
    'topics_and_types',
    'type_hash',
]

LIBRARY = 'bcmhe_ros mcap_io (python mcap writer)'

# Chunk size.  A chunk reaches the disk only when it is closed, so the chunk in memory is what
# a crash (SIGKILL, segfault, power loss) takes with it.  A typical bcmhe run carries about
# 50-200 KB/s: wheel speeds and inertial deltas at 100 Hz (~150 B and ~400 B), bearings as
# PointCloud2 at 10-30 Hz (~1-2 KB), ground truth at 100 Hz, estimator pose/markers/diagnostics
# at 1-10 Hz, plus an occasional large nav_msgs/Path.  128 KiB is therefore ~1 s of a typical run
# and well under a second of a busy one.  Because the rate can also be much lower (a chunk would
# then stay open for many seconds), McapWriter additionally closes the open chunk once it is
# DEFAULT_FLUSH_INTERVAL_S old: the loss is bounded by ~1 s whatever the data rate.
DEFAULT_CHUNK_SIZE = 128 * 1024
DEFAULT_FLUSH_INTERVAL_S = 1.0
ROS_DISTRO = 'jazzy'
"""The distribution this package targets; written as the bag's ``ros_distro`` unless the
environment says ``ROS_DISTRO``."""
ROSBAG2_METADATA = 'rosbag2'

_SEPARATOR = '=' * 80
# rosbag2 rosbag2_cpp/.../local_message_definition_source.cpp: field types in .msg text.
_MSG_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
# rosbag2's list, plus wstring (rosbag2 would look for a "pkg/wstring" message and fall back to
# IDL; a wstring field is a primitive in every ROS 2 .msg).
_PRIMITIVE_TYPES = frozenset({
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring'})
_MAX_DEPTH = 50

# rmw's RMW_DURATION_INFINITE = {9223372036, 854775807} = 2**63 - 1 ns.
_INFINITE_NS = 2**63 - 1
# Infinity as Foxy-era RMW implementations reported it (rosbag2_storage qos.cpp maps them too).
_FOXY_INFINITIES = {(0x7FFFFFFFFFFFFFFF // 10**9, 0x7FFFFFFFFFFFFFFF % 10**9),
                    (0x7FFFFFFF, 0xFFFFFFFF), (0x7FFFFFFF, 0x7FFFFFFF)}


# --------------------------------------------------------------------------------------------
# Type names, message classes, definitions
# --------------------------------------------------------------------------------------------

def _split_type(type_name: str) -> Tuple[str, str, str]:
    parts = type_name.strip().split('/')
    if len(parts) == 2:
        return parts[0], 'msg', parts[1]
    if len(parts) == 3:
        return parts[0], parts[1], parts[2]
    raise ValueError(f'not a ROS interface type name: {type_name!r}')


def normalize_type_name(type_name: str) -> str:
    """``pkg/Type`` or ``pkg/msg/Type`` -> ``pkg/msg/Type`` (the form rosbag2 and rclpy use)."""
    pkg, ns, name = _split_type(type_name)
    return f'{pkg}/{ns}/{name}'


def get_message_class(type_name: str) -> type:
    """The rclpy message class of ``pkg/msg/Type`` (``rosidl_runtime_py.get_message`` without
    needing that package)."""
    pkg, ns, name = _split_type(type_name)
    try:
        module = importlib.import_module(f'{pkg}.{ns}')
        return getattr(module, name)
    except (ImportError, AttributeError) as exc:
        raise LookupError(f'message type {type_name!r} is not importable: {exc}') from exc


def _share_dir(pkg: str) -> str:
    """share/<pkg> via the ament index; without AMENT_PREFIX_PATH (a bare venv of ROS wheels),
    the prefix that holds the package's Python module."""
    try:
        from ament_index_python.packages import get_package_share_directory
        return get_package_share_directory(pkg)
    except (ImportError, LookupError, OSError, ValueError):
        pass
    candidates = [os.path.join(sys.prefix, 'share', pkg)]
    try:
        module = importlib.import_module(pkg)
        here = os.path.dirname(os.path.abspath(module.__file__ or ''))
        for _ in range(6):
            here = os.path.dirname(here)
            candidates.append(os.path.join(here, 'share', pkg))
    except ImportError:
        pass
    for candidate in candidates:
        if os.path.isdir(candidate):
            return candidate
    raise LookupError(f'share directory of package {pkg!r} not found')


def _definition_file(type_name: str, ext: str) -> str:
    pkg, ns, name = _split_type(type_name)
    return os.path.join(_share_dir(pkg), ns, name + ext)


def _load_msg_text(type_name: str) -> str:
    path = _definition_file(type_name, '.msg')
    try:
        with open(path, encoding='utf-8') as f:
            return f.read()
    except OSError as exc:
        raise LookupError(f'no .msg definition for {type_name!r} at {path}') from exc


def _msg_dependencies(text: str, package: str) -> List[str]:
    deps = set()
    for match in _MSG_FIELD_TYPE.finditer(text):
        field_type = match.group(1)
        if field_type in _PRIMITIVE_TYPES:
            continue
        deps.add(field_type if '/' in field_type else f'{package}/{field_type}')
    return sorted(deps)  # std::set<std::string> order, as rosbag2


def message_definition(type_name: str) -> str:
    """The ``ros2msg`` schema text rosbag2 stores for ``type_name``.

    The top-level ``.msg`` text as installed, then every dependency once, depth first, the
    dependencies of each definition visited in sorted order, each preceded by ``\\n``, a line of
    80 ``=`` and a line ``MSG: pkg/Type`` (rosbag2's ``message_definition_encoding.md`` and
    ``LocalMessageDefinitionSource::get_full_text``).
    """
    root = normalize_type_name(type_name)
    seen = set()

    def append(current: str, depth: int) -> str:
        if depth <= 0:
            raise RecursionError(f'maximum depth resolving the definition of {root}')
        text = _load_msg_text(current)
        result = text
        for dep in _msg_dependencies(text, _split_type(current)[0]):
            if dep in seen:
                continue
            seen.add(dep)
            result += '\n' + _SEPARATOR + '\nMSG: ' + dep + '\n' + append(dep, depth - 1)
        return result

    return append(root, _MAX_DEPTH)


def type_hash(type_name: str) -> str:
    """The RIHS01 type hash from the installed ``share/<pkg>/msg/<Type>.json``, or ``''``."""
    full = normalize_type_name(type_name)
    try:
        with open(_definition_file(full, '.json'), encoding='utf-8') as f:
            data = json.load(f)
    except (OSError, LookupError, ValueError):
        return ''
    for entry in data.get('type_hashes', []):
        if entry.get('type_name') == full:
            return str(entry.get('hash_string', ''))
    return ''


# --------------------------------------------------------------------------------------------
# QoS <-> offered_qos_profiles
# --------------------------------------------------------------------------------------------

def _duration_ns(value: Any) -> int:
    if isinstance(value, Duration):
        return int(value.nanoseconds)
    if hasattr(value, 'nanoseconds'):
        return int(value.nanoseconds)
    return int(value)


def _time_yaml(value: Any, indent: str) -> str:
    ns = min(max(_duration_ns(value), 0), _INFINITE_NS)
    return f'\n{indent}  sec: {ns // 10**9}\n{indent}  nsec: {ns % 10**9}'


def _policy_str(policy: Any) -> str:
    # rmw_qos_*_policy_to_str spellings ('keep_last', 'best_effort', 'transient_local',
    # 'manual_by_topic', 'system_default', 'best_available'); rosbag2 writes 'unknown' for UNKNOWN.
    return type(policy)(policy).name.lower()


def qos_to_metadata(qos_profiles: Union[QoSProfile, Sequence[QoSProfile]]) -> str:
    """The channel metadata value ``offered_qos_profiles`` of rosbag2 Jazzy (metadata version 9).

    A YAML sequence with one mapping per offered profile, policies as rmw short strings and
    durations as ``{sec, nsec}``, in rosbag2's key order and yaml-cpp's block layout (no trailing
    newline), e.g.::

        - history: keep_last
          depth: 10
          reliability: reliable
          durability: volatile
          deadline:
            sec: 0
            nsec: 0
          lifespan: ...
          liveliness: automatic
          liveliness_lease_duration: ...
          avoid_ros_namespace_conventions: false
    """
    if isinstance(qos_profiles, QoSProfile):
        qos_profiles = [qos_profiles]
    items = []
    for q in qos_profiles:
        items.append(
            f'- history: {_policy_str(q.history)}\n'
            f'  depth: {int(q.depth)}\n'
            f'  reliability: {_policy_str(q.reliability)}\n'
            f'  durability: {_policy_str(q.durability)}\n'
            f'  deadline:{_time_yaml(q.deadline, "  ")}\n'
            f'  lifespan:{_time_yaml(q.lifespan, "  ")}\n'
            f'  liveliness: {_policy_str(q.liveliness)}\n'
            f'  liveliness_lease_duration:{_time_yaml(q.liveliness_lease_duration, "  ")}\n'
            f'  avoid_ros_namespace_conventions: '
            f'{"true" if q.avoid_ros_namespace_conventions else "false"}')
    return '\n'.join(items) if items else '[]'


def _parse_policy(enum_cls: Any, value: Any) -> Any:
    if value is None:
        return enum_cls.SYSTEM_DEFAULT
    if isinstance(value, bool):
        raise ValueError(f'bad {enum_cls.__name__}: {value!r}')
    if isinstance(value, int):  # metadata version <= 8 stored the rmw enum numbers
        return enum_cls(value)
    text = str(value).strip()
    if text.lstrip('-').isdigit():
        return enum_cls(int(text))
    try:
        return enum_cls[text.upper()]
    except KeyError:
        raise ValueError(f'bad {enum_cls.__name__}: {value!r}') from None


def _parse_duration(node: Any) -> Duration:
    if node is None:
        return Duration()
    sec = int(node.get('sec', 0))
    nsec = int(node.get('nsec', 0))
    if (sec, nsec) in _FOXY_INFINITIES:
        return Infinite
    ns = sec * 10**9 + nsec
    if ns >= _INFINITE_NS:
        return Infinite
    return Duration(nanoseconds=ns)


def metadata_to_qos_list(text: str) -> List[QoSProfile]:
    """Every profile of an ``offered_qos_profiles`` string (versions 4-9: ints or strings)."""
    if not text or not text.strip():
        return []
    data = yaml.safe_load(text)
    if data is None:
        return []
    if isinstance(data, dict):
        data = [data]
    out = []
    for node in data:
        history = _parse_policy(HistoryPolicy, node.get('history'))
        depth = int(node.get('depth', 0) or 0)
        out.append(QoSProfile(
            history=history,
            depth=depth,
            reliability=_parse_policy(ReliabilityPolicy, node.get('reliability')),
            durability=_parse_policy(DurabilityPolicy, node.get('durability')),
            deadline=_parse_duration(node.get('deadline')),
            lifespan=_parse_duration(node.get('lifespan')),
            liveliness=_parse_policy(LivelinessPolicy, node.get('liveliness')),
            liveliness_lease_duration=_parse_duration(node.get('liveliness_lease_duration')),
            avoid_ros_namespace_conventions=bool(
                node.get('avoid_ros_namespace_conventions', False)),
        ))
    return out


def metadata_to_qos(text: str) -> QoSProfile:
    """The first profile of ``offered_qos_profiles`` as an rclpy ``QoSProfile``, as recorded
    (history may be UNKNOWN with depth 0: DDS does not tell subscribers a writer's history).
    Raises ``ValueError`` on an empty list."""
    profiles = metadata_to_qos_list(text)
    if not profiles:
        raise ValueError('no QoS profile in offered_qos_profiles')
    return profiles[0]


# --------------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------------

PARTIAL_SUFFIX = '.part'
"""``atomic`` writers write ``<path>.part`` and rename it to ``<path>`` at close."""


def partial_path(path: Union[str, os.PathLike]) -> str:
    return os.fspath(path) + PARTIAL_SUFFIX


def live_path(path: Union[str, os.PathLike]) -> str:
    """Where the recording of ``path`` is now: its ``.part`` while a writer has it open."""
    part = partial_path(path)
    return part if os.path.exists(part) else os.fspath(path)


class PathLock:
    """An exclusive, non-blocking lock on ``<path>.lock`` (fcntl.flock; the file holds the
    owner's pid). Released on :meth:`release` or when the process dies (the kernel drops the
    lock; a stale file is taken over)."""

    def __init__(self, path: Union[str, os.PathLike], what: str = 'writing'):
        import fcntl

        self.path = os.fspath(path) + '.lock'
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            try:
                owner = os.read(fd, 32).decode(errors='replace').strip() or '?'
            finally:
                os.close(fd)
            raise BagError(f'{os.fspath(path)}: another process (pid {owner}) is {what} it; '
                           f'choose another output') from None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        self._fd: Optional[int] = fd

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            os.unlink(self.path)
        except OSError:
            pass
        os.close(self._fd)
        self._fd = None


class McapWriter:
    """An MCAP file in rosbag2's layout.  Not thread-safe: call it from one thread.

    ``atomic=True`` (the recorder): the file is written as ``<path>.part`` under a
    :class:`PathLock` on ``<path>`` (a second writer of the same path gets BagError instead of
    interleaving its chunks), and renamed to ``<path>`` at close; a killed writer leaves the
    footer-less ``.part``, which the readers here read up to its last complete chunk.

    ``flush_interval_s`` closes the open chunk at the first write (or :meth:`maybe_flush`) that
    comes that long after the previous flush, so a crash loses at most about that much data
    whatever the message rate; ``None`` disables it (only the chunk size then triggers writes).
    """

    def __init__(self, path: Union[str, os.PathLike], chunk_size: int = DEFAULT_CHUNK_SIZE,
                 compression: str = 'zstd',
                 flush_interval_s: Optional[float] = DEFAULT_FLUSH_INTERVAL_S,
                 atomic: bool = False):
        self.path = os.fspath(path)
        parent = os.path.dirname(os.path.abspath(self.path))
        os.makedirs(parent, exist_ok=True)
        comp = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4,
                'none': CompressionType.NONE, '': CompressionType.NONE}[compression.lower()]
        self._lock = PathLock(self.path, 'recording to') if atomic else None
        self._file_path = partial_path(self.path) if atomic else self.path
        try:
            self._file: Optional[BinaryIO] = open(self._file_path, 'wb')
        except BaseException:
            if self._lock is not None:
                self._lock.release()
            raise
        self._writer = Writer(self._file, chunk_size=int(chunk_size), compression=comp,
                              index_types=IndexType.ALL, repeat_channels=True,
                              repeat_schemas=True, use_chunking=True, use_statistics=True,
                              use_summary_offsets=True, enable_crcs=True)
        self._writer.start(profile='ros2', library=LIBRARY)
        self._schemas: Dict[str, int] = {}
        self._channels: Dict[str, int] = {}
        self._types: Dict[str, str] = {}
        self._sequence: Dict[int, int] = {}
        self.message_counts: Dict[str, int] = {}
        self._qos_text: Dict[str, str] = {}
        self._first_log: Optional[int] = None
        self._last_log: Optional[int] = None
        self.ros_distro = os.environ.get('ROS_DISTRO') or ROS_DISTRO
        self._flush_interval_ns = (None if flush_interval_s is None
                                   else int(flush_interval_s * 1e9))
        self._last_flush = time.monotonic_ns()
        self._dirty = False
        self._closed = False

    # -- setup ------------------------------------------------------------------------------
    @property
    def closed(self) -> bool:
        return self._closed

    def has_topic(self, topic: str) -> bool:
        return topic in self._channels

    def add_topic(self, topic: str, type_name: str,
                  qos_profile: Union[QoSProfile, Sequence[QoSProfile], None] = None,
                  definition: Optional[str] = None) -> int:
        """Register ``topic`` (schema once per type, one ``cdr`` channel); returns the channel
        id.  ``qos_profile``: the publishers' offered profile(s), stored as
        ``offered_qos_profiles``; ``None`` stores an empty list.  ``definition``: the schema
        text for a type that is not installed here (default: :func:`message_definition`)."""
        self._check_open()
        full = normalize_type_name(type_name)
        if topic in self._channels:
            if self._types[topic] != full:
                raise ValueError(f'{topic} already registered as {self._types[topic]}')
            return self._channels[topic]
        schema_id = self._schemas.get(full)
        if schema_id is None:
            text = message_definition(full) if definition is None else definition
            schema_id = self._writer.register_schema(
                name=full, encoding='ros2msg', data=text.encode('utf-8'))
            self._schemas[full] = schema_id
        profiles = [] if qos_profile is None else qos_profile
        qos_text = qos_to_metadata(profiles)
        channel_id = self._writer.register_channel(
            topic=topic, message_encoding='cdr', schema_id=schema_id,
            metadata={'offered_qos_profiles': qos_text, 'topic_type_hash': type_hash(full)})
        self._channels[topic] = channel_id
        self._types[topic] = full
        self._qos_text[topic] = qos_text
        self._sequence[channel_id] = 0
        self.message_counts[topic] = 0
        return channel_id

    def add_metadata(self, name: str, data: Dict[str, str]) -> None:
        """An MCAP Metadata record (e.g. ``add_metadata('bcmhe_ros', {'scenario': 'loop'})``).
        Do not use the name ``rosbag2``: rosbag2 parses that one as its own bag metadata."""
        self._check_open()
        self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    # -- data -------------------------------------------------------------------------------
    def write(self, topic: str, message_or_bytes: Any, log_time_ns: int,
              publish_time_ns: Optional[int] = None, sequence: Optional[int] = None) -> None:
        """Write one message (an rclpy message, or its CDR bytes as a raw subscription gives
        them).  ``publish_time_ns`` defaults to ``log_time_ns``; ``sequence`` to a per-channel
        counter starting at 1."""
        self._check_open()
        channel_id = self._channels.get(topic)
        if channel_id is None:
            raise KeyError(f'topic {topic!r} not registered; call add_topic first')
        if isinstance(message_or_bytes, (bytes, bytearray, memoryview)):
            data = bytes(message_or_bytes)
        else:
            data = serialize_message(message_or_bytes)
        self._sequence[channel_id] += 1
        seq = self._sequence[channel_id] if sequence is None else int(sequence)
        log_time_ns = int(log_time_ns)
        self._writer.add_message(
            channel_id=channel_id, log_time=log_time_ns, data=data,
            publish_time=log_time_ns if publish_time_ns is None else int(publish_time_ns),
            sequence=seq & 0xFFFFFFFF)
        self.message_counts[topic] += 1
        self._first_log = log_time_ns if self._first_log is None else min(self._first_log,
                                                                          log_time_ns)
        self._last_log = log_time_ns if self._last_log is None else max(self._last_log,
                                                                        log_time_ns)
        self._dirty = True
        self.maybe_flush()

    def maybe_flush(self) -> bool:
        """Flush if data is pending and the flush interval has passed; True if it flushed."""
        if self._closed or not self._dirty or self._flush_interval_ns is None:
            return False
        if time.monotonic_ns() - self._last_flush < self._flush_interval_ns:
            return False
        self.flush()
        return True

    def flush(self) -> None:
        """Close the open chunk and push everything to the OS (no fsync: survives a crash of
        this process, not of the machine)."""
        if self._closed:
            return
        self._writer.flush()
        self._last_flush = time.monotonic_ns()
        self._dirty = False

    def close(self) -> None:
        """Write the summary and footer and close the file.  Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.add_metadata(ROSBAG2_METADATA, {
                'serialized_metadata': self.rosbag2_metadata()})
            self._writer.finish()
        finally:
            if self._file is not None:
                self._file.flush()
                try:
                    os.fsync(self._file.fileno())
                except OSError:
                    pass
                self._file.close()
                self._file = None
                if self._file_path != self.path:
                    os.replace(self._file_path, self.path)
                if self._lock is not None:
                    self._lock.release()

    def rosbag2_metadata(self) -> str:
        """The YAML that rosbag2 Jazzy's MCAP plugin stores at close in the Metadata record
        ``rosbag2`` / ``serialized_metadata`` (``BagMetadata``, version 9): ``ros2 bag info``
        reads duration, start, message counts and ``ros_distro`` from it."""
        start = self._first_log or 0
        duration = (self._last_log - start) if self._last_log is not None else 0
        total = sum(self.message_counts.values())
        name = os.path.basename(self.path)
        data = {
            'version': 9, 'storage_identifier': 'mcap',
            'duration': {'nanoseconds': duration},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': total,
            'topics_with_message_count': [
                {'topic_metadata': {'name': topic, 'type': self._types[topic],
                                    'serialization_format': 'cdr',
                                    'offered_qos_profiles': self._qos_text[topic],
                                    'type_description_hash': type_hash(self._types[topic])},
                 'message_count': self.message_counts[topic]}
                for topic in self._channels],
            'compression_format': '', 'compression_mode': '',
            'relative_file_paths': [name],
            'files': [{'path': name, 'starting_time': {'nanoseconds_since_epoch': start},
                       'duration': {'nanoseconds': duration}, 'message_count': total}],
            'custom_data': {}, 'ros_distro': self.ros_distro,
        }
        return yaml.safe_dump(data, sort_keys=False, default_flow_style=False)

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f'McapWriter for {self.path} is closed')

    def __enter__(self) -> 'McapWriter':
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __del__(self) -> None:  # best effort: an unclosed writer still gets its footer
        try:
            self.close()
        except Exception:  # noqa: BLE001 - never raise from a finaliser
            pass


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------

RecordedMessage = Tuple[str, str, Any, int, int]


class _Decoder:
    """deserialize_message into real rclpy classes (so messages can be republished)."""

    def __init__(self) -> None:
        self._classes: Dict[str, type] = {}

    def __call__(self, type_name: str, data: bytes) -> Any:
        cls = self._classes.get(type_name)
        if cls is None:
            cls = get_message_class(type_name)
            self._classes[type_name] = cls
        return deserialize_message(data, cls)


MCAP_MAGIC = b'\x89MCAP0\r\n'
DamageLog = Optional[Callable[[str], None]]


class BagError(ValueError):
    """A bag path that cannot be used; str() is one line naming the path and the problem."""


def check_input_bag(path: Union[str, os.PathLike]) -> str:
    """``path`` as a string if it is a readable file that starts with the MCAP magic;
    otherwise BagError (no such file, a directory, unreadable, not an MCAP file)."""
    p = os.fspath(path)
    if os.path.isdir(p):
        raise BagError(f'{p}: is a directory, not an MCAP file')
    try:
        with open(p, 'rb') as f:
            head = f.read(len(MCAP_MAGIC))
    except FileNotFoundError:
        raise BagError(f'{p}: no such file') from None
    except OSError as e:
        raise BagError(f'{p}: cannot read it: {e.strerror}') from None
    if head != MCAP_MAGIC:
        raise BagError(f'{p}: not an MCAP file (it does not begin with the MCAP magic bytes)')
    return p


def check_output_path(path: Union[str, os.PathLike]) -> str:
    """``path`` as a string if a file can be created there (its directory exists and is
    writable, and it is not a directory); otherwise BagError naming the problem."""
    p = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(p))
    if os.path.isdir(p):
        raise BagError(f'{p}: is a directory; give a file name')
    if not os.path.isdir(directory):
        raise BagError(f'{p}: directory {directory} does not exist')
    if os.path.exists(p) and not os.access(p, os.W_OK):
        raise BagError(f'{p}: not writable (permission denied)')
    try:                         # a real probe: os.access says yes to root on read-only mounts
        fd, probe = tempfile.mkstemp(dir=directory, prefix='.write-probe-')
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise BagError(f'{p}: cannot write in {directory}: {e.strerror}') from None
    return p


def _summary(stream: BinaryIO):
    """The summary of a file that ends with a valid footer and has chunk indexes, else None."""
    try:
        summary = SeekingReader(stream).get_summary()
        return summary if summary is not None and len(summary.chunk_indexes) > 0 else None
    except Exception:  # noqa: BLE001 - any failure here means "no usable summary"
        return None
    finally:
        stream.seek(0)


def _has_summary(stream: BinaryIO) -> bool:
    return _summary(stream) is not None


def _chunk_records(chunk: Chunk) -> list:
    """The records of a chunk, its CRC checked (mcap's ``validate_crc``)."""
    return breakup_chunk(chunk, validate_crc=True)


def _lost_in(stream: BinaryIO, chunk_index: ChunkIndex) -> Optional[int]:
    """Messages of a chunk according to its message indexes (None if they are unreadable)."""
    try:
        n = 0
        for offset in chunk_index.message_index_offsets.values():
            stream.seek(offset + 1 + 8)
            n += len(MessageIndex.read(ReadDataStream(stream)).records)
        return n
    except Exception:  # noqa: BLE001 - damaged index: count unknown
        return None


def _damage(log: DamageLog, path: str, offset: int, lost: Optional[int], why: str):
    if log is not None:
        what = 'an unknown number of messages' if lost is None else f'{lost} message(s)'
        log(f'{path}: damaged chunk at byte offset {offset} ({why}): skipped, {what} lost')


def _iter_indexed(stream: BinaryIO, summary, path: str, topic_set, damage: DamageLog):
    """Messages of a summarised file in log-time order, chunk by chunk, each CRC-checked; a
    damaged chunk is skipped and reported."""
    heap: list = []
    for i, ci in enumerate(summary.chunk_indexes):
        if topic_set is not None and ci.message_index_offsets and not any(
                summary.channels[c].topic in topic_set for c in ci.message_index_offsets
                if c in summary.channels):
            continue
        heapq.heappush(heap, (ci.message_start_time, ci.chunk_start_offset, -1, i, ci))
    while heap:
        item = heapq.heappop(heap)
        if item[2] >= 0:
            yield item[4]
            continue
        ci = item[4]
        try:
            stream.seek(ci.chunk_start_offset + 1 + 8)
            records = _chunk_records(Chunk.read(ReadDataStream(stream)))
        except Exception as e:  # noqa: BLE001 - CRC, zstd/lz4, struct, overflow: damaged
            _damage(damage, path, ci.chunk_start_offset, _lost_in(stream, ci),
                    f'{type(e).__name__}: {e}'.strip())
            continue
        for n, record in enumerate(records):
            if not isinstance(record, Message):
                continue
            channel = summary.channels.get(record.channel_id)
            if channel is None or (topic_set is not None and channel.topic not in topic_set):
                continue
            schema = summary.schemas.get(channel.schema_id) if channel.schema_id else None
            heapq.heappush(heap, (record.log_time, ci.chunk_start_offset, n, 0,
                                  (schema, channel, record)))


_RECORD_CLASSES = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.MESSAGE: Message,
                   Opcode.METADATA: Metadata, Opcode.MESSAGE_INDEX: MessageIndex}


def _linear_records(stream: BinaryIO, path: str = '', damage: DamageLog = None,
                    truncated: DamageLog = None) -> Iterator[Any]:
    """Every readable record in file order (chunks opened, CRC-checked), for files without a
    usable summary (a recorder that was killed leaves no footer). A damaged chunk is skipped
    and reported (messages lost: from the message indexes after it); the file's end inside a
    record (cut off) ends the pass, reported through ``truncated``."""
    if stream.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
        return
    pending_damage = None                     # (offset, reason) of a chunk whose index follows
    lost = 0

    def settle():
        nonlocal pending_damage, lost
        if pending_damage is not None:
            _damage(damage, path, pending_damage[0], lost or None, pending_damage[1])
        pending_damage, lost = None, 0

    while True:
        offset = stream.tell()
        head = stream.read(9)
        if len(head) == 0:
            break
        if len(head) < 9:
            settle()
            if truncated is not None:
                truncated(f'{path}: the file ends inside a record at byte offset {offset} (cut '
                          f'off, no footer): read up to its last complete chunk')
            return
        opcode, length = head[0], int.from_bytes(head[1:], 'little')
        content = stream.read(length) if length <= (1 << 34) else b''
        if len(content) < length:
            settle()
            if truncated is not None:
                truncated(f'{path}: the file ends inside a record at byte offset {offset} (cut '
                          f'off, no footer): read up to its last complete chunk')
            return
        if opcode == Opcode.MESSAGE_INDEX and pending_damage is not None:
            try:
                lost += len(MessageIndex.read(ReadDataStream(io.BytesIO(content))).records)
            except Exception:  # noqa: BLE001
                pass
            continue
        settle()
        if opcode == Opcode.FOOTER:
            return
        if opcode == Opcode.CHUNK:
            try:
                records = _chunk_records(Chunk.read(ReadDataStream(io.BytesIO(content))))
            except Exception as e:  # noqa: BLE001 - CRC, zstd/lz4, struct, overflow: damaged
                pending_damage = (offset, f'{type(e).__name__}: {e}'.strip())
                continue
            yield from records
            continue
        cls = _RECORD_CLASSES.get(opcode)
        if cls is None or cls is MessageIndex:
            continue
        try:
            yield cls.read(ReadDataStream(io.BytesIO(content)))
        except Exception as e:  # noqa: BLE001 - a damaged record outside chunks
            _damage(damage, path, offset, 1 if cls is Message else 0, f'{type(e).__name__}')
    settle()


def _stream_records(stream: BinaryIO) -> Iterator[Any]:
    """Records in file order, stopping where the file is cut off, skipping damaged chunks."""
    return _linear_records(stream)


def _iter_raw(path: str, topics: Optional[Iterable[str]], damage: DamageLog = None,
              truncated: DamageLog = None
              ) -> Iterator[Tuple[Optional[Schema], Channel, Message]]:
    topic_set = None if topics is None else set(topics)
    with open(path, 'rb') as stream:
        summary = _summary(stream)
        if summary is not None:
            yield from _iter_indexed(stream, summary, path, topic_set, damage)
            return
        # Truncated (crash) or summary-less file: one linear pass up to the last complete
        # chunk, messages (still CDR bytes) sorted by log time in memory; equal log times keep
        # file order, as the indexed path does.
        schemas: Dict[int, Schema] = {}
        channels: Dict[int, Channel] = {}
        heap: List[Tuple[int, int, Tuple[Optional[Schema], Channel, Message]]] = []
        counter = 0
        for record in _linear_records(stream, path, damage, truncated):
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    continue
                if topic_set is not None and channel.topic not in topic_set:
                    continue
                schema = schemas.get(channel.schema_id)
                heapq.heappush(heap, (record.log_time, counter, (schema, channel, record)))
                counter += 1
        while heap:
            yield heapq.heappop(heap)[2]


def read_raw_messages(path: Union[str, os.PathLike], topics: Optional[Iterable[str]] = None,
                      damage: DamageLog = None, truncated: DamageLog = None
                      ) -> Iterator[Tuple[str, str, bytes, int, int]]:
    """As :func:`read_messages`, with the CDR bytes instead of a message (for republishing
    without a deserialize/serialize round trip)."""
    for schema, channel, message in _iter_raw(os.fspath(path), topics, damage, truncated):
        yield (channel.topic, schema.name if schema is not None else '', bytes(message.data),
               message.log_time, message.publish_time)


def read_messages(path: Union[str, os.PathLike], topics: Optional[Iterable[str]] = None,
                  damage: DamageLog = None, truncated: DamageLog = None
                  ) -> Iterator[RecordedMessage]:
    """Yield ``(topic, type_name, ros_message, log_time_ns, publish_time_ns)`` in log-time order.

    Messages are rclpy instances (``deserialize_message`` into the installed class), ready to be
    republished.  A file whose end was cut off (no footer/summary: the recorder crashed) is read
    linearly up to its last complete chunk, without raising (``truncated(line)`` says so).

    Every chunk's CRC is checked; a damaged chunk (CRC mismatch, undecompressible, garbled) is
    skipped and ``damage(line)`` is called with one line naming its byte offset and the number
    of messages lost; a message that does not deserialize is skipped and reported likewise.
    """
    decode = _Decoder()
    for schema, channel, message in _iter_raw(os.fspath(path), topics, damage, truncated):
        type_name = schema.name if schema is not None else ''
        try:
            msg = decode(type_name, message.data)
        except Exception as e:  # noqa: BLE001 - garbage CDR in an unchecked chunk
            if damage is not None:
                damage(f'{os.fspath(path)}: message on {channel.topic} at log time '
                       f'{message.log_time} does not deserialize ({type(e).__name__}): skipped, '
                       f'1 message(s) lost')
            continue
        yield (channel.topic, type_name, msg, message.log_time, message.publish_time)


def _channels_of(path: str) -> Tuple[Dict[int, Schema], Dict[int, Channel]]:
    with open(path, 'rb') as stream:
        if _has_summary(stream):
            summary = SeekingReader(stream).get_summary()
            assert summary is not None
            return dict(summary.schemas), dict(summary.channels)
        schemas: Dict[int, Schema] = {}
        channels: Dict[int, Channel] = {}
        for record in _stream_records(stream):
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
        return schemas, channels


def topics_and_types(path: Union[str, os.PathLike]) -> Dict[str, str]:
    """``{topic: 'pkg/msg/Type'}`` of every channel in the file."""
    schemas, channels = _channels_of(os.fspath(path))
    out = {}
    for channel in channels.values():
        schema = schemas.get(channel.schema_id)
        out[channel.topic] = schema.name if schema is not None else ''
    return out


def read_qos(path: Union[str, os.PathLike]) -> Dict[str, List[QoSProfile]]:
    """``{topic: [offered QoSProfile, ...]}`` from the channels' ``offered_qos_profiles``
    (an empty list where the metadata is missing or unreadable)."""
    _, channels = _channels_of(os.fspath(path))
    out: Dict[str, List[QoSProfile]] = {}
    for channel in channels.values():
        text = channel.metadata.get('offered_qos_profiles', '')
        try:
            out[channel.topic] = metadata_to_qos_list(text)
        except (ValueError, KeyError, TypeError, AttributeError, yaml.YAMLError):
            out[channel.topic] = []
    return out


def read_metadata(path: Union[str, os.PathLike]) -> Dict[str, Dict[str, str]]:
    """``{name: {key: value}}`` of the MCAP Metadata records (later records of a name win)."""
    out: Dict[str, Dict[str, str]] = {}
    with open(os.fspath(path), 'rb') as stream:
        if _has_summary(stream):
            for record in SeekingReader(stream).iter_metadata():
                out[record.name] = dict(record.metadata)
            return out
        for record in _stream_records(stream):
            if isinstance(record, Metadata):
                out[record.name] = dict(record.metadata)
    return out
