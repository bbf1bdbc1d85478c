"""A lean chunked MCAP writer for the recorder's per-step hot path.

`mcap.writer.Writer` spends about 3 us of Python per message (a record object, a
BytesIO builder, statistics) and compresses, checksums and writes each chunk on the
caller's thread; a recording writes three or four messages per ~150 us step, so that
alone would take most of the time budget. This writer appends each message to the open
chunk with one `struct.pack`, and hands finished chunks to a background thread that
compresses, checksums and writes them: zstd, lz4, zlib.crc32 and file writes release
the GIL, so that work runs beside the simulation. Chunks and message indexes are packed
here (their Python serialisers cost as much again); every other record is serialised by
the `mcap` package's own record classes, and the files are read back, CRCs checked, by
`mcap`'s readers in the tests. It writes chunk CRCs, the data section CRC, message
indexes and a full summary (schemas, channels, statistics, chunk and metadata indexes,
summary offsets), as `mcap.writer.Writer` does.
"""

from __future__ import annotations

import queue
import struct
import sys
import threading
import zlib
from array import array
from collections import defaultdict

import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel, ChunkIndex, DataEnd, Footer, Header, Metadata, MetadataIndex, Schema,
    Statistics, SummaryOffset)

MAGIC = b"\x89MCAP0\r\n"
_MESSAGE_HEADER = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, times
_MESSAGE_FIXED = 2 + 4 + 8 + 8
_RECORD_HEADER = struct.Struct("<BQ")  # opcode, length
_CHUNK_FIELDS = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, len(compression)
_INDEX_FIELDS = struct.Struct("<HI")  # channel, records length
_U64 = struct.Struct("<Q")
_NATIVE_U64_LE = sys.byteorder == "little" and array("Q").itemsize == 8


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

    `flush()` ends the open chunk and has it written out (and `add_message` ends one
    that outgrows `chunk_size`); a file cut short after a chunk is written is readable
    up to that chunk. `finish()` writes the summary and waits for everything to be
    written. With `background=False` all writing happens on the caller's thread.
    An error of the background thread (a full disk) is raised by the next call.
    """

    def __init__(self, stream, compression: str = "zstd", level: int = 1,
                 chunk_size: int = 4 * 1024 * 1024, background: bool = True):
        self._stream = stream
        self._compress = _compressor(compression, level)
        self._compression = "" if self._compress is None else compression
        self._chunk_size = chunk_size
        # Written only by the writing thread:
        self._crc = 0  # of the data section, magic included, as mcap's readers check it
        self._offset = 0
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._message_counts: dict[int, int] = defaultdict(int)
        self._start_time: int | None = None
        self._end_time = 0
        # Written only by the caller's thread:
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk = bytearray()
        self._index: dict[int, array] = {}
        self._finished = False
        self._error: BaseException | None = None
        self._queue: queue.SimpleQueue | None = None
        self._thread: threading.Thread | None = None
        if background:
            self._queue = queue.SimpleQueue()
            self._thread = threading.Thread(target=self._work, name="mcap-writer", daemon=True)
            self._thread.start()

    # ---- the writing thread -----------------------------------------------------------

    def _work(self, block: bool = True) -> None:
        """Runs queued tasks until the stop mark (or, unblocked, until none is left)."""
        while True:
            try:
                task = self._queue.get(block)
            except queue.Empty:
                return
            if task is None:
                return
            if isinstance(task, threading.Event):
                task.set()
            elif self._error is None:
                try:
                    task[0](*task[1:])
                except BaseException as error:  # kept for the caller's next call
                    self._error = error

    def _run(self, *task) -> None:
        """Runs a writing task in order: on the writing thread, or here."""
        if self._error is not None:
            error, self._error = self._error, None
            raise OSError(f"writing the MCAP file failed: {error}") from error
        if self._finished:
            raise ValueError("the MCAP writer is finished")
        if self._queue is None:
            task[0](*task[1:])
        else:
            self._queue.put(task)

    def _write(self, data) -> None:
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

    def _write_metadata(self, record: Metadata) -> None:
        offset = self._write_record(record)
        self._metadata_indexes.append(
            MetadataIndex(offset=offset, length=self._offset - offset, name=record.name))

    def _write_chunk(self, records: bytearray, indexes: dict[int, array], start: int,
                     end: int) -> None:
        data = records if self._compress is None else self._compress(records)
        compression = self._compression.encode()
        # The chunk record, as mcap.records.Chunk writes it (without copying the data).
        chunk_offset = self._offset
        fields = _CHUNK_FIELDS.pack(start, end, len(records), zlib.crc32(records),
                                    len(compression))
        length = len(fields) + len(compression) + 8 + len(data)
        self._write(_RECORD_HEADER.pack(Opcode.CHUNK, length) + fields + compression
                    + _U64.pack(len(data)))
        self._write(data)
        chunk_length = self._offset - chunk_offset
        # One message index per channel: (log time, offset in the chunk) pairs.
        index_offsets = {}
        parts = []
        index_start = position = self._offset
        for cid, entries in indexes.items():
            pairs = entries.tobytes() if _NATIVE_U64_LE else np.asarray(entries, "<u8").tobytes()
            record = (_RECORD_HEADER.pack(Opcode.MESSAGE_INDEX, 2 + 4 + len(pairs))
                      + _INDEX_FIELDS.pack(cid, len(pairs)) + pairs)
            index_offsets[cid] = position
            position += len(record)
            parts.append(record)
            self._message_counts[cid] += len(entries) // 2
        self._write(b"".join(parts))
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=chunk_offset,
            chunk_length=chunk_length, message_index_offsets=index_offsets,
            message_index_length=self._offset - index_start,
            compression=self._compression, compressed_size=len(data),
            uncompressed_size=len(records)))
        self._start_time = start if self._start_time is None else min(self._start_time, start)
        self._end_time = max(self._end_time, end)

    def _write_end(self) -> None:
        """The data end, the summary and the footer."""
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

    # ---- the caller's API -------------------------------------------------------------

    def start(self, profile: str = "", library: str = "") -> None:
        self._run(self._write, MAGIC)
        self._run(self._write_record, Header(profile=profile, library=library))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._run(self._write_record, schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        channel = Channel(id=len(self._channels) + 1, topic=topic,
                          message_encoding=message_encoding, schema_id=schema_id,
                          metadata=dict(metadata or {}))
        self._channels.append(channel)
        self._run(self._write_record, channel)
        self._index[channel.id] = array("Q")  # (log time, offset) pairs, flattened
        return channel.id

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self.flush_chunk()
        self._run(self._write_metadata, Metadata(name=name, metadata=dict(data)))

    def add_message(self, channel_id: int, log_time: int, data: bytes,
                    publish_time: int) -> None:
        chunk = self._chunk
        index = self._index[channel_id]
        index.append(log_time)
        index.append(len(chunk))
        chunk += _MESSAGE_HEADER.pack(Opcode.MESSAGE, _MESSAGE_FIXED + len(data), channel_id,
                                      0, log_time, publish_time)
        chunk += data
        if len(chunk) > self._chunk_size:
            self.flush_chunk()

    def add_batch(self, messages) -> None:
        """Adds (log time, channel id, data) messages; each one's publish time is its
        log time."""
        chunk = self._chunk
        index = self._index
        pack = _MESSAGE_HEADER.pack
        for log_time, channel_id, data in messages:
            entries = index[channel_id]
            entries.append(log_time)
            entries.append(len(chunk))
            chunk += pack(Opcode.MESSAGE, _MESSAGE_FIXED + len(data), channel_id, 0, log_time,
                          log_time)
            chunk += data
        if len(chunk) > self._chunk_size:
            self.flush_chunk()

    def flush_chunk(self) -> None:
        """Ends the open chunk and has it written (nothing if it is empty)."""
        indexes = {cid: entries for cid, entries in self._index.items() if entries}
        if not indexes:
            return
        start = min(min(entries[0::2]) for entries in indexes.values())
        end = max(max(entries[0::2]) for entries in indexes.values())
        self._run(self._write_chunk, self._chunk, indexes, start, end)
        self._chunk = bytearray()
        self._index = {cid: array("Q") for cid in self._index}

    def flush(self, wait: bool = False) -> None:
        """Ends the open chunk and has it written out and the stream flushed; with
        `wait`, returns once that is done."""
        self.flush_chunk()
        self._run(self._stream.flush)
        if wait:
            self._drain()

    def _drain(self) -> None:
        if self._queue is not None:
            if self._thread.is_alive():
                done = threading.Event()
                self._queue.put(done)
                done.wait()
            else:  # no writing thread (a forked child): write here
                self._work(block=False)
        if self._error is not None:
            error, self._error = self._error, None
            raise OSError(f"writing the MCAP file failed: {error}") from error

    def finish(self) -> None:
        """Writes the data end, the summary and the footer, and waits until everything
        is written (the stream stays open)."""
        if self._finished:
            return
        try:
            self.flush_chunk()
            self._run(self._write_end)
            self._finished = True
            self._drain()
        finally:
            self._finished = True
            if self._queue is not None and self._thread.is_alive():
                self._queue.put(None)
                self._thread.join()
