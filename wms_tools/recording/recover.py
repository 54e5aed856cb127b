"""Make a recording whole again after its recorder died without closing it (SIGKILL).

Such a file is intact up to the kill but has no `rosbag2` metadata record, summary, index
or footer, so seeking readers (mcap's make_reader, ./wms replay) refuse it. As `mcap
recover` and `ros2 bag reindex` do, recover() reads it front to back with mcap's
StreamReader, keeps every complete chunk, stops where the file is cut off, and writes the
schemas, channels and messages it found through BagWriter: a well-formed file with the
rosbag2 metadata, summary and index. A chunk that fails its CRC or decompression is
skipped and counted (the records around it are framed by their lengths, so reading goes
on). What the kill cost is the chunk the recorder had open: see the recorder's
`chunk_size` and `flush_period_s`.

Pure: no rclpy. The source is only read; the output is never overwritten.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import NamedTuple

import yaml
from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from wms_tools.recording.mcap_ros2 import (
    MESSAGE_ENCODING,
    METADATA_NAME,
    PROFILE,
    BagWriter,
    RecordingError,
    parse_qos_profiles,
)

# What StreamReader raises where a file is cut off: EndOfFile for a record shorter than
# its length, struct.error for a cut length field, ValueError (UnicodeDecodeError) for a
# cut string, McapError for a length past the end of the file.
_CUT = (McapError, struct.error, ValueError)


def _chunk_errors() -> tuple[type[Exception], ...]:
    """What a damaged chunk raises: a CRC mismatch (ValueError), an unknown compression
    (McapError), or its decompressor's own error."""
    errors: list[type[Exception]] = [McapError, ValueError, struct.error]
    try:
        import zstandard

        errors.append(zstandard.ZstdError)
    except ImportError:
        pass
    try:
        import lz4.frame  # noqa: F401  (it raises RuntimeError on bad data)

        errors.append(RuntimeError)
    except ImportError:
        pass
    return tuple(errors)


class Recovered(NamedTuple):
    output: Path
    messages: dict[str, int]   # recovered messages per topic, every recovered topic
    chunks: int                # complete chunks read
    bad_chunks: int            # chunks skipped: CRC or decompression failed
    skipped: int               # messages without a ros2 cdr channel and schema
    complete: bool             # the source had its footer: it was whole already
    stopped: str               # why reading stopped early ("" when complete)


def default_output(source: Path) -> Path:
    """recording.mcap -> recording.recovered.mcap beside it."""
    return source.with_name(f"{source.stem}.recovered{source.suffix or '.mcap'}")


class _Copy:
    """The records read so far, copied into `out` as they come."""

    def __init__(self, out: BagWriter):
        self.out = out
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, str | None] = {}  # channel id -> topic, None: not ros2 cdr
        self.chunks = self.bad_chunks = self.skipped = 0
        self.chunk_errors = _chunk_errors()

    def take(self, record) -> None:
        if isinstance(record, Chunk):
            try:
                inner = breakup_chunk(record, validate_crc=True)
            except self.chunk_errors:
                self.bad_chunks += 1
                return
            self.chunks += 1
            for r in inner:
                self.take(r)
        elif isinstance(record, Schema):
            self.schemas.setdefault(record.id, record)
        elif isinstance(record, Channel):
            if record.id not in self.channels:  # the summary repeats them
                self.channels[record.id] = self.add_channel(record)
        elif isinstance(record, Message):
            topic = self.channels.get(record.channel_id)
            if topic is None:
                self.skipped += 1
            else:
                self.out.write(topic, record.data, record.log_time, record.publish_time,
                               record.sequence)
        elif isinstance(record, Metadata) and record.name != METADATA_NAME:
            self.out.add_metadata(record.name, record.metadata)  # rosbag2's is rebuilt

    def add_channel(self, channel: Channel) -> str | None:
        schema = self.schemas.get(channel.schema_id)
        if schema is None or channel.message_encoding != MESSAGE_ENCODING:
            return None
        try:
            offers = parse_qos_profiles(channel.metadata.get("offered_qos_profiles", ""))
        except (ValueError, yaml.YAMLError):
            offers = []  # advisory (replay falls back to the defaults); the messages count
        self.out.add_topic(channel.topic, schema.name, offers,
                           channel.metadata.get("topic_type_hash", ""),
                           definition=(schema.encoding, schema.data))
        return channel.topic


def recover(source: str | os.PathLike, output: str | os.PathLike | None = None) -> Recovered:
    """Copy every complete chunk of `source` into a well-formed recording at `output`
    (default: default_output). Raises RecordingError (one line) for a file that is not a
    ros2 MCAP at all, or an output that exists."""
    source = Path(source)
    out_path = Path(output) if output else default_output(source)
    try:
        stream = open(source, "rb")
    except OSError as err:
        raise RecordingError(f"{source}: {err.strerror or err}") from None
    with stream:
        # a length past the end of the file is a cut (or damaged) record, not one to load
        size = os.fstat(stream.fileno()).st_size
        records = StreamReader(stream, emit_chunks=True, record_size_limit=size).records
        try:
            header = next(records)
        except (StopIteration, *_CUT):
            raise RecordingError(f"{source}: not an MCAP file (no MCAP magic and header)") from None
        if not isinstance(header, Header) or header.profile != PROFILE:
            profile = header.profile if isinstance(header, Header) else "none"
            raise RecordingError(f"{source}: MCAP profile {profile!r}, not {PROFILE!r}")
        try:
            out = BagWriter(out_path)
        except FileExistsError:
            raise RecordingError(f"output exists, not overwriting: {out_path}") from None
        except OSError as err:
            raise RecordingError(f"{out_path}: {err.strerror or err}") from None
        with out:
            copy = _Copy(out)
            complete, stopped = False, ""
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    break
                except _CUT as err:  # only the reader's errors: ours are bugs, not a cut
                    stopped = f"{type(err).__name__} {err}".strip()
                    break
                complete = complete or isinstance(record, Footer)
                copy.take(record)
            messages = {name: t.count for name, t in out.topics.items()}
    return Recovered(out_path, messages, copy.chunks, copy.bad_chunks, copy.skipped,
                     complete, "" if complete else stopped or "no footer")
