"""A lean chunked MCAP writer for the recorder's per-step hot path.

`mcap.writer.Writer` spends about 3 us of Python per message (a record object, a
BytesIO builder, statistics); a recording writes four messages per 130 us step, so
that alone would be a third of the time budget. This writer appends each message to the
open chunk with one `struct.pack` and does the rest once per chunk. Every record other
than a message is serialised by the `mcap` package's own record classes, and the files
are read back (with CRC checks) by `mcap`'s readers in the tests. It writes chunk CRCs,
the data section CRC, message indexes and a full summary (schemas, channels,
statistics, chunk and metadata indexes, summary offsets), as `mcap.writer.Writer` does.
"""

from __future__ import annotations

import struct
import zlib
from collections import defaultdict

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, MessageIndex, Metadata,
    MetadataIndex, Schema, Statistics, SummaryOffset)

MAGIC = b"\x89MCAP0\r\n"
_MESSAGE_HEADER = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, times
_MESSAGE_FIXED = 2 + 4 + 8 + 8


def _compressor(compression: str, level: int):
    if compression == "zstd":
        import zstandard
        return zstandard.ZstdCompressor(level=level).compress
    if compression == "lz4":
        import lz4.frame
        return lz4.frame.compress
    if compression in ("", "none"):
        return None
    raise ValueError(f"compression={compression!r} is not one of 'zstd', 'lz4', 'none'")


class McapWriter:
    """Writes one MCAP file to a binary stream; messages go into chunks.

    A chunk is written out by `flush()` (and when it outgrows `chunk_size`); a file cut
    short after a flush is readable up to that chunk. `finish()` writes the summary.
    """

    def __init__(self, stream, compression: str = "zstd", level: int = 1,
                 chunk_size: int = 4 * 1024 * 1024):
        self._stream = stream
        self._compress = _compressor(compression, level)
        self._compression = "" if self._compress is None else compression
        self._chunk_size = chunk_size
        self._crc = 0  # of the data section, magic included, as mcap's readers check it
        self._offset = 0
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._message_counts: dict[int, int] = defaultdict(int)
        self._start_time: int | None = None
        self._end_time = 0
        self._chunk = bytearray()
        self._index: dict[int, list[tuple[int, int]]] = {}
        self._finished = False

    # ---- records ----------------------------------------------------------------------

    def _write(self, data: bytes) -> None:
        self._stream.write(data)
        self._crc = zlib.crc32(data, self._crc)
        self._offset += len(data)

    def _write_record(self, record) -> int:
        """Writes one mcap record; returns its offset."""
        builder = RecordBuilder()
        record.write(builder)
        offset = self._offset
        self._write(builder.end())
        return offset

    def start(self, profile: str = "", library: str = "") -> None:
        self._write(MAGIC)
        self._write_record(Header(profile=profile, library=library))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._write_record(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        channel = Channel(id=len(self._channels) + 1, topic=topic,
                          message_encoding=message_encoding, schema_id=schema_id,
                          metadata=dict(metadata or {}))
        self._channels.append(channel)
        self._write_record(channel)
        self._index[channel.id] = []
        return channel.id

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self.flush_chunk()
        record = Metadata(name=name, metadata=dict(data))
        offset = self._write_record(record)
        self._metadata_indexes.append(
            MetadataIndex(offset=offset, length=self._offset - offset, name=name))

    def add_message(self, channel_id: int, log_time: int, data: bytes,
                    publish_time: int) -> None:
        chunk = self._chunk
        self._index[channel_id].append((log_time, len(chunk)))
        chunk += _MESSAGE_HEADER.pack(Opcode.MESSAGE, _MESSAGE_FIXED + len(data), channel_id,
                                      0, log_time, publish_time)
        chunk += data
        if len(chunk) > self._chunk_size:
            self.flush_chunk()

    # ---- chunks -----------------------------------------------------------------------

    def flush_chunk(self) -> None:
        """Writes the open chunk and its message indexes (nothing if it is empty)."""
        indexes = {cid: entries for cid, entries in self._index.items() if entries}
        if not indexes:
            return
        records = bytes(self._chunk)
        times = [t for entries in indexes.values() for t, _ in entries]
        start, end = min(times), max(times)
        data = records if self._compress is None else self._compress(records)
        chunk = Chunk(compression=self._compression, data=data, message_start_time=start,
                      message_end_time=end, uncompressed_crc=zlib.crc32(records),
                      uncompressed_size=len(records))
        chunk_offset = self._write_record(chunk)
        chunk_length = self._offset - chunk_offset
        index_offsets = {}
        builder = RecordBuilder()
        index_start = self._offset
        for cid, entries in indexes.items():
            index_offsets[cid] = index_start + builder.count
            MessageIndex(channel_id=cid, records=list(entries)).write(builder)
            self._message_counts[cid] += len(entries)
        index_bytes = builder.end()
        self._write(index_bytes)
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=chunk_offset,
            chunk_length=chunk_length, message_index_offsets=index_offsets,
            message_index_length=len(index_bytes), compression=self._compression,
            compressed_size=len(data), uncompressed_size=len(records)))
        self._start_time = start if self._start_time is None else min(self._start_time, start)
        self._end_time = max(self._end_time, end)
        self._chunk = bytearray()
        for entries in self._index.values():
            entries.clear()

    def flush(self) -> None:
        """Writes the open chunk out to the stream and flushes the stream."""
        self.flush_chunk()
        self._stream.flush()

    # ---- end --------------------------------------------------------------------------

    def finish(self) -> None:
        """Writes the data end, the summary and the footer (the stream stays open)."""
        if self._finished:
            return
        self._finished = True
        self.flush_chunk()
        self._write_record(DataEnd(data_section_crc=self._crc))
        summary_start = self._offset
        builder = RecordBuilder()
        offsets = []

        def group(opcode, records) -> None:
            start = builder.count
            for record in records:
                record.write(builder)
            if builder.count > start:
                offsets.append(SummaryOffset(group_opcode=opcode,
                                             group_start=summary_start + start,
                                             group_length=builder.count - start))

        group(Opcode.SCHEMA, self._schemas)
        group(Opcode.CHANNEL, self._channels)
        group(Opcode.STATISTICS, [Statistics(
            message_count=sum(self._message_counts.values()),
            schema_count=len(self._schemas), channel_count=len(self._channels),
            attachment_count=0, metadata_count=len(self._metadata_indexes),
            chunk_count=len(self._chunk_indexes),
            message_start_time=self._start_time or 0, message_end_time=self._end_time,
            channel_message_counts=dict(self._message_counts))])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + builder.count
        for offset in offsets:
            offset.write(builder)
        summary = builder.end()
        # The footer's CRC covers the summary and the footer's fields before the CRC.
        footer_prefix = struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start,
                                    summary_offset_start)
        summary_crc = zlib.crc32(footer_prefix, zlib.crc32(summary))
        self._write(summary)
        self._write_record(Footer(summary_start=summary_start,
                                  summary_offset_start=summary_offset_start,
                                  summary_crc=summary_crc))
        self._write(MAGIC)
        self._stream.flush()
