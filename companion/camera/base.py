"""The ``FrameSource`` protocol, a base class that implements its plumbing, and the source registry.

Every source is used the same way::

    async with open_source(cfg.camera) as src:      # opens the device / file, checks it
        K = src.intrinsics                          # colour intrinsics (depth is aligned to colour)
        async for frame in src:                     # RGBDFrame, until the recording ends
            ...

Blocking work (librealsense, file decoding, rendering) runs in ``asyncio.to_thread``. Errors are
``CameraError`` / ``FrameTimeoutError`` / ``RecordingError`` with one line naming the device, file or topic.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable
from pathlib import Path
from types import TracebackType
from typing import Any, Protocol, TypeVar, runtime_checkable

from companion.config import CameraConfig
from companion.domain import CameraIntrinsics, RGBDFrame
from companion.errors import CameraError, ConfigError, RecordingError

__all__ = ["SOURCE_KINDS", "BaseSource", "FrameSource", "PacedRecording", "PlayedFlag", "PoseProvider",
           "WrappedSource", "open_recording", "open_source"]

S = TypeVar("S", bound="BaseSource")
SOURCE_KINDS = ("synthetic", "mcap", "bag", "realsense")


@runtime_checkable
class FrameSource(Protocol):
    """An async iterator of ``RGBDFrame`` that is also an async context manager.

    (``isinstance(src, FrameSource)`` reads ``intrinsics``, so it is meaningful only once ``src`` is open.)
    """

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """Colour intrinsics; valid once the source is open."""
        ...

    async def open(self) -> None: ...

    async def close(self) -> None: ...

    def __aiter__(self) -> AsyncIterator[RGBDFrame]: ...

    async def __aenter__(self) -> Any: ...

    async def __aexit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                        tb: TracebackType | None) -> None: ...


class BaseSource:
    """Implements open/close/iteration bookkeeping; subclasses provide ``_open``, ``_frames``, ``_close``.

    ``open`` and ``close`` are idempotent; iterating a source that is not open opens it first. One iteration
    at a time; a new iteration of a recording starts again at its beginning.
    """

    def __init__(self) -> None:
        self._intrinsics: CameraIntrinsics | None = None
        self._open_done = False
        self._closed = False

    @property
    def intrinsics(self) -> CameraIntrinsics:
        if self._intrinsics is None:
            raise CameraError(f"{type(self).__name__}: not open yet (use 'async with' or await open())")
        return self._intrinsics

    @property
    def is_open(self) -> bool:
        return self._open_done and not self._closed

    async def open(self) -> None:
        if self._closed:
            raise CameraError(f"{type(self).__name__}: already closed")
        if not self._open_done:
            self._intrinsics = await self._open()
            self._open_done = True

    async def close(self) -> None:
        if self._open_done and not self._closed:
            self._closed = True
            await self._close()
        self._closed = True

    async def _open(self) -> CameraIntrinsics:  # pragma: no cover - abstract
        raise NotImplementedError

    async def _close(self) -> None:
        return None

    def _frames(self) -> AsyncIterator[RGBDFrame]:  # pragma: no cover - abstract
        raise NotImplementedError

    async def _iterate(self) -> AsyncIterator[RGBDFrame]:
        await self.open()
        async for frame in self._frames():
            yield frame

    def __aiter__(self) -> AsyncIterator[RGBDFrame]:
        return self._iterate()

    async def __aenter__(self: S) -> S:
        await self.open()
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                        tb: TracebackType | None) -> None:
        await self.close()


class PlayedFlag:
    """Shared by the sources a factory makes for one recording: set once a frame of it was delivered, with
    the recording time of the last one and whether the recording was played to its end."""

    def __init__(self) -> None:
        self.ended = False
        self.first_t_ns: int | None = None
        self.last_t_ns: int | None = None

    @property
    def played(self) -> bool:
        return self.first_t_ns is not None


class WrappedSource(BaseSource):
    """A source around another one (``inner``), opened and closed with it; subclasses change ``_frames``."""

    def __init__(self, inner: BaseSource) -> None:
        super().__init__()
        self.inner = inner

    async def _open(self) -> CameraIntrinsics:
        await self.inner.open()
        return self.inner.intrinsics

    async def _close(self) -> None:
        await self.inner.close()


class PacedRecording(WrappedSource):
    """A recording played as a camera: its frames at the pace of their stamps (``rate`` 1.0: as recorded),
    and only once per ``flag``: once a frame was delivered, a later iteration (a restart after the end or
    after an error) ends at once, since a recording started again, its frames stamped on arrival, would
    look live."""

    def __init__(self, inner: BaseSource, rate: float = 1.0, flag: PlayedFlag | None = None) -> None:
        super().__init__(inner)
        if not rate > 0:
            raise ValueError(f"rate must be positive, got {rate}")
        self.rate = rate
        self.flag = flag or PlayedFlag()

    async def _frames(self) -> AsyncIterator[RGBDFrame]:
        import asyncio

        if self.flag.played:
            return
        loop = asyncio.get_running_loop()
        t0: tuple[float, int] | None = None
        async for frame in self.inner:
            if t0 is None:
                t0 = (loop.time(), frame.t_ns)
            delay = t0[0] + (frame.t_ns - t0[1]) * 1e-9 / self.rate - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            if self.flag.first_t_ns is None:
                self.flag.first_t_ns = frame.t_ns
            self.flag.last_t_ns = frame.t_ns
            yield frame
        self.flag.ended = True


PoseProvider = Callable[[], tuple[tuple[float, float, float], tuple[float, float, float, float]]]


def open_source(cfg: CameraConfig, *, pose_provider: PoseProvider | None = None, renderer: Any = None,
                paced: bool = True, rate: float | None = None) -> BaseSource:
    """The source ``cfg.source`` names, constructed but not yet open (``async with`` opens it).

    - ``synthetic``: ``SyntheticSource.from_config`` (``pose_provider``/``renderer`` default to a hover at the
      start of ``cfg.scenario``'s first run); ``paced`` = real-time at ``cfg.fps``.
    - ``mcap``: ``McapSource(cfg.path)`` on the configured topics; ``rate`` 1.0 = recording pace,
      None = as fast as it reads.
    - ``bag``: ``RealSenseSource`` playing ``cfg.path`` (.bag / .db3); ``realsense``: the live D455.
    """
    kind = cfg.source
    if kind == "synthetic":
        from companion.camera.synthetic import SyntheticSource

        return SyntheticSource.from_config(cfg, pose_provider=pose_provider, renderer=renderer, paced=paced)
    if kind == "mcap":
        from companion.camera.mcap_source import McapSource
        from companion.camera.mcap_writer import FrameTopics

        if not cfg.path:
            raise ConfigError("camera.path: required when camera.source is mcap")
        return McapSource(cfg.path, FrameTopics.from_config(cfg), rate=rate)
    if kind in ("bag", "realsense"):
        from companion.camera.realsense import RealSenseSource

        if kind == "bag" and not cfg.path:
            raise ConfigError("camera.path: required when camera.source is bag")
        return RealSenseSource.from_config(cfg, path=cfg.path if kind == "bag" else None)
    raise ConfigError(f"camera.source: expected one of {', '.join(SOURCE_KINDS)}, got {kind!r}")


SQLITE_MAGIC = b"SQLite format 3\x00"
ROSBAG1_MAGIC = b"#ROSBAG V2.0"


def open_recording(path: str | Path, cfg: CameraConfig | None = None, *,
                   rate: float | None = None) -> BaseSource:
    """The source for a recording file, chosen by its content: MCAP -> ``McapSource`` (topics from ``cfg``);
    RealSense .bag (ROS 1) / .db3 (ROS 2 SQLite) -> ``RealSenseSource``. Not yet open."""
    from companion.camera.mcap_source import MCAP_MAGIC, McapSource, read_file_head
    from companion.camera.mcap_writer import FrameTopics

    p, head = read_file_head(path, 16)
    cam = cfg or CameraConfig()
    if head.startswith(MCAP_MAGIC):
        return McapSource(p, FrameTopics.from_config(cam), rate=rate)
    if head.startswith(SQLITE_MAGIC) or head.startswith(ROSBAG1_MAGIC):
        from companion.camera.realsense import RealSenseSource

        return RealSenseSource.from_config(cam, path=p)
    what = "empty" if not head else f"starts with {head[:8]!r}"
    raise RecordingError(f"{p}: not an MCAP file or a RealSense recording (.bag, .db3) ({what})")
