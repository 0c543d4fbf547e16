"""Camera streams as mp4 files through PyAV: a streaming encoder and a timestamp-addressed decoder.

Frames are encoded with a short GOP so that random access (seek to the keyframe before a timestamp,
decode forward) costs at most a couple of frames.
"""

from __future__ import annotations

import contextlib
import os
from collections import OrderedDict
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from chorus.errors import DataError

DEFAULT_CODEC = "libx264"  # recorded as "h264" in info.json; LeRobot decodes it with PyAV or torchcodec
GOP_SIZE = 2  # keyframe every 2 frames, as LeRobot encodes, for cheap random access
CRF = 18  # visually lossless
#: For videos people watch (rollouts, reports) rather than train on: sparse keyframes, smaller files.
PREVIEW = {"gop": 60, "crf": 26}


def codec_label(codec: str) -> str:
    """The codec name as LeRobot records it in ``video.codec`` (``libx264`` → ``h264``)."""
    return {"libx264": "h264", "libsvtav1": "av1", "libaom-av1": "av1", "libvpx-vp9": "vp9"}.get(codec, codec)


class VideoEncoder:
    """Encodes RGB frames (H, W, 3) uint8 into an mp4, one frame per call, at a fixed frame rate.

    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "cam.mp4"
    >>> enc = VideoEncoder(p, height=16, width=16, fps=10)
    >>> for _ in range(3): enc.add(np.zeros((16, 16, 3), np.uint8))
    >>> enc.close(); decode_all(p).shape
    (3, 16, 16, 3)
    """

    def __init__(
        self,
        path: str | Path,
        *,
        height: int,
        width: int,
        fps: int,
        codec: str = DEFAULT_CODEC,
        gop: int = GOP_SIZE,
        crf: int = CRF,
    ) -> None:
        if height % 2 or width % 2:
            raise DataError(path, "video", f"yuv420p needs even frame sizes, got {height}x{width}")
        self.path = Path(path)
        self.height, self.width, self.fps = height, width, fps
        self.count = 0
        self._container = av.open(str(self.path), mode="w", format="mp4")
        self._stream = self._container.add_stream(codec, rate=fps)
        self._stream.width, self._stream.height = width, height
        self._stream.pix_fmt = "yuv420p"
        self._stream.time_base = Fraction(1, fps)
        options = {"g": str(gop)}
        if codec == "libx264":
            options.update(crf=str(crf), preset="veryfast", tune="zerolatency")
        self._stream.options = options

    def add(self, frame: np.ndarray) -> None:
        if frame.shape != (self.height, self.width, 3) or frame.dtype != np.uint8:
            raise DataError(
                self.path,
                "video",
                f"frame must be uint8 {(self.height, self.width, 3)}, got {frame.dtype} {frame.shape}",
            )
        vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
        vf.pts = self.count
        vf.time_base = Fraction(1, self.fps)
        for packet in self._stream.encode(vf):
            self._container.mux(packet)
        self.count += 1

    def close(self) -> None:
        if self._container is None:
            return
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()
        self._container = None

    def abort(self) -> None:
        """Close without caring about the file (it is about to be deleted)."""
        if self._container is not None:
            with contextlib.suppress(Exception):  # the file is being discarded anyway
                self._container.close()
            self._container = None


def _open(path: Path) -> av.container.InputContainer:
    if not path.is_file():
        raise DataError(path, "video", "camera stream file is missing")
    try:
        container = av.open(str(path), mode="r")
    except (av.error.FFmpegError, OSError) as e:
        raise DataError(path, "video", f"cannot be opened (truncated or not an mp4?): {e}") from None
    if not container.streams.video:
        container.close()
        raise DataError(path, "video", "file has no video stream")
    return container


def probe(path: str | Path) -> tuple[int, int, float | None]:
    """A stream's header without decoding: (height, width, duration in seconds or None if not recorded).
    A file that cannot be opened as a video (empty, truncated before its index, not an mp4) is a DataError."""
    path = Path(path)
    container = _open(path)
    try:
        stream = container.streams.video[0]
        h, w = stream.codec_context.height, stream.codec_context.width
        if stream.duration is not None and stream.time_base is not None:
            duration: float | None = float(stream.duration * stream.time_base)
        elif container.duration is not None:
            duration = container.duration / 1e6
        else:
            duration = None
    finally:
        container.close()
    return int(h), int(w), duration


def _scaler_takes_threads() -> bool:
    """Newer PyAV exposes swscale's thread count; older releases have no such argument (and no thread pool)."""
    probe = av.VideoFrame(2, 2, "yuv420p")
    try:
        probe.reformat(format="rgb24", threads=1)
    except TypeError:
        return False
    return True


_SCALER_THREADS = {"threads": 1} if _scaler_takes_threads() else {}


def _to_rgb(frame: av.VideoFrame) -> np.ndarray:
    # One scaling thread: swscale's automatic thread pool deadlocks in processes forked after it started
    # (DataLoader workers forked from a process that has already decoded frames).
    return frame.reformat(format="rgb24", **_SCALER_THREADS).to_ndarray()


def _frame_time(frame: av.VideoFrame) -> float:
    return float(frame.pts * frame.time_base)


def decode_all(path: str | Path, from_ts: float = 0.0, to_ts: float = float("inf")) -> np.ndarray:
    """All frames with ``from_ts <= t < to_ts`` (seconds within the file) as (N, H, W, 3) uint8."""
    path = Path(path)
    container = _open(path)
    frames = []
    try:
        stream = container.streams.video[0]
        if from_ts > 0:
            container.seek(int(from_ts / stream.time_base), stream=stream, backward=True, any_frame=False)
        eps = 0.25 / float(stream.average_rate or 30)
        for frame in container.decode(stream):
            t = _frame_time(frame)
            if t < from_ts - eps:
                continue
            if t >= to_ts - eps:
                break
            frames.append(_to_rgb(frame))
    except av.error.FFmpegError as e:
        raise DataError(path, "video", f"cannot be decoded (truncated?): {e}") from None
    finally:
        container.close()
    if not frames:
        raise DataError(path, "video", f"no frames between {from_ts:.3f}s and {to_ts:.3f}s")
    return np.stack(frames)


_INHERITED: list[av.container.InputContainer] = []  # containers a forked process must never free


class VideoReader:
    """Random access to frames by timestamp, keeping a few containers open (one reader per worker).

    ``read(path, [t0, t1, ...])`` returns the frames whose timestamps are nearest to the requested ones,
    within half a frame period; anything farther is a data error (a truncated or short stream).
    """

    def __init__(self, max_open: int = 16) -> None:
        self.max_open = max_open
        self._open: OrderedDict[Path, av.container.InputContainer] = OrderedDict()
        self._pid = os.getpid()

    def _container(self, path: Path) -> av.container.InputContainer:
        if os.getpid() != self._pid:
            # A forked DataLoader worker: the parent's containers share file offsets with it, and freeing them
            # here would wait forever on decoder threads that only exist in the parent. Keep them, unused.
            _INHERITED.extend(self._open.values())
            self._open = OrderedDict()
            self._pid = os.getpid()
        if path in self._open:
            self._open.move_to_end(path)
            return self._open[path]
        container = _open(path)
        self._open[path] = container
        if len(self._open) > self.max_open:
            _, old = self._open.popitem(last=False)
            old.close()
        return container

    def read(self, path: str | Path, timestamps: list[float] | np.ndarray) -> np.ndarray:
        """Frames at ``timestamps`` (seconds within the file, ascending) as (N, H, W, 3) uint8."""
        path = Path(path)
        wanted = [float(t) for t in timestamps]
        container = self._container(path)
        stream = container.streams.video[0]
        half = 0.5 / float(stream.average_rate or 30)
        out: list[np.ndarray | None] = [None] * len(wanted)
        try:
            container.seek(int(max(wanted[0] - half, 0) / stream.time_base), stream=stream, backward=True)
            i = 0
            for frame in container.decode(stream):
                t = _frame_time(frame)
                while i < len(wanted) and t > wanted[i] + half:
                    i += 1  # requested time fell between frames: reported below
                while i < len(wanted) and abs(t - wanted[i]) <= half:
                    out[i] = _to_rgb(frame)
                    i += 1
                if i >= len(wanted):
                    break
        except av.error.FFmpegError as e:
            self._forget(path)
            raise DataError(path, "video", f"cannot be decoded (truncated?): {e}") from None
        missing = [wanted[k] for k, f in enumerate(out) if f is None]
        if missing:
            self._forget(path)
            raise DataError(path, "video", f"no frame at t={missing[0]:.3f}s (stream shorter than its episode?)")
        return np.stack(out)  # type: ignore[arg-type]

    def _forget(self, path: Path) -> None:
        c = self._open.pop(path, None)
        if c is not None:
            c.close()

    def close(self) -> None:
        for c in self._open.values():
            c.close()
        self._open.clear()

    def __getstate__(self) -> dict:
        # Containers cannot cross process boundaries; each DataLoader worker opens its own.
        return {"max_open": self.max_open, "_open": OrderedDict(), "_pid": -1}
