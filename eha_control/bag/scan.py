"""Reading bags of this contract leniently, and repairing them after a crash.

Pure Python (rosbags + the standard library, no rclpy), so ``eha bag`` and ``eha report``
work on a machine without ROS.

* ``scan_mcap`` — reads an MCAP file record by record without its summary and stops at the
  first incomplete record: what a SIGKILL'd recorder left behind is readable up to there.
* ``repair`` — ``eha bag repair DIR``: rewrites the complete chunks of a bag whose recorder
  died into a fresh, fully indexed MCAP file with its summary and a new ``metadata.yaml``.
* ``open_messages`` — every message of a bag folder (or .mcap file) as ``(topic, msgtype,
  log_time_ns, raw_cdr)``: through rosbags' ``AnyReader`` when the bag is intact, by scanning
  when it is not (the report uses it, so a half-written bag never makes it crash).
"""

from __future__ import annotations

import shutil
import struct
import sys
import tempfile
from collections.abc import Collection, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from eha_control.bag.errors import BagError
from eha_control.bag.writer import BagWriter

__all__ = [
    'BagInfo',
    'bag_topics',
    'McapScan',
    'bag_info',
    'find_mcap',
    'main',
    'open_messages',
    'repair',
    'scan_mcap',
]

MAGIC = b'\x89MCAP0\r\n'
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 1, 2, 3, 4, 5, 6
_OP_DATA_END = 0x0F


# ----------------------------------------------------------------------------------- writing


# ----------------------------------------------------------------------------- lenient read


@dataclass
class McapScan:
    """What a record-by-record pass over an MCAP file found."""

    schemas: dict[int, tuple[str, str, str]] = field(default_factory=dict)  #: name, enc, data
    channels: dict[int, tuple[int, str, str, dict[str, str]]] = field(default_factory=dict)
    messages: int = 0
    chunks: int = 0
    valid_end: int = 0  #: offset just past the last complete record
    size: int = 0  #: file size
    complete: bool = False  #: DataEnd / Footer reached (the file was closed)
    error: str | None = None  #: why the pass stopped early
    not_mcap: bool = False  #: the file does not start as an MCAP file does (not a bag)


def _str(buf: memoryview, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from('<I', buf, pos)
    return bytes(buf[pos + 4:pos + 4 + n]).decode(), pos + 4 + n


def _map(buf: memoryview, pos: int) -> tuple[dict[str, str], int]:
    (n,) = struct.unpack_from('<I', buf, pos)
    end, pos, out = pos + 4 + n, pos + 4, {}
    while pos < end:
        k, pos = _str(buf, pos)
        v, pos = _str(buf, pos)
        out[k] = v
    return out, end


def _decompress(kind: str, data: bytes, size: int) -> bytes:
    if kind == '':
        return data
    if kind == 'zstd':
        if sys.version_info >= (3, 14):
            from compression import zstd
        else:
            from backports import zstd
        return bytes(zstd.decompress(data))
    if kind == 'lz4':
        import lz4.frame  # type: ignore[import-untyped]

        return bytes(lz4.frame.decompress(data))
    msg = f'unsupported chunk compression {kind!r}'
    raise BagError(msg)


def _records(buf: memoryview, pos: int, end: int) -> Iterator[tuple[int, int, int, int]]:
    """(opcode, body_start, body_end, record_end) of the complete records in buf[pos:end]."""
    while pos + 9 <= end:
        op = buf[pos]
        (n,) = struct.unpack_from('<Q', buf, pos + 1)
        body = pos + 9
        if body + n > end:
            return
        yield op, body, body + n, body + n
        pos = body + n


def scan_mcap(path: str | Path, on_message: Any = None,
              topics: Collection[str] | None = None) -> McapScan:
    """Pass over ``path`` record by record; ``on_message(channel_id, log_time, data)`` for
    each message (of ``topics`` only, if given).

    Never raises for damaged content: it stops at the first incomplete or inconsistent
    record and says so in ``error``; messages before that point are all delivered.
    """
    import mmap

    path = Path(path)
    with path.open('rb') as f:
        size = path.stat().st_size
        if size < len(MAGIC):
            head = f.read()
            # a prefix of the magic (or nothing) is an MCAP file cut short: a damaged bag
            out = McapScan(size=size, error=f'{path}: not an MCAP file (too short)',
                           not_mcap=not MAGIC.startswith(head))
            return out
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            buf = memoryview(mm)
            try:
                return _scan(path, buf, size, on_message, topics)
            finally:
                buf.release()


def _scan(path: Path, buf: memoryview, size: int, on_message: Any,
          topics: Collection[str] | None) -> McapScan:
    out = McapScan(size=size)
    if bytes(buf[:8]) != MAGIC:
        out.error = f'{path}: not an MCAP file (bad magic)'
        out.not_mcap = True
        return out
    out.valid_end = pos = 8
    wanted: set[int] = set()

    def inner(op: int, b: memoryview, s: int, e: int) -> None:
        if op == _OP_SCHEMA:
            (sid,) = struct.unpack_from('<H', b, s)
            name, p = _str(b, s + 2)
            enc, p = _str(b, p)
            (n,) = struct.unpack_from('<I', b, p)
            out.schemas[sid] = (name, enc, bytes(b[p + 4:p + 4 + n]).decode())
        elif op == _OP_CHANNEL:
            cid, sid = struct.unpack_from('<HH', b, s)
            topic, p = _str(b, s + 4)
            enc, p = _str(b, p)
            meta, p = _map(b, p)
            out.channels[cid] = (sid, topic, enc, meta)
            if topics is None or topic in topics:
                wanted.add(cid)
        elif op == _OP_MESSAGE:
            cid, _seq, log_time, _pub = struct.unpack_from('<HIQQ', b, s)
            out.messages += 1
            if on_message is not None and cid in wanted:
                on_message(cid, log_time, bytes(b[s + 22:e]))

    try:
        for op, s, e, rend in _records(buf, pos, size):
            if op in (_OP_DATA_END, _OP_FOOTER):
                out.complete = True
                out.valid_end = rend
                break
            if op == _OP_CHUNK:
                _st, _et, usize, _crc = struct.unpack_from('<QQQI', buf, s)
                comp, p = _str(buf, s + 28)
                (n,) = struct.unpack_from('<Q', buf, p)
                if p + 8 + n > e:
                    out.error = f'{path}: chunk at offset {s - 9} is inconsistent'
                    break
                raw = memoryview(_decompress(comp, bytes(buf[p + 8:p + 8 + n]), usize))
                if len(raw) != usize:
                    out.error = f'{path}: chunk at offset {s - 9} has the wrong size'
                    break
                pending: list[tuple[int, int, int]] = []
                for iop, i_s, i_e, _ in _records(raw, 0, len(raw)):
                    pending.append((iop, i_s, i_e))
                for iop, i_s, i_e in pending:
                    inner(iop, raw, i_s, i_e)
                out.chunks += 1
            elif op in (_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE):
                inner(op, buf, s, e)
            out.valid_end = rend
    except (struct.error, UnicodeDecodeError, BagError) as err:
        out.error = f'{path}: damaged record after offset {out.valid_end}: {err}'
    if not out.complete and out.error is None:
        lost = out.size - out.valid_end
        out.error = (f'{path}: not closed (no summary); {lost} bytes after the last complete '
                     'record')
    return out


def find_mcap(path: str | Path) -> Path:
    """The .mcap file of a bag folder (from metadata.yaml if present), or ``path`` itself."""
    path = Path(path)
    if path.is_file():
        return path
    if not path.is_dir():
        msg = f'{path}: no such bag folder or file'
        raise BagError(msg)
    meta = path / 'metadata.yaml'
    if meta.is_file():
        try:
            import yaml

            info = yaml.safe_load(meta.read_text())['rosbag2_bagfile_information']
            for rel in info.get('relative_file_paths') or []:
                f = path / rel
                if f.suffix == '.mcap' and f.is_file():
                    return f
        except Exception:  # noqa: BLE001 - a broken metadata.yaml: fall back to globbing
            pass
    files = sorted(f for f in path.glob('*.mcap') if f.is_file())
    if not files:
        msg = f'not a bag: {path}: no .mcap file in the bag folder'
        raise BagError(msg)
    return files[0]


def _intact(path: Path) -> bool:
    """True if ``path`` is a bag folder rosbags can open (metadata.yaml + summary)."""
    if not (path.is_dir() and (path / 'metadata.yaml').is_file()):
        return False
    try:
        from rosbags.highlevel import AnyReader

        with AnyReader([path]):
            return True
    except Exception:  # noqa: BLE001 - any reader failure means "read it leniently"
        return False


def bag_topics(path: str | Path) -> dict[str, tuple[str, int]]:
    """topic -> (msgtype, message count) of a bag (its summary, or a scan if it is damaged)."""
    path = Path(path)
    if _intact(path):
        from rosbags.highlevel import AnyReader

        with AnyReader([path]) as reader:
            out: dict[str, tuple[str, int]] = {}
            for c in reader.connections:
                n = out.get(c.topic, (c.msgtype, 0))[1]
                out[c.topic] = (c.msgtype, n + c.msgcount)
            return out
    per: dict[int, int] = {}

    def count(cid: int, t: int, data: bytes) -> None:
        per[cid] = per.get(cid, 0) + 1

    scan = scan_mcap(find_mcap(path), count)
    if scan.not_mcap:
        msg = f'not a bag: {scan.error}'
        raise BagError(msg)
    return {topic: (scan.schemas.get(sid, ('',))[0], per.get(cid, 0))
            for cid, (sid, topic, _, _) in scan.channels.items()}


def open_messages(path: str | Path,
                  topics: Sequence[str] | None = None
                  ) -> tuple[Iterator[tuple[str, str, int, bytes]], dict[str, Any]]:
    """Messages of a bag as ``(topic, msgtype, log_time_ns, raw_cdr)`` plus how it was read.

    The info dict has ``reader`` ('rosbags AnyReader' or 'mcap scan'), ``intact`` and, for a
    damaged bag, ``warning``.  ``topics`` filters (None = all).
    """
    path = Path(path)
    want = None if topics is None else set(topics)
    if _intact(path):
        from rosbags.highlevel import AnyReader

        def gen() -> Iterator[tuple[str, str, int, bytes]]:
            with AnyReader([path]) as reader:
                conns = [c for c in reader.connections if want is None or c.topic in want]
                for conn, t, raw in reader.messages(connections=conns):
                    yield conn.topic, conn.msgtype, t, bytes(raw)

        return gen(), {'reader': 'rosbags AnyReader', 'intact': True}
    mcap = find_mcap(path)
    got: list[tuple[int, int, bytes]] = []
    scan = scan_mcap(mcap, lambda c, t, d: got.append((c, t, d)), want)
    if scan.not_mcap:
        msg = f'not a bag: {scan.error}'
        raise BagError(msg)
    info: dict[str, Any] = {'reader': 'mcap scan', 'intact': False,
                            'warning': scan.error or 'metadata.yaml missing',
                            'bytes_after_last_complete_record': scan.size - scan.valid_end}

    def gen2() -> Iterator[tuple[str, str, int, bytes]]:
        for cid, t, d in sorted(got, key=lambda m: m[1]):
            ch = scan.channels.get(cid)
            if ch is None:
                continue
            schema = scan.schemas.get(ch[0])
            msgtype = schema[0] if schema else ''
            if want is None or ch[1] in want:
                yield ch[1], msgtype, t, d

    return gen2(), info


# ------------------------------------------------------------------------------------ repair


@dataclass
class BagInfo:
    path: str
    intact: bool
    messages: int
    topics: dict[str, dict[str, Any]]  #: topic -> {type, count}
    start_ns: int | None
    end_ns: int | None
    note: str = ''

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def bag_info(path: str | Path) -> BagInfo:
    path = Path(path)
    counts: dict[str, dict[str, Any]] = {}
    lo = hi = None
    it, how = open_messages(path)
    n = 0
    for topic, msgtype, t, _ in it:
        n += 1
        c = counts.setdefault(topic, {'type': msgtype, 'count': 0})
        c['count'] += 1
        lo = t if lo is None or t < lo else lo
        hi = t if hi is None or t > hi else hi
    return BagInfo(str(path), bool(how['intact']), n, counts, lo, hi, how.get('warning', ''))


def repair(path: str | Path, *, keep_original: bool = False) -> dict[str, Any]:
    """Rebuild an MCAP bag folder whose recorder died (no summary, no metadata.yaml).

    Every message of every complete chunk is rewritten, in order, into a new indexed MCAP
    file with its summary, and ``metadata.yaml`` is (re)written.  The incomplete tail (at
    most the chunk that was being filled) is dropped.  Returns what was done.
    """
    path = Path(path)
    if not path.is_dir():
        msg = f'{path}: not a bag folder'
        raise BagError(msg)
    mcap = find_mcap(path)
    if _intact(path):
        return {'path': str(path), 'repaired': False, 'note': 'bag is intact; nothing to do'}
    got: list[tuple[int, int, bytes]] = []
    scan = scan_mcap(mcap, lambda c, t, d: got.append((c, t, d)))
    if not scan.channels and scan.messages == 0 and scan.valid_end <= 8 and scan.size > 8:
        msg = f'{mcap}: nothing recoverable ({scan.error})'
        raise BagError(msg)
    from rosbags.rosbag2.metadata import parse_qos

    custom: dict[str, str] = {}
    old_meta = path / 'metadata.yaml'
    if old_meta.is_file():
        try:
            import yaml

            info = yaml.safe_load(old_meta.read_text())['rosbag2_bagfile_information']
            custom = dict(info.get('custom_data') or {})
        except Exception:  # noqa: BLE001 - unreadable old metadata: rebuild without it
            custom = {}
    custom['eha.repaired'] = (f'{scan.messages} messages from {scan.chunks} complete chunks; '
                              f'{scan.size - scan.valid_end} trailing bytes dropped')
    tmp_root = Path(tempfile.mkdtemp(prefix='.repair-', dir=path.parent))
    try:
        new = tmp_root / path.name
        conns: dict[int, Any] = {}
        with BagWriter(new, chunk_bytes=1 << 20, custom_data=custom) as w:
            for cid, (sid, topic, _enc, meta) in sorted(scan.channels.items()):
                schema = scan.schemas.get(sid)
                if schema is None:
                    continue
                qos = parse_qos(meta.get('offered_qos_profiles', '')) if meta.get(
                    'offered_qos_profiles') else []
                conns[cid] = w.add_topic(topic, schema[0], qos)
            for cid, t, d in sorted(got, key=lambda m: m[1]):
                if cid in conns:
                    w.write(conns[cid], t, d)
        dropped = scan.size - scan.valid_end
        if keep_original:
            mcap.replace(mcap.with_name(mcap.name + '.orig'))
        else:
            mcap.unlink()
        new_mcap = new / f'{path.name}.mcap'
        new_mcap.replace(path / f'{path.name}.mcap')
        (new / 'metadata.yaml').replace(path / 'metadata.yaml')
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
    return {
        'path': str(path),
        'repaired': True,
        'messages': len([1 for c, _, _ in got if c in conns]),
        'chunks': scan.chunks,
        'topics': {scan.channels[c][1]: sum(1 for m in got if m[0] == c) for c in conns},
        'bytes_dropped': dropped,
        'original_bytes': scan.size,
        'note': scan.error or '',
    }


# -------------------------------------------------------------------------------------- CLI
