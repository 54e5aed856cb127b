"""MCAP the way rosbag2 (Jazzy) writes it: schemas, QoS YAML, the `rosbag2` metadata record.

Pure: no rclpy. The recorder and replay nodes are thin adapters around this module.

What rosbag2 Jazzy writes, and where we read it (ros2/rosbag2, jazzy branch):

- Schemas (rosbag2_cpp LocalMessageDefinitionSource::get_full_text): name `pkg/msg/Type`,
  encoding `ros2msg`, data the root `.msg` text, then for each dependency once, depth
  first, dependencies of one file in sorted order: `"\\n" + "=" * 80 + "\\n" +
  "MSG: pkg/Type\\n" + text`. A field type without a package is in the package of the file
  it appears in. Without a `.msg` it falls back to `.idl` (`ros2idl`, `IDL: pkg/msg/Type`
  delimiters, the root one included), else the encoding is `unknown` with empty data.
- Channels (rosbag2_storage_mcap MCAPStorage::create_topic): message encoding `cdr`,
  metadata `offered_qos_profiles` (rosbag2_storage serialize_rclcpp_qos_vector: yaml-cpp's
  block YAML of a list of profiles, policies by name since metadata version 9, durations
  as sec/nsec) and `topic_type_hash` (`RIHS01_<sha256 hex>`, or empty).
- Messages: log_time = receive time, publish_time = send (source) time.
- Metadata record `rosbag2` (MCAPStorage::update_metadata) with one key,
  `serialized_metadata`: the BagMetadata YAML (rosbag2_storage/yaml.hpp, version 9), the
  same document as a bag directory's metadata.yaml without its `rosbag2_bagfile_information`
  wrapper, QoS profiles nested as YAML lists.

Our writer uses zstd chunk compression where the `zstandard` module is present (rosbag2's
default is none; its `zstd_fast` preset is what we do), then lz4, then none. Each chunk goes
to the OS as soon as it is closed, so a killed recorder loses only the chunk it had open;
wms_tools.recording.recover makes such a file whole again.
"""

from __future__ import annotations

import importlib
import json
import os
import re
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, NamedTuple

import yaml

PROFILE = "ros2"
MESSAGE_ENCODING = "cdr"
METADATA_NAME = "rosbag2"
METADATA_KEY = "serialized_metadata"
#: rosbag2_storage BagMetadata::version in Jazzy.
METADATA_VERSION = 9
STORAGE_IDENTIFIER = "mcap"
#: a bag directory's metadata file and its top-level key (rosbag2_storage MetadataIo)
BAG_METADATA_FILE = "metadata.yaml"
BAG_METADATA_KEY = "rosbag2_bagfile_information"
RULE = "=" * 80

#: what an MCAP file starts and, once closed, ends with
MCAP_MAGIC = b"\x89MCAP0\r\n"

#: RMW_DURATION_INFINITE in nanoseconds (INT64_MAX): what the graph reports for "no limit".
INFINITE_NS = 2**63 - 1

PRIMITIVE_TYPES = frozenset(
    "bool byte char float32 float64 int8 uint8 int16 uint16 int32 uint32 int64 uint64 "
    "string wstring".split()
)

_NAME = r"[A-Za-z][A-Za-z0-9_]*"
_TYPE_NAME = re.compile(rf"^({_NAME})/(?:({_NAME})/)?({_NAME})$")
_IDL_INCLUDE = re.compile(r'(?:^|\n)#include\s+(?:"|<)([a-zA-Z0-9_/]+)\.idl(?:"|>)')


class DefinitionNotFound(LookupError):
    """No interface file for a type on the prefixes searched; the message names it."""


class RecordingError(ValueError):
    """A file that is not a readable ros2 MCAP recording; the message is one line."""


# --------------------------------------------------------------------------- schemas


def split_type_name(name: str) -> tuple[str, str, str]:
    """`pkg/msg/Type` or `pkg/Type` -> (pkg, namespace, Type); the namespace defaults to msg."""
    match = _TYPE_NAME.match(name)
    if not match:
        raise ValueError(f"not a ROS interface type name: {name!r} (want pkg/msg/Type)")
    pkg, namespace, type_ = match.groups()
    return pkg, namespace or "msg", type_


def ament_prefixes(env: Mapping[str, str] = os.environ) -> list[Path]:
    return [Path(p) for p in env.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]


def _share_dirs(package: str, prefixes: Sequence[Path]) -> list[Path]:
    """ament_index get_package_share_directory first (the first prefix whose index has the
    package), then any prefix that simply has share/<package> (an unindexed install)."""
    marked = [
        p / "share" / package
        for p in prefixes
        if (p / "share" / "ament_index" / "resource_index" / "packages" / package).is_file()
    ]
    plain = [p / "share" / package for p in prefixes if (p / "share" / package).is_dir()]
    return marked[:1] + plain


def interface_text(name: str, ext: str, prefixes: Sequence[Path] | None = None) -> str:
    """The text of `share/<pkg>/<ns>/<Type>.<ext>` for type `name`. Raises DefinitionNotFound."""
    pkg, namespace, type_ = split_type_name(name)
    prefixes = ament_prefixes() if prefixes is None else prefixes
    for share in _share_dirs(pkg, prefixes):
        path = share / namespace / f"{type_}.{ext}"
        if path.is_file():
            return path.read_text()
    where = os.pathsep.join(map(str, prefixes)) or "(empty AMENT_PREFIX_PATH)"
    raise DefinitionNotFound(f"no {namespace}/{type_}.{ext} of package {pkg} under {where}")


def msg_dependencies(text: str, package: str) -> list[str]:
    """The non-primitive field types of a .msg text as `pkg/Type`, sorted, each once.

    Per line: drop the comment, take the first token, drop an array suffix (`[]`, `[3]`,
    `[<=3]`) and a string bound (`<=8`); constants (`uint8 A=1`) are primitive.
    """
    deps = set()
    for line in text.splitlines():
        tokens = line.split("#", 1)[0].split()
        if len(tokens) < 2:
            continue
        type_ = re.split(r"[\[<]", tokens[0], maxsplit=1)[0]
        if not type_ or type_ in PRIMITIVE_TYPES:
            continue
        deps.add(type_ if "/" in type_ else f"{package}/{type_}")
    return sorted(deps)


def _full_text(root: str, ext: str, prefixes: Sequence[Path]) -> str:
    label = "MSG" if ext == "msg" else "IDL"
    seen: set[str] = set()

    def append(name: str, depth: int) -> str:
        if depth <= 0:
            raise RecursionError(f"interface dependencies too deep resolving {root}")
        text = interface_text(name, ext, prefixes)
        if ext == "msg":
            deps = msg_dependencies(text, split_type_name(name)[0])
        else:
            deps = sorted(set(_IDL_INCLUDE.findall(text)))
        for dep in deps:
            if dep not in seen:
                seen.add(dep)
                text += f"\n{RULE}\n{label}: {dep}\n" + append(dep, depth - 1)
        return text

    text = append(root, 50)
    return text if ext == "msg" else f"{RULE}\n{label}: {root}\n{text}"


def schema_text(type_name: str, prefixes: Sequence[Path] | None = None) -> str:
    """The rosbag2 `ros2msg` schema data of a type. Raises DefinitionNotFound."""
    return _full_text(type_name, "msg", ament_prefixes() if prefixes is None else prefixes)


def message_definition(
    type_name: str, prefixes: Sequence[Path] | None = None
) -> tuple[str, str]:
    """(encoding, text) of a type's schema as rosbag2 stores it: `ros2msg`, else `ros2idl`,
    else (`unknown`, "") when neither interface file is found."""
    prefixes = ament_prefixes() if prefixes is None else prefixes
    for encoding, ext in (("ros2msg", "msg"), ("ros2idl", "idl")):
        try:
            return encoding, _full_text(type_name, ext, prefixes)
        except DefinitionNotFound:
            continue
    return "unknown", ""


def message_class(type_name: str) -> type:
    """The generated Python class of `pkg/msg/Type` (importlib; no rosidl_runtime_py)."""
    pkg, namespace, type_ = split_type_name(type_name)
    try:
        return getattr(importlib.import_module(f"{pkg}.{namespace}"), type_)
    except (ImportError, AttributeError) as err:
        raise LookupError(f"cannot import {type_name}: {err}") from None


# --------------------------------------------------------------------------- YAML

_PLAIN = re.compile(r"^[A-Za-z0-9_./][A-Za-z0-9_./+\-]*$")


def _scalar(value: Any) -> str:
    if value is None:
        return "~"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, dict):
        return "{}"
    if isinstance(value, (list, tuple)):
        return "[]"
    text = str(value)
    # Plain where YAML reads it back as this same string, else double-quoted like yaml-cpp.
    if _PLAIN.match(text) and yaml.safe_load(text) == text:
        return text
    return json.dumps(text)


def _block(value: Any) -> bool:
    return isinstance(value, (dict, list, tuple)) and len(value) > 0


def _yaml_lines(value: dict | Sequence, indent: int) -> list[str]:
    pad = " " * indent
    lines: list[str] = []
    if isinstance(value, dict):
        for key, item in value.items():
            if _block(item):
                lines += [f"{pad}{key}:", *_yaml_lines(item, indent + 2)]
            else:
                lines.append(f"{pad}{key}: {_scalar(item)}")
        return lines
    for item in value:
        if _block(item):
            sub = _yaml_lines(item, indent + 2)
            lines += [f"{pad}- {sub[0][indent + 2 :]}", *sub[1:]]
        else:
            lines.append(f"{pad}- {_scalar(item)}")
    return lines


def to_yaml(value: dict | Sequence) -> str:
    """Block YAML laid out as yaml-cpp's YAML::Dump does (2-space indent, sequences indented
    under their key, `~` for null, `""` for empty strings, no final newline)."""
    return "\n".join(_yaml_lines(value, 0)) if _block(value) else _scalar(value)


# --------------------------------------------------------------------------- QoS


class Qos(NamedTuple):
    """One QoS profile with rmw's policy names (rmw_qos_*_policy_to_str, plus `unknown`).

    What get_publishers_info_by_topic() reports for a remote publisher has history
    `unknown` and depth 0: DDS discovery does not carry them.
    """

    history: str = "unknown"
    depth: int = 0
    reliability: str = "reliable"
    durability: str = "volatile"
    deadline_ns: int = INFINITE_NS
    lifespan_ns: int = INFINITE_NS
    liveliness: str = "automatic"
    liveliness_lease_duration_ns: int = INFINITE_NS
    avoid_ros_namespace_conventions: bool = False


# Metadata version <= 8 wrote the rmw enum values (rmw/types.h) instead of names.
_V8_NAMES = {
    "history": ["system_default", "keep_last", "keep_all", "unknown"],
    "reliability": ["system_default", "reliable", "best_effort", "unknown", "best_available"],
    "durability": ["system_default", "transient_local", "volatile", "unknown", "best_available"],
    "liveliness": ["system_default", "automatic", "manual_by_node", "manual_by_topic",
                   "unknown", "best_available"],
}  # fmt: skip


def _sec_nsec(ns: int) -> dict[str, int]:
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def qos_to_dict(q: Qos) -> dict[str, Any]:
    """One profile as rosbag2's YAML::convert<Rosbag2QoS>::encode lays it out (v9)."""
    return {
        "history": q.history,
        "depth": q.depth,
        "reliability": q.reliability,
        "durability": q.durability,
        "deadline": _sec_nsec(q.deadline_ns),
        "lifespan": _sec_nsec(q.lifespan_ns),
        "liveliness": q.liveliness,
        "liveliness_lease_duration": _sec_nsec(q.liveliness_lease_duration_ns),
        "avoid_ros_namespace_conventions": q.avoid_ros_namespace_conventions,
    }


def qos_profiles_yaml(profiles: Sequence[Qos]) -> str:
    """The channel metadata `offered_qos_profiles` string ("[]" for no profile)."""
    return to_yaml([qos_to_dict(q) for q in profiles])


def _policy(kind: str, value: Any) -> str:
    if isinstance(value, int) and not isinstance(value, bool):
        names = _V8_NAMES[kind]
        return names[value] if 0 <= value < len(names) else "unknown"
    return str(value)


def _duration_ns(value: Any) -> int:
    if not isinstance(value, dict):
        return INFINITE_NS
    ns = int(value.get("sec", 0)) * 1_000_000_000 + int(value.get("nsec", 0))
    return min(ns, INFINITE_NS)  # Foxy-era "infinite" values exceed INT64_MAX ns


def parse_qos_profiles(data: str | Sequence | None) -> list[Qos]:
    """Profiles from `offered_qos_profiles`: a YAML string (channel metadata, any metadata
    version) or the already parsed list (serialized_metadata v9). Raises ValueError."""
    if isinstance(data, str):
        data = yaml.safe_load(data) if data.strip() else []
    if data is None:
        return []
    if not isinstance(data, list) or not all(isinstance(p, dict) for p in data):
        raise ValueError(f"offered_qos_profiles is not a list of profiles: {data!r:.80}")
    out = []
    for p in data:
        out.append(
            Qos(
                history=_policy("history", p.get("history", "unknown")),
                depth=int(p.get("depth", 0)),
                reliability=_policy("reliability", p.get("reliability", "reliable")),
                durability=_policy("durability", p.get("durability", "volatile")),
                deadline_ns=_duration_ns(p.get("deadline")),
                lifespan_ns=_duration_ns(p.get("lifespan")),
                liveliness=_policy("liveliness", p.get("liveliness", "automatic")),
                liveliness_lease_duration_ns=_duration_ns(p.get("liveliness_lease_duration")),
                avoid_ros_namespace_conventions=bool(
                    p.get("avoid_ros_namespace_conventions", False)
                ),
            )
        )
    return out


def request_qos(offers: Sequence[Qos], depth: int = 1000) -> Qos:
    """What a recorder subscribes with (rosbag2 Rosbag2QoS::adapt_request_to_offers):
    reliable unless some publisher is best effort, transient_local only when every publisher
    is (then it gets their latched messages), keep_last `depth`."""
    every = bool(offers)
    return Qos(
        history="keep_last",
        depth=depth,
        reliability="reliable"
        if every and all(q.reliability == "reliable" for q in offers)
        else "best_effort",
        durability="transient_local"
        if every and all(q.durability == "transient_local" for q in offers)
        else "volatile",
    )


def replay_qos(offers: Sequence[Qos]) -> Qos:
    """What replay publishes with (rosbag2 adapt_offer_to_recorded_offers): the recorded
    offer when all recorded publishers agree on the policies that matter for matching,
    with a known history: keep_last 1 for transient_local topics (the graph's latched
    topics keep one message), keep_last 100 otherwise (rosbag2 uses 10; a fast replay of a
    slot stream should not drop). Else, and for `unknown` policies, the defaults:
    reliable, volatile, automatic."""

    def key(q: Qos) -> tuple:
        return (q.reliability, q.durability, q.deadline_ns, q.liveliness,
                q.liveliness_lease_duration_ns)  # fmt: skip

    if not offers or len({key(q) for q in offers}) != 1:
        return Qos(history="keep_last", depth=100)
    q = offers[0]
    known = {"unknown", "system_default"}
    durability = "volatile" if q.durability in known else q.durability
    return q._replace(
        history="keep_last",
        depth=1 if durability == "transient_local" else 100,
        reliability="reliable" if q.reliability in known else q.reliability,
        durability=durability,
        liveliness="automatic" if q.liveliness in known else q.liveliness,
    )


# --------------------------------------------------------------------------- bag metadata


class TopicSummary(NamedTuple):
    name: str
    type: str
    offered_qos_profiles: tuple[Qos, ...]
    type_description_hash: str
    message_count: int
    serialization_format: str = MESSAGE_ENCODING


def bag_metadata(
    topics: Sequence[TopicSummary],
    *,
    starting_time_ns: int,
    duration_ns: int,
    relative_file_paths: Sequence[str],
    ros_distro: str = "jazzy",
    custom_data: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """The BagMetadata mapping (rosbag2_storage/yaml.hpp, version 9), keys in its order."""
    count = sum(t.message_count for t in topics)
    start = {"nanoseconds_since_epoch": int(starting_time_ns)}
    duration = {"nanoseconds": int(duration_ns)}
    return {
        "version": METADATA_VERSION,
        "storage_identifier": STORAGE_IDENTIFIER,
        "duration": duration,
        "starting_time": start,
        "message_count": count,
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": t.name,
                    "type": t.type,
                    "serialization_format": t.serialization_format,
                    "offered_qos_profiles": [qos_to_dict(q) for q in t.offered_qos_profiles],
                    "type_description_hash": t.type_description_hash,
                },
                "message_count": t.message_count,
            }
            for t in topics
        ],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": list(relative_file_paths),
        "files": [
            {"path": p, "starting_time": start, "duration": duration, "message_count": count}
            for p in relative_file_paths
        ],
        "custom_data": dict(custom_data) if custom_data else None,
        "ros_distro": ros_distro,
    }


def serialized_metadata(*args, **kwargs) -> str:
    """`serialized_metadata` of the `rosbag2` metadata record: YAML of bag_metadata()."""
    return to_yaml(bag_metadata(*args, **kwargs))


# --------------------------------------------------------------------------- writing


def best_compression():
    """mcap CompressionType: zstd if `zstandard` imports, else lz4 if `lz4` does, else none."""
    from mcap.writer import CompressionType

    for module, kind in (("zstandard", CompressionType.ZSTD), ("lz4", CompressionType.LZ4)):
        try:
            importlib.import_module(module)
            return kind
        except ImportError:
            continue
    return CompressionType.NONE


@dataclass
class _Topic:
    channel_id: int
    summary: TopicSummary
    sequence: int = 0
    count: int = 0


@dataclass
class BagWriter:
    """One MCAP file, written as rosbag2 Jazzy's mcap storage plugin does.

    `add_topic` once per topic, `write` per message, `close` at the end (writes the
    `rosbag2` metadata record and the summary; without it the file has no index).
    `chunk_size` (uncompressed bytes) bounds what a kill loses: the open chunk; `flush`
    closes it early. Not thread-safe: call it from one thread (the recorder's executor
    thread).
    """

    path: Path
    prefixes: Sequence[Path] | None = None
    ros_distro: str = field(default_factory=lambda: os.environ.get("ROS_DISTRO", "jazzy"))
    chunk_size: int = 1 << 20

    def __post_init__(self):
        from mcap.writer import Writer

        self.path = Path(self.path)
        self._stream: IO[bytes] = open(self.path, "xb")  # never overwrite a recording
        self._writer = Writer(self._stream, chunk_size=self.chunk_size,
                              compression=best_compression())  # fmt: skip
        self._writer.start(profile=PROFILE, library="fed_wms recorder (rosbag2 mcap layout)")
        self._stream.flush()
        self._written = self._stream.tell()
        self._schemas: dict[str, int] = {}
        self.topics: dict[str, _Topic] = {}
        self.first_ns: int | None = None
        self.last_ns: int | None = None
        self.closed = False

    def add_topic(
        self, name: str, type_name: str, offers: Sequence[Qos], type_hash: str = "",
        definition: tuple[str, bytes] | None = None,
    ) -> int:
        """Register a topic (its schema once per type); return its channel id. The schema
        is `definition` (encoding, data) when given (a recovered file keeps its own), else
        found on the prefixes (message_definition)."""
        if name in self.topics:
            return self.topics[name].channel_id
        if type_name not in self._schemas:
            if definition is None:
                encoding, text = message_definition(type_name, self.prefixes)
                definition = encoding, text.encode()
            self._schemas[type_name] = self._writer.register_schema(
                name=type_name, encoding=definition[0], data=definition[1]
            )
        metadata = {"offered_qos_profiles": qos_profiles_yaml(offers), "topic_type_hash": type_hash}
        channel_id = self._writer.register_channel(
            topic=name, message_encoding=MESSAGE_ENCODING,
            schema_id=self._schemas[type_name], metadata=metadata,
        )  # fmt: skip
        self.topics[name] = _Topic(channel_id, TopicSummary(name, type_name, tuple(offers),
                                                            type_hash, 0))  # fmt: skip
        return channel_id

    def write(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int,
              sequence: int | None = None) -> None:
        """One message; its sequence counts per channel from 1 unless given (recovery
        keeps the recorded one): rclpy gives no per-topic sequence of its own."""
        t = self.topics[topic]
        t.sequence = t.sequence + 1 if sequence is None else sequence
        t.count += 1
        self._writer.add_message(channel_id=t.channel_id, log_time=log_time_ns, data=data,
                                 publish_time=publish_time_ns, sequence=t.sequence)  # fmt: skip
        self.first_ns = log_time_ns if self.first_ns is None else min(self.first_ns, log_time_ns)
        self.last_ns = log_time_ns if self.last_ns is None else max(self.last_ns, log_time_ns)
        if self._stream.tell() != self._written:
            # the writer closed a chunk: hand it to the OS now, not when Python's buffer
            # fills, so a killed process loses only the chunk still open
            self._stream.flush()
            self._written = self._stream.tell()

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """A metadata record besides `rosbag2` (which close writes)."""
        self._writer.add_metadata(name, dict(data))

    def flush(self) -> None:
        """Close the open chunk now and hand it to the OS (nothing when it is empty)."""
        self._writer.flush()
        self._written = self._stream.tell()

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics.values())

    def summaries(self) -> list[TopicSummary]:
        return [t.summary._replace(message_count=t.count) for t in self.topics.values()]

    def close(self) -> None:
        """Write the `rosbag2` metadata record, the summary and the footer. Idempotent."""
        if self.closed:
            return
        self.closed = True
        start = self.first_ns or 0
        text = serialized_metadata(
            self.summaries(), starting_time_ns=start,
            duration_ns=(self.last_ns or start) - start,
            relative_file_paths=[self.path.name], ros_distro=self.ros_distro,
        )  # fmt: skip
        self._writer.add_metadata(METADATA_NAME, {METADATA_KEY: text})
        self._writer.finish()
        self._stream.close()
        write_bag_metadata(self.path, text)

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_bag_metadata(recording: Path, serialized: str) -> Path | None:
    """metadata.yaml beside the recording, as `ros2 bag record` writes it, so its directory
    is a rosbag2 bag (`ros2 bag info DIR`, rosbags' Reader): `serialized_metadata` under
    the `rosbag2_bagfile_information` key. Never over another recording's: a directory
    holds one bag; None then."""
    path = recording.with_name(BAG_METADATA_FILE)
    document = f"{BAG_METADATA_KEY}:\n" + "".join(
        f"  {line}\n" if line else "\n" for line in serialized.splitlines())
    if path.exists():
        try:
            ours = yaml.safe_load(path.read_text())[BAG_METADATA_KEY]["relative_file_paths"] \
                == [recording.name]
        except (OSError, yaml.YAMLError, KeyError, TypeError):
            ours = False
        if not ours:
            return None
    path.write_text(document)
    return path


# --------------------------------------------------------------------------- reading


class RecordedTopic(NamedTuple):
    channel_id: int
    name: str
    type: str
    offered_qos_profiles: list[Qos]
    type_hash: str
    message_count: int


class Recording(NamedTuple):
    path: Path
    topics: list[RecordedTopic]
    start_ns: int
    end_ns: int
    message_count: int
    metadata: dict | None
    """the parsed `serialized_metadata`, or None when the file has no rosbag2 record"""


def open_recording(path: str | os.PathLike) -> Recording:
    """Read a recording's summary. Raises RecordingError with a one-line reason."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    path = Path(path)
    killed = f"{path}: no footer and index: its recorder did not close it (killed?); " \
             "./wms recover makes it readable"
    try:
        with open(path, "rb") as stream:
            if stream.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise RecordingError(f"{path}: not an MCAP file (no MCAP magic)")
            stream.seek(-len(MCAP_MAGIC), os.SEEK_END)
            if stream.read() != MCAP_MAGIC:  # a closed file ends with it too
                raise RecordingError(killed)
            stream.seek(0)
            reader = make_reader(stream)
            header = reader.get_header()
            summary = reader.get_summary()
            if summary is None:
                raise RecordingError(killed)
            metadata = None
            for record in reader.iter_metadata():
                if record.name == METADATA_NAME and METADATA_KEY in record.metadata:
                    metadata = yaml.safe_load(record.metadata[METADATA_KEY])
    except RecordingError:
        raise
    except OSError as err:
        raise RecordingError(f"{path}: {err.strerror or err}") from None
    except (McapError, ValueError, EOFError, yaml.YAMLError) as err:
        raise RecordingError(f"{path}: not a readable MCAP file ({err})") from None
    if header.profile != PROFILE:
        raise RecordingError(f"{path}: MCAP profile {header.profile!r}, not {PROFILE!r}")
    stats = summary.statistics
    counts = stats.channel_message_counts if stats else {}
    topics = []
    for cid, channel in sorted(summary.channels.items()):
        schema = summary.schemas.get(channel.schema_id)
        if schema is None or channel.message_encoding != MESSAGE_ENCODING:
            raise RecordingError(f"{path}: channel {channel.topic} is not a ros2 cdr channel")
        try:
            offers = parse_qos_profiles(channel.metadata.get("offered_qos_profiles", ""))
        except (ValueError, yaml.YAMLError) as err:
            raise RecordingError(
                f"{path}: {channel.topic}: bad offered_qos_profiles ({err})"
            ) from None
        topics.append(RecordedTopic(cid, channel.topic, schema.name, offers,
                                    channel.metadata.get("topic_type_hash", ""),
                                    counts.get(cid, 0)))  # fmt: skip
    return Recording(path, topics,
                     stats.message_start_time if stats else 0,
                     stats.message_end_time if stats else 0,
                     stats.message_count if stats else 0, metadata)  # fmt: skip


def iter_raw_messages(
    path: str | os.PathLike, topics: Iterable[str] | None = None, start_ns: int | None = None
) -> Iterator[tuple[str, bytes, int, int]]:
    """(topic, cdr bytes, log_time, publish_time) in log-time order."""
    from mcap.reader import make_reader

    with open(path, "rb") as stream:
        reader = make_reader(stream)
        wanted = list(topics) if topics is not None else None
        for _schema, channel, message in reader.iter_messages(
            topics=wanted, start_time=start_ns, log_time_order=True
        ):
            yield channel.topic, message.data, message.log_time, message.publish_time
