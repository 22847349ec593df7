"""Writing rosbag2 bags in MCAP storage with small chunks (crash-tolerant).

``BagWriter`` is rosbags' rosbag2 ``Writer`` (version 9, MCAP storage plugin) whose MCAP
storage closes a chunk every ``chunk_bytes`` (rosbags' own limit is a fixed 1 MiB) or on
``flush()``, and hands each finished chunk and its message index to the kernel at once.
A process killed with SIGKILL therefore loses at most the chunk it was filling.  Pure Python
(rosbags, no rclpy).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from eha_control.bag.errors import BagError

__all__ = ['DEFAULT_CHUNK_BYTES', 'BagWriter', 'contract_qos', 'typestore']


DEFAULT_CHUNK_BYTES = 64 * 1024


def _chunked_storage(chunk_bytes: int) -> type:
    """rosbags' ``McapWriter`` with a smaller chunk limit and a flush after every chunk."""
    from rosbags.rosbag2.storage_mcap import McapWriter

    class ChunkedMcapWriter(McapWriter):  # type: ignore[misc]
        def write(self, connection: Any, timestamp: int, data: bytes | memoryview) -> None:
            super().write(connection, timestamp, data)
            if self.chunk.bio.tell() >= chunk_bytes:
                self.close_chunk()

        def close_chunk(self) -> None:
            super().close_chunk()
            self.bio.flush()  # chunk + message index reach the kernel: SIGKILL-safe

        def flush(self) -> bool:
            """Close the pending chunk if it holds any message; True if one was written."""
            if self.chunk.msgs:
                self.close_chunk()
                return True
            return False

    return ChunkedMcapWriter


def contract_qos(reliable: bool, depth: int, transient_local: bool) -> Any:
    """A rosbags ``Qos`` (the offered profile stored per topic in the bag)."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    zero = QosTime(0, 0)
    return Qos(
        QosHistory.KEEP_LAST, depth,
        QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
        QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
        zero, zero, QosLiveliness.AUTOMATIC, zero, False,
    )


class BagWriter:
    """A rosbag2 bag folder in MCAP storage (``metadata.yaml`` + ``<name>.mcap``).

    ``add_topic`` once per topic (the ros2msg schema comes from rosbags' Jazzy typestore,
    so Foxglove and ``ros2 bag`` can decode it), then ``write`` serialized CDR, ``flush``
    periodically, ``close`` at the end (writes the summary and ``metadata.yaml``).
    """

    def __init__(self, path: str | Path, *, chunk_bytes: int = DEFAULT_CHUNK_BYTES,
                 custom_data: dict[str, str] | None = None) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        if chunk_bytes < 64:
            msg = f'chunk_bytes must be >= 64, got {chunk_bytes}'
            raise BagError(msg)
        storage = _chunked_storage(chunk_bytes)

        class _Writer(Writer):  # type: ignore[misc]
            STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: storage}

        self.path = Path(path)
        try:
            self._writer = _Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        except Exception as err:  # rosbags WriterError: exists already
            raise BagError(str(err)) from None
        for key, value in (custom_data or {}).items():
            self._writer.set_custom_data(key, value)
        self.typestore = typestore()
        self._writer.open()
        self.counts: dict[str, int] = {}
        self.closed = False

    @property
    def mcap_path(self) -> Path:
        return self.path / f'{self.path.name}.mcap'

    def add_topic(self, topic: str, msgtype: str, qos: Sequence[Any] = (), *,
                  msgdef: str | None = None, rihs01: str | None = None) -> Any:
        """Register ``topic``; returns the connection to pass to ``write``."""
        if msgdef is None or rihs01 is None:
            _ensure_type(self.typestore, msgtype)
            conn = self._writer.add_connection(topic, msgtype, typestore=self.typestore,
                                               offered_qos_profiles=list(qos))
        else:
            conn = self._writer.add_connection(topic, msgtype, msgdef=msgdef, rihs01=rihs01,
                                               offered_qos_profiles=list(qos))
        self.counts.setdefault(topic, 0)
        return conn

    def write(self, connection: Any, timestamp_ns: int, data: bytes | memoryview) -> None:
        self._writer.write(connection, timestamp_ns, data)
        self.counts[connection.topic] += 1

    def set_custom_data(self, key: str, value: str) -> None:
        """``custom_data[key] = value`` in ``metadata.yaml`` (written at ``close``)."""
        self._writer.set_custom_data(key, value)

    def flush(self) -> bool:
        """Close the chunk being filled (if any) and push it to the OS."""
        storage = self._writer.storage
        return bool(storage is not None and storage.flush())

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._writer.close()

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


TYPESTORE_CACHE: Any = None


def typestore() -> Any:
    global TYPESTORE_CACHE
    if TYPESTORE_CACHE is None:
        from rosbags.typesys import Stores, get_typestore

        TYPESTORE_CACHE = get_typestore(Stores.ROS2_JAZZY)
    return TYPESTORE_CACHE


def _ensure_type(store: Any, msgtype: str) -> None:
    """Register ``msgtype`` from its installed .msg file if the typestore lacks it."""
    if msgtype in store.fielddefs:
        return
    import os

    from rosbags.typesys import get_types_from_msg

    pkg, _, name = msgtype.split('/')
    for prefix in os.environ.get('AMENT_PREFIX_PATH', sys.prefix).split(os.pathsep):
        f = Path(prefix) / 'share' / pkg / 'msg' / f'{name}.msg'
        if f.is_file():
            store.register(get_types_from_msg(f.read_text(), msgtype))
            return
    msg = f'message type {msgtype} is unknown to the rosbags Jazzy typestore and not installed'
    raise BagError(msg)
