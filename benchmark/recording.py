"""Episode recording to MCAP, crash recovery, reading with validation, and replay in Rerun.

Schemas and file layout: docs/recording.md. Every import of `mcap` and `rerun` stays inside the
functions of this module, so the rest of the suite (and `import benchmark.recording`) runs without
them; they are needed only when a recording is written, read or replayed.

Writing (the evaluation harness calls exactly these hooks):

    with Recorder("run.mcap", {"seed": 0, "config": cfg, "policy": policy.describe()}) as rec:
        rec.begin(state, envs)                       # episodes start in envs: one /episode/map each
        new_state, result = step(state, actions, cfg)
        rec.step(state, new_state, result, running)  # one /episode/step per running env
        rec.end(new_state, finished, metrics)        # one /episode/summary each, then a flush

With VectorEnv's auto-reset: `rec.step(prev, state, result, running, finished=finished)`, then
`rec.end(finished.state, finished.envs, finished.metrics)` and `rec.begin(state, finished.envs)`.

`end` finishes the MCAP chunk in progress and hands it to the OS, so a process killed afterwards
keeps every episode that had ended; `recover` turns such a truncated file into a valid one.
Log times are a pure function of (episode id, t), so the same seed and actions give a byte-identical
file.
"""
from __future__ import annotations

import argparse
import base64
import dataclasses
import io
import json
import math
import os
import shutil
import socket
import struct
import subprocess
import sys
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

TOOL = "uavbench"
"""The `tool` tag of every recording this suite writes (in /run and in the MCAP header's library)."""
SCHEMA_VERSION = 1
"""Version of the four message schemas below; a reader rejects files of another version."""

TOPIC_RUN = "/run"
TOPIC_MAP = "/episode/map"
TOPIC_STEP = "/episode/step"
TOPIC_SUMMARY = "/episode/summary"
TOPICS = (TOPIC_RUN, TOPIC_MAP, TOPIC_STEP, TOPIC_SUMMARY)
SCHEMA_NAMES = {
    TOPIC_RUN: f"{TOOL}.RunMetadata/v{SCHEMA_VERSION}",
    TOPIC_MAP: f"{TOOL}.EpisodeMap/v{SCHEMA_VERSION}",
    TOPIC_STEP: f"{TOOL}.EpisodeStep/v{SCHEMA_VERSION}",
    TOPIC_SUMMARY: f"{TOOL}.EpisodeSummary/v{SCHEMA_VERSION}",
}
SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
HEADER_LIBRARY = f"{TOOL} recording v{SCHEMA_VERSION}"
MASK_ENCODING = "packbits-base64"
"""Maps: base64 of numpy.packbits(mask.ravel()) (row-major [y, x], first cell in the most significant
bit, zero-padded to whole bytes). Decode: np.unpackbits(np.frombuffer(b64decode(s), np.uint8),
count=M*M).reshape(M, M).astype(bool)."""
STATUS = ("active", "returned", "crashed")
TERMS = ("explore", "safety", "landing_failure", "energy")
"""Reward terms in the order the core sums them into the reward (Eq. 14)."""

# Log times (ns): a pure function of (episode id, t), never the wall clock.
EPISODE_NS = 10 ** 12   # episode k occupies [(k+1)*1e12, (k+2)*1e12): 1000 s per episode
STEP_NS = 10 ** 6       # step t at +t ms
MAX_STEPS = EPISODE_NS // STEP_NS - 1
MAX_EPISODE_ID = (2 ** 63 - 1) // EPISODE_NS - 2
COMPRESSIONS = ("zstd", "lz4", "none")
WRITERS = ("fast", "mcap")
"""Recorder backends: "fast" (default) is this module's lean chunked writer; "mcap" is the reference
mcap.writer.Writer (5-10 us more per message). Both give byte-identical files (tested)."""

_MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_DATA_END = 1, 2, 3, 4, 5, 6, 15


def log_time(episode_id: int, t: int, part: int = 0) -> int:
    """MCAP log time of a message of episode `episode_id` at step t; part 1 orders the summary last."""
    return (int(episode_id) + 1) * EPISODE_NS + int(t) * STEP_NS + part


# ------------------------------------------------------------------------------------------ schemas
def _int_list(desc):
    return {"type": "array", "items": {"type": "integer"}, "description": desc}


def _uav_list(item, desc):
    return {"type": "array", "items": item, "description": desc + " One entry per launched UAV, slot order."}


_MASK = {"type": "string", "contentEncoding": "base64",
         "description": "[M, M] bool mask, " + MASK_ENCODING + ": base64 of numpy.packbits(mask.ravel()), "
                        "row-major [y, x], most significant bit first."}
_POSITIONS = _uav_list({"type": "array", "items": {"type": "integer"}, "minItems": 2, "maxItems": 2},
                       "(x, y) cell of each UAV.")
_COMMON = {
    "episode_id": {"type": "integer", "description": "Index of the episode in its seeded stream (EnvState.episode_id)."},
    "env": {"type": "integer", "description": "Environment slot of the batch that played the episode."},
}

SCHEMAS = {
    TOPIC_RUN: {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": SCHEMA_NAMES[TOPIC_RUN],
        "description": "Once per file, first message: what produced the recording.",
        "type": "object",
        "required": ["tool", "schema_version", "metadata"],
        "properties": {
            "tool": {"const": TOOL},
            "schema_version": {"const": SCHEMA_VERSION},
            "metadata": {"type": "object", "description": "The Recorder's metadata argument as JSON "
                         "(config, seed, git commit, checkpoint hash, policy, ...)."},
        },
    },
    TOPIC_MAP: {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": SCHEMA_NAMES[TOPIC_MAP],
        "description": "Once per episode, at its start (t = 0): the map and the UAVs after reset.",
        "type": "object",
        "required": ["episode_id", "env", "size", "num_uavs", "mask_encoding", "obstacles", "landing",
                     "explorable", "explored", "position", "energy"],
        "properties": {
            **_COMMON,
            "size": {"type": "integer", "description": "M: the map is M x M cells; flat cell index = y*M + x."},
            "num_uavs": {"type": "integer", "description": "UAVs launched (they hold slots 0..num_uavs-1)."},
            "mask_encoding": {"const": MASK_ENCODING},
            "obstacles": _MASK, "landing": _MASK,
            "explorable": {**_MASK, "description": "docs/spec.md §6 explorable cells. " + _MASK["description"]},
            "explored": {**_MASK, "description": "Joint explored map after the reset scan. " + _MASK["description"]},
            "position": _POSITIONS,
            "energy": _uav_list({"type": "integer"}, "Initial energy b0 of each UAV."),
        },
    },
    TOPIC_STEP: {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": SCHEMA_NAMES[TOPIC_STEP],
        "description": "One per step per running environment: the UAVs after step t and what the step did.",
        "type": "object",
        "required": ["episode_id", "env", "t", "position", "energy", "status", "acted", "proposed", "applied",
                     "replaced", "terms", "revealed"],
        "properties": {
            **_COMMON,
            "t": {"type": "integer", "description": "Steps taken after this step (1 for the first step)."},
            "position": _POSITIONS,
            "energy": _uav_list({"type": "integer"}, "Remaining energy after the step."),
            "status": _uav_list({"enum": list(STATUS)}, "Status after the step."),
            "acted": _uav_list({"type": "boolean"}, "Active during the step (StepResult.was_active)."),
            "proposed": _uav_list({"type": ["integer", "null"]},
                                  "Action given to the world (0 hover, 1 +x, 2 +y, 3 -x, 4 -y, 5 land); null if not acting."),
            "applied": _uav_list({"type": ["integer", "null"]}, "Action after the safety controller; null if not acting."),
            "replaced": _uav_list({"type": "boolean"}, "The safety controller replaced the proposed action."),
            "terms": {"type": "object", "required": list(TERMS),
                      "description": "Reward terms of Eq. 14 per UAV; the reward is their sum in the order "
                                     + ", ".join(TERMS) + ".",
                      "properties": {k: _uav_list({"type": "number"}, f"Reward term {k}.") for k in TERMS}},
            "revealed": _int_list("Flat indices y*M + x of the cells first explored in this step, ascending."),
        },
    },
    TOPIC_SUMMARY: {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": SCHEMA_NAMES[TOPIC_SUMMARY],
        "description": "Once per episode, at its end: the episode metrics (benchmark.env.metrics).",
        "type": "object",
        "required": ["episode_id", "env", "t", "metrics"],
        "properties": {
            **_COMMON,
            "t": {"type": "integer", "description": "Steps the episode lasted."},
            "metrics": {"type": "object", "additionalProperties": {"type": ["number", "null"]},
                        "description": "Metric name -> value; null stands for NaN (e.g. energy_left_at_landing "
                                       "when no UAV returned)."},
        },
    },
}


# ------------------------------------------------------------------------------------------ helpers
def _dumps(obj) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def to_json(value):
    """`value` as plain JSON data: dataclasses, numpy values and arrays, tuples, paths; NaN/inf -> None."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_json(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): to_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_json(value.tolist())
    if isinstance(value, np.generic):
        return to_json(value.item())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"recording metadata: {type(value).__name__} value {value!r} is not JSON-able")


def encode_mask(mask: np.ndarray) -> str:
    """One [M, M] bool mask as MASK_ENCODING."""
    return base64.b64encode(np.packbits(np.asarray(mask, dtype=bool).ravel()).tobytes()).decode()


def _encode_masks(masks: np.ndarray) -> list[str]:
    """[k, M, M] bool -> k MASK_ENCODING strings."""
    packed = np.packbits(masks.reshape(masks.shape[0], -1), axis=1)
    return [base64.b64encode(row.tobytes()).decode() for row in packed]


def decode_mask(text: str, size: int) -> np.ndarray:
    """A MASK_ENCODING string -> [M, M] bool."""
    bits = np.unpackbits(np.frombuffer(base64.b64decode(text), dtype=np.uint8), count=size * size)
    return bits.reshape(size, size).astype(bool)


# Per-UAV lists of up to 6 entries, as JSON text, looked up by their packed value (see Recorder.step).
_POW2 = 2 ** np.arange(6)
_POW3 = 3 ** np.arange(6)


def _table(base: int, names) -> np.ndarray:
    """[7, base**6] object: entry [n, key] is the JSON list of the n base-`base` digits of key (low first)."""
    out = np.empty((7, base ** 6), dtype=object)
    keys = np.arange(base ** 6)
    digits = (keys[:, None] // base ** np.arange(6)) % base
    for n in range(7):
        for key in range(base ** n):
            out[n, key] = "[" + ",".join(names[d] for d in digits[key, :n]) + "]"
    return out


_STATUS_JSON = _table(3, [json.dumps(v) for v in STATUS])
_FLAGS_JSON = _table(2, ["false", "true"])
_ACTION_JSON: dict = {}   # (n, packed actions) -> JSON text, filled on first use
_ACTION_NAMES = ["null", "0", "1", "2", "3", "4", "5"]


def _actions_json(actions: np.ndarray, n: np.ndarray) -> list[str]:
    """[k, U] actions (-1 = did not act) -> k JSON lists of the first n[j] entries, null for -1."""
    keys = ((actions[:, :6] + 1) * 7 ** np.arange(actions.shape[1])).sum(axis=1).tolist()
    out = []
    for key, c in zip(keys, n.tolist()):
        key = key % 7 ** c
        text = _ACTION_JSON.get((c, key))
        if text is None:
            text = "[" + ",".join(_ACTION_NAMES[(key // 7 ** i) % 7] for i in range(c)) + "]"
            if len(_ACTION_JSON) < 200_000:
                _ACTION_JSON[(c, key)] = text
        out.append(text)
    return out


@lru_cache(maxsize=8)
def _cell_json(size: int) -> np.ndarray:
    """[M*M] object: "[x,y]" of the cell with flat index y*M + x."""
    y, x = np.divmod(np.arange(size * size), size)
    return np.array([f"[{a},{b}]" for a, b in zip(x.tolist(), y.tolist())], dtype=object)


def _dedup_text(keys: np.ndarray, build) -> list[str]:
    """keys [k, W] ints: rows with equal keys share one text, built once by build(first row index)."""
    if len(keys) == 1:
        return [build(0)]
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    texts = np.empty(len(first), dtype=object)
    texts[:] = [build(i) for i in first.tolist()]
    return texts[inverse.reshape(-1)].tolist()


def _as_envs(envs) -> np.ndarray:
    envs = np.asarray(envs)
    if envs.dtype == bool:
        envs = np.flatnonzero(envs)
    return envs.astype(np.int64).reshape(-1)


# ------------------------------------------------------------------------------------------ MCAP writer
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")        # opcode, record length, channel id, sequence, log time, publish time
_MESSAGE_INDEX_HEAD = struct.Struct("<BQHI")    # opcode, record length, channel id, byte length of the entries


class _ChunkedMcapWriter:
    """A lean chunked MCAP writer: the same file layout as mcap.writer.Writer (schemas and channels in the
    first chunk, a message index after every chunk, a summary section with schemas, channels, statistics
    and chunk indexes, summary offsets, footer with CRC), but a message costs one struct.pack and two
    bytearray appends instead of mcap's per-field record builder (~10 us). Every record except Message
    and MessageIndex is serialised by `mcap.records`.
    """

    def __init__(self, stream, *, compression: str, chunk_size: int, library: str, profile: str = ""):
        import zlib

        from mcap.data_stream import RecordBuilder
        from mcap.records import Header

        self._zlib = zlib
        if compression == "zstd":
            import zstandard
            self._compress = zstandard.compress
        elif compression == "lz4":
            import lz4.frame
            self._compress = lz4.frame.compress
        else:
            self._compress = None
        self._compression = "" if compression == "none" else compression
        self._f = stream
        self._chunk_size = chunk_size
        self._schemas, self._channels = [], []
        self._chunk_indexes = []
        self._counts: dict[int, int] = {}          # channel -> messages, in order of first message
        self._message_count = 0
        self._start_time, self._end_time = None, 0
        self._chunk_count = 0
        self._new_chunk()
        b = RecordBuilder()
        Header(profile=profile, library=library).write(b)
        self._f.write(_MCAP_MAGIC + b.end())

    def _new_chunk(self):
        self._buf = bytearray()
        self._index: dict[int, list] = {}
        self._chunk_messages = 0
        self._chunk_start, self._chunk_end = None, 0

    def _record_into_chunk(self, record) -> None:
        from mcap.data_stream import RecordBuilder
        b = RecordBuilder()
        record.write(b)
        self._buf += b.end()

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        from mcap.records import Schema
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._record_into_chunk(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int, metadata=None) -> int:
        from mcap.records import Channel
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata=dict(metadata or {}))
        self._channels.append(channel)
        self._record_into_chunk(channel)
        return channel.id

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0):
        buf = self._buf
        index = self._index.get(channel_id)
        if index is None:
            index = self._index[channel_id] = []
        index.append(log_time)
        index.append(len(buf))
        buf += _MESSAGE_HEAD.pack(5, 22 + len(data), channel_id, sequence, log_time, publish_time)
        buf += data
        self._counts[channel_id] = self._counts.get(channel_id, 0) + 1
        self._chunk_messages += 1
        if self._chunk_start is None or log_time < self._chunk_start:
            self._chunk_start = log_time
        if log_time > self._chunk_end:
            self._chunk_end = log_time
        if len(buf) > self._chunk_size:
            self._finish_chunk()

    def _finish_chunk(self):
        if self._chunk_messages == 0:
            return
        from mcap.data_stream import RecordBuilder
        from mcap.records import Chunk, ChunkIndex

        data = bytes(self._buf)
        packed = self._compress(data) if self._compress is not None else data
        b = RecordBuilder()
        Chunk(compression=self._compression, data=packed, message_start_time=self._chunk_start,
              message_end_time=self._chunk_end, uncompressed_crc=self._zlib.crc32(data),
              uncompressed_size=len(data)).write(b)
        chunk_record = b.end()
        chunk_start = self._f.tell()
        pos = chunk_start + len(chunk_record)
        index_start = pos
        offsets, parts = {}, [chunk_record]
        for channel_id, flat in self._index.items():
            entries = np.asarray(flat, dtype="<u8").tobytes()
            parts.append(_MESSAGE_INDEX_HEAD.pack(7, 6 + len(entries), channel_id, len(entries)) + entries)
            offsets[channel_id] = pos
            pos += len(parts[-1])
        self._f.write(b"".join(parts))
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=self._chunk_start, message_end_time=self._chunk_end, chunk_start_offset=chunk_start,
            chunk_length=len(chunk_record), message_index_offsets=offsets, message_index_length=pos - index_start,
            compression=self._compression, compressed_size=len(packed), uncompressed_size=len(data)))
        self._chunk_count += 1
        self._message_count += self._chunk_messages
        if self._start_time is None or self._chunk_start < self._start_time:
            self._start_time = self._chunk_start
        self._end_time = max(self._end_time, self._chunk_end)
        self._new_chunk()

    def flush(self):
        """Finish the chunk in progress (if it holds messages) and flush the stream to the OS."""
        self._finish_chunk()
        self._f.flush()

    def finish(self):
        """Finish the last chunk and write the data end, summary section, footer and closing magic."""
        from mcap.data_stream import RecordBuilder
        from mcap.opcode import Opcode
        from mcap.records import DataEnd, Footer, Statistics, SummaryOffset

        self._finish_chunk()
        b = RecordBuilder()
        DataEnd(0).write(b)
        self._f.write(b.end())
        summary_start = self._f.tell()
        groups = [(Opcode.SCHEMA, self._schemas), (Opcode.CHANNEL, self._channels),
                  (Opcode.STATISTICS, [Statistics(
                      attachment_count=0, channel_count=len(self._channels), channel_message_counts=dict(self._counts),
                      chunk_count=self._chunk_count, message_count=self._message_count,
                      message_end_time=self._end_time, message_start_time=self._start_time or 0, metadata_count=0,
                      schema_count=len(self._schemas))]),
                  (Opcode.CHUNK_INDEX, self._chunk_indexes), (Opcode.ATTACHMENT_INDEX, []),
                  (Opcode.METADATA_INDEX, [])]
        s = RecordBuilder()
        offsets = []
        for opcode, records in groups:
            start = s.count
            for record in records:
                record.write(s)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=s.count - start))
        summary_offset_start = summary_start + s.count
        for offset in offsets:
            offset.write(s)
        summary = s.end()
        crc = self._zlib.crc32(summary)
        crc = self._zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start), crc)
        self._f.write(summary)
        Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc).write(b)
        self._f.write(b.end() + _MCAP_MAGIC)
        self._f.flush()


def _make_writer(stream, compression: str, chunk_size: int, backend: str):
    try:
        import mcap  # noqa: F401
    except ImportError as err:  # pragma: no cover - mcap is a dependency of the suite
        raise ImportError("recording needs the `mcap` package (pip install mcap)") from err
    if backend == "fast":
        return _ChunkedMcapWriter(stream, compression=compression, chunk_size=chunk_size, library=HEADER_LIBRARY)
    from mcap.writer import CompressionType, Writer
    kind = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
    writer = Writer(stream, chunk_size=chunk_size, compression=kind)
    writer.start(profile="", library=HEADER_LIBRARY)
    return writer


# ------------------------------------------------------------------------------------------ writer
class Recorder:
    """Writes episodes to an MCAP file (docs/recording.md); a context manager.

    path: the .mcap file (overwritten). metadata: JSON-able run description (dataclasses such as
    WorldConfig are converted), stored in the /run message. compression: "zstd" (default), "lz4" or
    "none", per chunk. chunk_size: a chunk is also finished when it grows past this many bytes
    (uncompressed). fsync: also fsync at every episode end (survives power loss, not only a killed
    process; costs a disk sync per finished episode). writer: "fast" (default) or "mcap" (the
    reference mcap.writer.Writer; same bytes, slower), see WRITERS.

    Episode ids must be unique among the episodes in flight at one time (one seeded stream per file).
    """

    def __init__(self, path, metadata: dict | None = None, *, compression: str = "zstd",
                 chunk_size: int = 1 << 20, fsync: bool = False, writer: str = "fast"):
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression={compression!r} is not valid; allowed values: "
                             f"{', '.join(map(repr, COMPRESSIONS))}")
        if writer not in WRITERS:
            raise ValueError(f"writer={writer!r} is not valid; allowed values: {', '.join(map(repr, WRITERS))}")
        self.path = Path(path)
        self._run = {"tool": TOOL, "schema_version": SCHEMA_VERSION, "metadata": to_json(metadata or {})}
        self._file = open(self.path, "wb")
        self._fsync = fsync
        try:
            self._writer = _make_writer(self._file, compression, int(chunk_size), writer)
        except BaseException:
            self._file.close()
            raise
        self._channel = {}
        for topic in TOPICS:
            sid = self._writer.register_schema(SCHEMA_NAMES[topic], SCHEMA_ENCODING,
                                               json.dumps(SCHEMAS[topic], indent=1).encode())
            self._channel[topic] = self._writer.register_channel(topic, MESSAGE_ENCODING, sid)
        self._step_channel = self._channel[TOPIC_STEP]
        self._seq = dict.fromkeys(TOPICS, 0)
        self._open = np.full(0, -1, dtype=np.int64)   # per env slot: episode id in progress, -1 none
        self._num_uavs = np.zeros(0, dtype=np.int64)  # per env slot: launched UAVs of that episode
        self.closed = False
        self.episodes_written = 0
        self._send(TOPIC_RUN, 0, self._run)
        self._writer.flush()   # schemas, channels and /run reach the disk first: recover needs them

    # -- plumbing
    def _send(self, topic: str, when: int, message: dict) -> None:
        self._seq[topic] += 1
        self._writer.add_message(self._channel[topic], when, _dumps(message), when, self._seq[topic])

    def _grow(self, n: int) -> None:
        if n > len(self._open):
            self._open = np.concatenate([self._open, np.full(n - len(self._open), -1, dtype=np.int64)])
            self._num_uavs = np.concatenate([self._num_uavs, np.zeros(n - len(self._num_uavs), dtype=np.int64)])

    def _check_open(self):
        if self.closed:
            raise ValueError(f"recorder for {self.path} is closed")

    # -- hooks
    def begin(self, state, envs) -> None:
        """Episodes start in environments `envs` of `state` (freshly reset): one /episode/map each."""
        self._check_open()
        envs = _as_envs(envs)
        if len(envs) == 0:
            return
        self._grow(int(envs.max()) + 1)
        busy = self._open[envs] >= 0
        if busy.any():
            e = int(envs[busy][0])
            raise ValueError(f"begin: env {e} still has episode {int(self._open[e])} in progress; call end() first")
        ids = state.episode_id[envs]
        if (ids < 0).any() or (ids > MAX_EPISODE_ID).any():
            raise ValueError(f"begin: episode ids must be in 0..{MAX_EPISODE_ID}; got {ids.tolist()}")
        if (state.t[envs] != 0).any():
            raise ValueError(f"begin: envs {envs[state.t[envs] != 0].tolist()} are not at t = 0 (call begin right "
                             f"after reset)")
        m = state.size
        present = state.present[envs]
        n = present.sum(axis=1)
        if (present != (np.arange(present.shape[1]) < n[:, None])).any():
            raise ValueError("begin: launched UAVs must hold the first slots of each env (as reset gives them)")
        masks = {name: _encode_masks(getattr(state, name)[envs])
                 for name in ("obstacles", "landing", "explorable", "explored")}
        position = state.position[envs].tolist()
        energy = state.energy[envs].tolist()
        for j, e in enumerate(envs.tolist()):
            k = int(n[j])
            msg = {"episode_id": int(ids[j]), "env": e, "size": m, "num_uavs": k, "mask_encoding": MASK_ENCODING,
                   **{name: masks[name][j] for name in masks},
                   "position": position[j][:k], "energy": energy[j][:k]}
            self._send(TOPIC_MAP, log_time(ids[j], 0), msg)
        self._open[envs] = ids
        self._num_uavs[envs] = n

    def step(self, prev_state, new_state, result, envs, finished=None) -> None:
        """One /episode/step per env of `envs` (those running during the step).

        prev_state: the state given to `core.step`; new_state, result: what it returned. Newly
        revealed cells = new_state.explored & ~prev_state.explored. With VectorEnv's auto-reset,
        new_state already holds the next episodes of the finished envs: pass its `Finished` as
        `finished` and its final states are used for those envs.
        """
        if finished is not None and len(finished.envs):
            from .env.state import put_states
            new_state = put_states(new_state, np.asarray(finished.envs), finished.state)
        self._check_open()
        envs = _as_envs(envs)
        k = len(envs)
        if k == 0:
            return
        if int(envs.max()) >= len(self._open):
            raise ValueError(f"step: env {int(envs.max())} has no episode in progress; call begin() first")
        ids = prev_state.episode_id[envs]
        if (self._open[envs] != ids).any():
            bad = int(envs[self._open[envs] != ids][0])
            raise ValueError(f"step: env {bad} holds episode {int(prev_state.episode_id[bad])}, but the recorder "
                             f"has {int(self._open[bad])} in progress there (-1: none); call begin()/end()")
        if (new_state.episode_id[envs] != ids).any():
            raise ValueError("step: new_state holds other episodes than prev_state in some of envs (auto-reset "
                             "before recording?); pass the state that core.step returned, or VectorEnv's "
                             "Finished as finished=")
        acted = result.was_active[envs]
        if not acted.any(axis=1).all():
            bad = int(envs[~acted.any(axis=1)][0])
            raise ValueError(f"step: env {bad} was not running during the step (no UAV active)")
        if not np.isfinite(result.reward[envs]).all():
            raise ValueError("step: non-finite reward terms cannot be recorded as JSON")
        m = new_state.size
        t = new_state.t[envs]
        if int(t.max()) > MAX_STEPS:
            raise ValueError(f"step: t={int(t.max())} exceeds the {MAX_STEPS} steps an episode may record")
        # Everything is extracted for all k envs at once; the per-env loop only formats text.
        # Small per-UAV lists (status, flags, actions) come from tables keyed by their packed value.
        n = self._num_uavs[envs]
        code = new_state.crashed[envs] * 2 + new_state.returned[envs]
        u = code.shape[1]
        status = _STATUS_JSON[n, (code * _POW3[:u]).sum(axis=1)].tolist()
        flags = _FLAGS_JSON[n, (acted * _POW2[:u]).sum(axis=1)].tolist()
        replaced = _FLAGS_JSON[n, (result.replaced[envs] * _POW2[:u]).sum(axis=1)].tolist()
        proposed = _actions_json(np.where(acted, result.proposed[envs], -1), n)
        applied = _actions_json(np.where(acted, result.applied[envs], -1), n)
        cells_xy = new_state.position[envs, :, 1] * m + new_state.position[envs, :, 0]
        position = _cell_json(m)[cells_xy].tolist()
        energy = new_state.energy[envs].tolist()
        stacked = np.stack([result.terms[name][envs] for name in TERMS], axis=1)       # [k, 4, U]
        rows_t = stacked.tolist()
        n_l = n.tolist()

        def terms_text(j):
            c = n_l[j]
            ex, sa, fa, co = (row[:c] for row in rows_t[j])
            return f'{{"explore":{ex},"safety":{sa},"landing_failure":{fa},"energy":{co}}}'

        keys = np.concatenate([n[:, None], np.ascontiguousarray(stacked).view(np.int64).reshape(k, -1)], axis=1)
        terms = _dedup_text(keys, terms_text)
        diff = (new_state.explored[envs] & ~prev_state.explored[envs]).reshape(k, m * m)
        rows, cells = np.nonzero(diff)
        bounds = np.searchsorted(rows, np.arange(k + 1)).tolist()
        cells = cells.tolist()
        times = ((ids + 1) * EPISODE_NS + t * STEP_NS).tolist()
        t, ids = t.tolist(), ids.tolist()
        add, channel, seq = self._writer.add_message, self._step_channel, self._seq[TOPIC_STEP]
        for j, e in enumerate(envs.tolist()):
            c = n_l[j]
            text = (f'{{"episode_id":{ids[j]},"env":{e},"t":{t[j]},"position":[{",".join(position[j][:c])}],'
                    f'"energy":{energy[j][:c]},"status":{status[j]},"acted":{flags[j]},"proposed":{proposed[j]},'
                    f'"applied":{applied[j]},"replaced":{replaced[j]},"terms":{terms[j]},'
                    f'"revealed":{cells[bounds[j]:bounds[j + 1]]}}}')
            seq += 1
            add(channel, times[j], text.replace(" ", "").encode(), times[j], seq)
        self._seq[TOPIC_STEP] = seq

    def end(self, final_state, envs, metrics: dict | None = None) -> None:
        """Episodes in `envs` ended: one /episode/summary each, then the chunk is finished and flushed.

        final_state: the state after the last step, either the whole batch (rows `envs`) or the
        sub-batch of the finished envs in the order of `envs` (like `Finished.state`): a state with
        exactly len(envs) rows is read as the latter. metrics: name -> array over `envs`; None
        computes `benchmark.env.metrics.episode_metrics`.
        """
        self._check_open()
        envs = _as_envs(envs)
        k = len(envs)
        if k == 0:
            return
        rows = np.arange(k) if final_state.num_envs == k else envs
        ids = final_state.episode_id[rows]
        if int(envs.max()) >= len(self._open) or (self._open[envs] != ids).any():
            raise ValueError(f"end: episodes {ids.tolist()} of envs {envs.tolist()} are not all in progress "
                             f"(recorder has {self._open[envs[envs < len(self._open)]].tolist()}); call begin() first")
        if metrics is None:
            from .env.metrics import episode_metrics
            metrics = episode_metrics(final_state.take(rows))
        values = {}
        for name, v in metrics.items():
            arr = np.asarray(v)
            if arr.shape != (k,):
                raise ValueError(f"end: metric {name!r} has shape {arr.shape}; expected ({k},), one value per env")
            values[name] = to_json(arr.tolist())
        t = final_state.t[rows].tolist()
        for j, e in enumerate(envs.tolist()):
            msg = {"episode_id": int(ids[j]), "env": e, "t": t[j],
                   "metrics": {name: values[name][j] for name in values}}
            self._send(TOPIC_SUMMARY, log_time(ids[j], t[j], 1), msg)
        self._open[envs] = -1
        self.episodes_written += k
        self.flush()

    def flush(self) -> None:
        """Finish the chunk in progress and hand everything to the OS (fsync too if asked)."""
        self._check_open()
        self._writer.flush()
        if self._fsync:
            os.fsync(self._file.fileno())

    def close(self) -> None:
        """Write the summary section and close. Episodes still in progress stay incomplete in the file."""
        if self.closed:
            return
        self.closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ------------------------------------------------------------------------------------------ scanning
@dataclass
class _Scan:
    """What streaming through an MCAP file found; filled in while `_records` runs."""

    path: Path
    library: str = ""
    profile: str = ""
    schemas: dict = field(default_factory=dict)    # id -> mcap Schema
    channels: dict = field(default_factory=dict)   # id -> mcap Channel
    compression: str = ""                          # of the first chunk
    complete: bool = False                         # the data section ended (DataEnd or Footer seen)
    error: str | None = None                       # why reading stopped early
    offset: int = 0                                # byte offset of the break (or of the data end)


def _records(scan: _Scan):
    """Yield the Message records of scan.path in file order, one chunk at a time, recording schemas
    and channels in `scan`; stop at the first record that is cut off or does not parse (scan.error).

    Raises ValueError at once when the file is not an MCAP file at all.
    """
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Chunk, Header, Message, Schema
    from mcap.stream_reader import breakup_chunk

    with open(scan.path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if f.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
            raise ValueError(f"{scan.path} is not an MCAP file (it does not start with the MCAP magic bytes)")
        pos = len(_MCAP_MAGIC)
        while True:
            scan.offset = pos
            head = f.read(9)
            if len(head) < 9:
                scan.error = "the file ends before its data section does" if not head else "a record header is cut off"
                return
            opcode, length = struct.unpack("<BQ", head)
            if length > size - pos - 9:
                scan.error = f"a record (opcode {opcode}) of {length} bytes is cut off"
                return
            body = f.read(length)
            try:
                stream = ReadDataStream(io.BytesIO(body))
                if opcode == _OP_CHUNK:
                    chunk = Chunk.read(stream)
                    records = breakup_chunk(chunk, validate_crc=True)
                    scan.compression = scan.compression or chunk.compression
                elif opcode == _OP_HEADER:
                    header = Header.read(stream)
                    scan.library, scan.profile = header.library, header.profile
                    records = []
                elif opcode == _OP_SCHEMA:
                    records = [Schema.read(stream)]
                elif opcode == _OP_CHANNEL:
                    records = [Channel.read(stream)]
                elif opcode == _OP_MESSAGE:
                    records = [Message.read(stream, length)]
                elif opcode in (_OP_DATA_END, _OP_FOOTER):
                    scan.complete = True
                    return
                else:
                    records = []
            except Exception as err:  # noqa: BLE001 - any record that does not parse is the break
                scan.error = f"a record (opcode {opcode}) does not parse: {type(err).__name__}: {err}"
                return
            pos += 9 + length
            for r in records:
                if isinstance(r, Message):
                    yield r
                elif isinstance(r, Schema):
                    scan.schemas[r.id] = r
                elif isinstance(r, Channel):
                    scan.channels[r.id] = r


def _topic_messages(scan: _Scan):
    """Yield (topic, Message) of the file's uavbench channels; the channels are validated before the
    first message (they precede it in the file) or, in a file without messages, at its end."""
    topics = None
    for msg in _records(scan):
        if topics is None:
            topics = _validate(scan)
        topic = topics.get(msg.channel_id)
        if topic in TOPICS:
            yield topic, msg
    if topics is None and (scan.complete or scan.channels):
        _validate(scan)


def _validate(scan: _Scan) -> dict:
    """Check the schemas and channels are this tool's at this version; returns channel id -> topic."""
    path = scan.path
    by_topic = {c.topic: c for c in scan.channels.values()}
    run = by_topic.get(TOPIC_RUN)
    run_schema = scan.schemas.get(run.schema_id) if run is not None else None
    if run_schema is None or not run_schema.name.startswith(f"{TOOL}."):
        topics = sorted(by_topic) or "none"
        raise ValueError(f"{path} is an MCAP file but not a {TOOL} recording: no {TOPIC_RUN} channel with a "
                         f"{TOOL}.* schema (topics: {topics}; writer: {scan.library!r})")
    for topic in TOPICS:
        channel = by_topic.get(topic)
        schema = scan.schemas.get(channel.schema_id) if channel is not None else None
        name = schema.name if schema is not None else None
        if name != SCHEMA_NAMES[topic]:
            if name is not None and name.split("/")[0] == SCHEMA_NAMES[topic].split("/")[0]:
                raise ValueError(f"{path}: schema version mismatch on {topic}: the file has {name!r}, this "
                                 f"reader reads {SCHEMA_NAMES[topic]!r} (schema version {SCHEMA_VERSION})")
            if channel is None:
                raise ValueError(f"{path}: {TOOL} recording without a {topic} channel (before its first message)")
            raise ValueError(f"{path}: channel {topic} has schema {name!r}; expected {SCHEMA_NAMES[topic]!r}")
        if schema.encoding != SCHEMA_ENCODING or channel.message_encoding != MESSAGE_ENCODING:
            raise ValueError(f"{path}: channel {topic} uses schema encoding {schema.encoding!r} / message encoding "
                             f"{channel.message_encoding!r}; expected {SCHEMA_ENCODING!r} / {MESSAGE_ENCODING!r}")
    return {c.id: c.topic for c in scan.channels.values()}


def _check_run(run: dict, path) -> None:
    if run.get("tool") != TOOL:
        raise ValueError(f"{path}: {TOPIC_RUN} names tool {run.get('tool')!r}; expected {TOOL!r}")
    if run.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(f"{path}: schema version mismatch: the file has schema_version "
                         f"{run.get('schema_version')!r}, this reader reads {SCHEMA_VERSION}")


# ------------------------------------------------------------------------------------------ reader
@dataclass
class Episode:
    """One recorded episode: its map (after reset), its steps in order, its summary (None if cut off)."""

    episode_id: int
    env: int
    size: int
    num_uavs: int
    obstacles: np.ndarray     # [M, M] bool
    landing: np.ndarray       # [M, M] bool
    explorable: np.ndarray    # [M, M] bool
    explored: np.ndarray      # [M, M] bool, after the reset scan
    start: dict               # the /episode/map message's "position" and "energy" (t = 0)
    steps: list               # /episode/step messages (dicts), t = 1, 2, ...
    summary: dict | None      # the /episode/summary message, or None
    run: dict                 # the file's /run message

    @property
    def complete(self) -> bool:
        return self.summary is not None

    @property
    def metrics(self) -> dict:
        """The summary metrics, null read back as NaN."""
        if self.summary is None:
            return {}
        return {k: (math.nan if v is None else v) for k, v in self.summary["metrics"].items()}

    @property
    def times(self) -> np.ndarray:
        """[T+1] t of the reset and of every step."""
        return np.array([0] + [s["t"] for s in self.steps], dtype=np.int64)

    def positions(self) -> np.ndarray:
        """[T+1, n, 2] (x, y) of every UAV at t = 0..T."""
        return np.array([self.start["position"]] + [s["position"] for s in self.steps],
                        dtype=np.int64).reshape(-1, self.num_uavs, 2)

    def energies(self) -> np.ndarray:
        """[T+1, n] remaining energy at t = 0..T."""
        return np.array([self.start["energy"]] + [s["energy"] for s in self.steps],
                        dtype=np.int64).reshape(-1, self.num_uavs)

    def statuses(self) -> list:
        """[T+1] lists of the UAVs' status strings."""
        return [["active"] * self.num_uavs] + [s["status"] for s in self.steps]

    def explored_maps(self):
        """Yield the joint explored map [M, M] bool at t = 0..T (one array, updated in place)."""
        flat = self.explored.ravel().copy()
        yield flat.reshape(self.size, self.size)
        for s in self.steps:
            flat[s["revealed"]] = True
            yield flat.reshape(self.size, self.size)


def _decode(topic: str, msg, path) -> dict:
    try:
        return json.loads(msg.data)
    except ValueError as err:
        raise ValueError(f"{path}: a {topic} message is not valid JSON ({err})") from None


def iter_episodes(path, *, complete_only: bool = True):
    """Yield the episodes of a recording as their summaries arrive (memory: the episodes in flight);
    with complete_only=False, the episodes without a summary follow at the end.

    Raises ValueError naming the problem for a file that is not MCAP, was written by another tool or
    uses another schema version (before the first episode), or is truncated (after the episodes
    before the break: `recover` turns it into a valid file).
    """
    scan = _Scan(Path(path))
    run = None
    active: dict[int, Episode] = {}
    started: list[Episode] = []
    for topic, msg in _topic_messages(scan):
        data = _decode(topic, msg, path)
        if topic == TOPIC_RUN:
            _check_run(data, path)
            run = data
            continue
        if run is None:
            raise ValueError(f"{path}: a {topic} message before the {TOPIC_RUN} message")
        try:
            eid = data["episode_id"]
            if topic == TOPIC_MAP:
                if eid in active:
                    raise ValueError(f"{path}: episode {eid} starts twice without a summary in between")
                m = data["size"]
                ep = Episode(episode_id=eid, env=data["env"], size=m, num_uavs=data["num_uavs"],
                             obstacles=decode_mask(data["obstacles"], m), landing=decode_mask(data["landing"], m),
                             explorable=decode_mask(data["explorable"], m),
                             explored=decode_mask(data["explored"], m),
                             start={"position": data["position"], "energy": data["energy"]},
                             steps=[], summary=None, run=run)
                active[eid] = ep
                if not complete_only:
                    started.append(ep)
            elif topic == TOPIC_STEP:
                if eid not in active:
                    raise ValueError(f"{path}: step t={data.get('t')} of episode {eid}, which has no map message")
                active[eid].steps.append(data)
            else:
                if eid not in active:
                    raise ValueError(f"{path}: summary of episode {eid}, which has no map message")
                ep = active.pop(eid)
                ep.summary = data
                yield ep
        except KeyError as err:
            raise ValueError(f"{path}: a {topic} message lacks the field {err}") from None
    if not scan.complete:
        raise ValueError(f"{path} is truncated or corrupt at byte {scan.offset} ({scan.error}); "
                         f"`python -m benchmark recover BROKEN FIXED` salvages its complete episodes")
    if run is None:
        raise ValueError(f"{path}: no {TOPIC_RUN} message")
    if not complete_only:
        yield from (ep for ep in started if ep.summary is None)


def read_episodes(path, *, complete_only: bool = True) -> list[Episode]:
    """The episodes of a recording, in the order they ended (then, with complete_only=False, the
    episodes without a summary, in the order they started).

    Raises ValueError naming the problem for a file that is not MCAP, is truncated (use `recover`),
    was written by another tool, or uses another schema version. For long evaluations,
    `iter_episodes` streams instead of holding every episode.
    """
    return list(iter_episodes(path, complete_only=complete_only))


def read_run(path) -> dict:
    """The /run message of a recording (the file is validated up to it; nothing after it is read)."""
    scan = _Scan(Path(path))
    for topic, msg in _topic_messages(scan):
        if topic == TOPIC_RUN:
            run = _decode(topic, msg, path)
            _check_run(run, path)
            return run
    raise ValueError(f"{path}: no {TOPIC_RUN} message" + ("" if scan.complete else f" ({scan.error})"))


def reconstruct_metrics(episode: Episode) -> dict:
    """The episode metrics of benchmark.env.metrics recomputed from the recording alone.

    Equal (floats bit for bit) to `episode_metrics` of the final state, so to the summary.
    """
    n = episode.num_uavs
    explored = episode.explored.ravel().copy()
    penalty = [0.0] * n
    interventions = 0
    for s in episode.steps:
        explored[s["revealed"]] = True
        interventions += sum(s["replaced"])
        for i, p in enumerate(s["terms"]["landing_failure"]):
            penalty[i] += p
    explorable = episode.explorable.ravel()
    final = episode.steps[-1] if episode.steps else {"status": ["active"] * n, "t": 0, **episode.start}
    status = final["status"]
    returned = [i for i in range(n) if status[i] == "returned"]
    left = sum(final["energy"][i] for i in returned)
    total_penalty = 0.0
    for p in penalty:   # the core sums the slots in order, starting from 0.0
        total_penalty += p
    return {
        "exploration_rate": int((explored & explorable).sum()) / max(int(explorable.sum()), 1),
        "coverage_all": int(explored.sum()) / episode.size ** 2,
        "returned": len(returned),
        "launched": n,
        "crashed": sum(1 for v in status if v == "crashed"),
        "steps": final["t"],
        "safety_interventions": interventions,
        "energy_left_at_landing": left / len(returned) if returned else math.nan,
        "penalty_paid": total_penalty,
    }


# ------------------------------------------------------------------------------------------ recovery
def recover(broken_path, fixed_path, *, keep_partial: bool = False) -> int:
    """Salvage a truncated recording (e.g. of a killed evaluation) into a valid MCAP file.

    Streams the chunks of `broken_path` up to the first record that is cut off or fails its CRC and
    writes `fixed_path` with the same header, schemas and channels, the /run message and every
    complete episode (map, all steps, summary), each episode's messages together in the order they
    were written (log times unchanged). Episodes cut off by the break are dropped, unless
    keep_partial=True: then every message before the break is kept, in file order. Memory: the
    messages of the episodes in flight. Returns the number of complete episodes salvaged.
    """
    scan = _Scan(Path(broken_path))
    writer = f = None
    pending: dict[int, list] = {}
    complete = 0
    channel_ids = {}
    try:
        for topic, msg in _topic_messages(scan):
            if writer is None:   # schemas and channels are known by the first message
                f = open(fixed_path, "wb")
                writer = _ChunkedMcapWriter(f, compression=scan.compression or "none", chunk_size=1 << 20,
                                            library=scan.library, profile=scan.profile)
                schema_ids = {sid: writer.register_schema(s.name, s.encoding, s.data)
                              for sid, s in scan.schemas.items()}
                channel_ids = {cid: writer.register_channel(c.topic, c.message_encoding,
                                                            schema_ids.get(c.schema_id, 0), c.metadata)
                               for cid, c in scan.channels.items()}
            if topic == TOPIC_RUN or keep_partial:
                held = [msg]
                if topic == TOPIC_SUMMARY:
                    complete += 1
            else:
                eid = json.loads(msg.data)["episode_id"]
                if topic == TOPIC_MAP:
                    pending[eid] = [msg]
                    held = []
                elif eid in pending:
                    pending[eid].append(msg)
                    held = pending.pop(eid) if topic == TOPIC_SUMMARY else []
                    complete += topic == TOPIC_SUMMARY
                else:
                    held = []
            for m in held:
                writer.add_message(channel_ids[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
        if writer is None:
            raise ValueError(f"{broken_path}: nothing to salvage, the file breaks at byte {scan.offset} before "
                             f"its first message ({scan.error})")
        writer.finish()
    finally:
        if f is not None:
            f.close()
    return complete


# ------------------------------------------------------------------------------------------ Rerun
CELL_CLASSES = (
    # (class id, label, RGB) of the grid's segmentation image; colours as benchmark.env.render.
    (0, "unexplored", (64, 64, 64)),
    (1, "explored", (235, 235, 235)),
    (2, "obstacle (known)", (150, 150, 150)),
    (3, "landing zone", (128, 48, 160)),
    (4, "obstacle (not yet seen)", (90, 60, 50)),
)
UAV_COLORS = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (23, 190, 207))
"""One colour per UAV slot (points, trajectories and energy plots)."""
VIEWER_BIND = "127.0.0.1"


def cell_classes(obstacles, landing, explored) -> np.ndarray:
    """[M, M] uint8 class ids of CELL_CLASSES."""
    out = np.where(explored, np.where(obstacles, 2, 1), np.where(obstacles, 4, 0)).astype(np.uint8)
    out[landing] = 3
    return out


def viewer_command(port: int = 9876, executable: str | None = None) -> list[str]:
    """The command that starts a native Rerun Viewer whose gRPC server listens on 127.0.0.1 only.

    rr.spawn() has no bind option and the viewer binds 0.0.0.0 by default, so the viewer is started
    with the CLI's `--bind 127.0.0.1` and the SDK connects to it with connect_grpc.
    """
    exe = executable or shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    return [exe, "--bind", VIEWER_BIND, "--port", str(int(port)), "--expect-data-soon"]


def _spawn_viewer(port: int, timeout: float = 20.0) -> subprocess.Popen:
    env = {**os.environ, "RERUN_APP_ONLY": "true"}
    proc = subprocess.Popen(viewer_command(port), env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the Rerun Viewer exited at start (code {proc.returncode}); is port {port} taken?")
        try:
            with socket.create_connection((VIEWER_BIND, port), timeout=0.5):
                return proc
        except OSError:
            time.sleep(0.1)
    raise RuntimeError(f"the Rerun Viewer did not listen on {VIEWER_BIND}:{port} within {timeout} s")


def select_episode(episodes: list[Episode], episode: int | None) -> Episode:
    if not episodes:
        raise ValueError("the recording holds no complete episode")
    if episode is None:
        return episodes[0]
    for ep in episodes:
        if ep.episode_id == episode:
            return ep
    raise ValueError(f"episode {episode} is not in the recording; episode ids: {[e.episode_id for e in episodes]}")


def replay(mcap_path, episode: int | None = None, rrd=None, spawn: bool = False, *, port: int = 9876) -> Episode:
    """Convert one recorded episode (by episode id; None = the first complete one) into a Rerun recording
    on the `step` sequence timeline; save it to `rrd` and/or stream it to a viewer spawned on
    127.0.0.1:`port`. Returns the episode replayed.

    Entities: world/grid (segmentation image, classes CELL_CLASSES with a static annotation context
    on `world`), world/uavs (labelled points, one colour per UAV), world/trajectories (line strips of
    the paths so far), events (text log of landings and crashes), plots/energy/uav<i> and
    plots/exploration/{exploration_rate,coverage_all} (scalar series).
    """
    if rrd is None and not spawn:
        raise ValueError("replay needs an output: rrd=PATH and/or spawn=True")
    ep = select_episode(read_episodes(mcap_path), episode)
    try:
        import rerun as rr
        import rerun.blueprint as rrb
    except ImportError as err:  # pragma: no cover - rerun-sdk is a dependency of the suite
        raise ImportError("replay needs the `rerun-sdk` package (pip install rerun-sdk)") from err

    rec = rr.RecordingStream("uavbench_replay", recording_id=f"{Path(mcap_path).stem}-episode-{ep.episode_id}")
    sinks = []
    if rrd is not None:
        sinks.append(rr.FileSink(str(rrd)))
    if spawn:
        _spawn_viewer(port)
        sinks.append(rr.GrpcSink(f"rerun+http://{VIEWER_BIND}:{port}/proxy"))
    n = ep.num_uavs
    blueprint = rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial2DView(origin="world", name="map"), rrb.TextLogView(origin="events", name="events"),
                         row_shares=[4, 1]),
            rrb.Vertical(rrb.TimeSeriesView(origin="plots/energy", name="energy"),
                         rrb.TimeSeriesView(origin="plots/exploration", name="exploration")),
            column_shares=[3, 2]),
        collapse_panels=False)
    rec.set_sinks(*sinks, default_blueprint=blueprint)

    rec.send_recording_name(f"episode {ep.episode_id} ({n} UAVs)")
    rec.log("world", rr.AnnotationContext([rr.AnnotationInfo(id=i, label=label, color=rgb)
                                           for i, label, rgb in CELL_CLASSES]), static=True)
    rec.log("run", rr.TextDocument("```json\n" + json.dumps(ep.run, indent=1) + "\n```",
                                   media_type=rr.MediaType.MARKDOWN), static=True)
    colors = [UAV_COLORS[i % len(UAV_COLORS)] for i in range(n)]
    for i in range(n):
        rec.log(f"plots/energy/uav{i}", rr.SeriesLines(colors=[colors[i]], names=[f"UAV {i}"]), static=True)
    rec.log("plots/exploration/exploration_rate", rr.SeriesLines(colors=[(20, 20, 20)], names=["exploration rate"]),
            static=True)
    rec.log("plots/exploration/coverage_all", rr.SeriesLines(colors=[(150, 150, 150)], names=["coverage (all)"]),
            static=True)

    times = ep.times
    positions = ep.positions()
    energies = ep.energies()
    statuses = ep.statuses()
    explorable = ep.explorable
    n_explorable = max(int(explorable.sum()), 1)
    rate, coverage = [], []
    for j, explored in enumerate(ep.explored_maps()):
        t = int(times[j])
        rec.set_time("step", sequence=t)
        rec.log("world/grid", rr.SegmentationImage(cell_classes(ep.obstacles, ep.landing, explored)))
        centres = positions[j] + 0.5
        labels = [f"UAV {i} {statuses[j][i]} E={int(energies[j, i])}" for i in range(n)]
        rec.log("world/uavs", rr.Points2D(centres, colors=colors, radii=0.4, labels=labels, show_labels=True,
                                          draw_order=30.0))
        rec.log("world/trajectories", rr.LineStrips2D([positions[:j + 1, i] + 0.5 for i in range(n)], colors=colors,
                                                      radii=0.08, draw_order=20.0))
        if j > 0:
            before = statuses[j - 1]
            for i in range(n):
                if statuses[j][i] != before[i]:
                    x, y = positions[j, i].tolist()
                    rec.log("events", rr.TextLog(f"UAV {i} {statuses[j][i]} at ({x}, {y}) with energy "
                                                 f"{int(energies[j, i])}",
                                                 level="WARN" if statuses[j][i] == "crashed" else "INFO"))
        rate.append(int((explored & explorable).sum()) / n_explorable)
        coverage.append(int(explored.sum()) / ep.size ** 2)
    steps = rr.TimeColumn("step", sequence=times)
    for i in range(n):
        rec.send_columns(f"plots/energy/uav{i}", indexes=[steps], columns=rr.Scalars.columns(scalars=energies[:, i]))
    rec.send_columns("plots/exploration/exploration_rate", indexes=[steps],
                     columns=rr.Scalars.columns(scalars=np.asarray(rate)))
    rec.send_columns("plots/exploration/coverage_all", indexes=[steps],
                     columns=rr.Scalars.columns(scalars=np.asarray(coverage)))
    rec.flush()
    rec.disconnect()   # finalises the .rrd (footer) and ends the gRPC stream; a spawned viewer stays open
    return ep


# ------------------------------------------------------------------------------------------ CLI
def main_replay(argv=None) -> int:
    """`python -m benchmark replay FILE.mcap [--episode K] [--rrd OUT.rrd] [--spawn] [--port P]`."""
    p = argparse.ArgumentParser(prog="python -m benchmark replay",
                                description="Convert one recorded episode of an MCAP file to a Rerun recording.")
    p.add_argument("mcap", help="recording written by benchmark.recording.Recorder")
    p.add_argument("--episode", type=int, default=None, help="episode id to replay (default: the first complete one)")
    p.add_argument("--rrd", default=None, help="save the Rerun recording to this .rrd file")
    p.add_argument("--spawn", action="store_true",
                   help=f"open a Rerun Viewer (its server bound to {VIEWER_BIND}) and stream the episode to it")
    p.add_argument("--port", type=int, default=9876, help="port of the spawned viewer (default 9876)")
    args = p.parse_args(argv)
    if args.rrd is None and not args.spawn:
        p.error("give --rrd OUT.rrd and/or --spawn")
    try:
        ep = replay(args.mcap, args.episode, rrd=args.rrd, spawn=args.spawn, port=args.port)
    except (ValueError, OSError, RuntimeError) as err:
        print(f"replay: {err}", file=sys.stderr)
        return 1
    where = [f"saved {args.rrd}"] if args.rrd else []
    where += [f"streamed to the viewer on {VIEWER_BIND}:{args.port}"] if args.spawn else []
    print(f"episode {ep.episode_id}: {len(ep.steps)} steps, {ep.num_uavs} UAVs; {' and '.join(where)}")
    return 0


def main_recover(argv=None) -> int:
    """`python -m benchmark recover BROKEN.mcap FIXED.mcap [--keep-partial]`."""
    p = argparse.ArgumentParser(prog="python -m benchmark recover",
                                description="Salvage the complete episodes of a truncated MCAP recording.")
    p.add_argument("broken", help="truncated recording (e.g. of a killed evaluation)")
    p.add_argument("fixed", help="where to write the valid MCAP file")
    p.add_argument("--keep-partial", action="store_true", help="also keep the messages of episodes cut off by the break")
    args = p.parse_args(argv)
    if Path(args.broken).resolve() == Path(args.fixed).resolve():
        p.error("FIXED must be another file than BROKEN")
    try:
        n = recover(args.broken, args.fixed, keep_partial=args.keep_partial)
    except (ValueError, OSError) as err:
        print(f"recover: {err}", file=sys.stderr)
        return 1
    print(f"{n} complete episodes salvaged into {args.fixed}")
    return 0
