"""mp4 video <-> uint8 frames with PyAV (FFmpeg's decoders: libdav1d for AV1, h264, ...).

Decoding is per episode: `decode_frames` seeks to the keyframe before the episode's first
timestamp and decodes forward only to its last, so memory holds one episode's frames
(``T x H x W x 3`` bytes, at the size asked for when frames are resized as they are decoded)
and the decoder's few reference frames, never a whole file of several episodes.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from agents.common.resize import resize_frames
from agents.datasets.errors import DatasetFormatError
from agents.datasets.optional import require

#: The FFmpeg decoder PyAV needs for each codec LeRobot writes (for the error message).
DECODERS = {"av1": "libdav1d", "h264": "h264", "hevc": "hevc", "vp9": "vp9"}
#: Encoders tried, in order, for each codec name `encode_video` accepts.
ENCODERS = {"av1": ("libsvtav1", "libaom-av1"), "h264": ("libx264", "h264")}


class VideoDecodeError(DatasetFormatError):
    """A video that cannot be read: the message names the file, codec and decoder."""


def _decode_hint(codec: str) -> str:
    decoder = DECODERS.get(codec, codec)
    return (
        f"reading {codec} video needs FFmpeg's {decoder!r} decoder in PyAV; the PyPI wheels "
        "of av (`pip install cot-gym[datasets]`) ship libdav1d (AV1) and h264"
    )


def decode_frames(
    path: Path,
    times: Sequence[float],
    codec: str,
    tolerance: float,
    size: tuple[int, int] | None = None,
) -> np.ndarray:
    """The frames shown at ``times`` (seconds from the file's start): ``(T, H, W, 3)`` uint8.

    Args:
        path: The mp4 file.
        times: Increasing presentation times of the wanted frames, in seconds.
        codec: The codec the dataset declares (for the error message).
        tolerance: How far (seconds) a frame's time may be from the one asked for.
        size: ``(H, W)`` to resize each frame to as it is decoded
            (`agents.common.resize.resize_frames`), so the episode is never held at its
            stored size; None keeps it.

    Raises:
        VideoDecodeError: If the file cannot be opened or decoded (naming the codec and the
            decoder to install), a time asked for lies past the video's end (from its header:
            nothing decoded), or it holds no frame within ``tolerance`` of a time asked for.
    """
    av = require("av")
    times = np.asarray(times, dtype=np.float64)
    out: np.ndarray | None = None
    found = 0
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise VideoDecodeError(f"{path}: holds no video stream")
            stream = container.streams.video[0]
            codec = stream.codec_context.name or codec
            if len(times) == 0:
                return np.zeros((0, stream.height, stream.width, 3), np.uint8)
            end = _stream_end(stream)
            if end is not None and times[-1] > end - tolerance:
                raise VideoDecodeError(
                    f"{path}: frames asked for at t={times[0]:.4f} .. {times[-1]:.4f} s, but "
                    f"the video's {stream.frames} frames end at {end:.4f} s: the timestamps "
                    "point past its last frame"
                )
            container.seek(int(times[0] / stream.time_base), stream=stream, backward=True)
            for frame in container.decode(stream):
                t = float(frame.pts * stream.time_base)
                if t < times[found] - tolerance:
                    continue  # before the episode (decoded from the previous keyframe)
                if t > times[found] + tolerance:
                    raise VideoDecodeError(
                        f"{path}: no frame within {tolerance:.3g} s of t={times[found]:.4f} s "
                        f"(the next frame is at {t:.4f} s): timestamps and video disagree"
                    )
                image = frame.to_ndarray(format="rgb24")
                if size is not None:
                    image = resize_frames(image, size)
                if out is None:
                    out = np.empty((len(times), *image.shape), np.uint8)
                out[found] = image
                found += 1
                if found == len(times):
                    return out
    except VideoDecodeError:
        raise
    except (av.FFmpegError, av.codec.codec.UnknownCodecError, OSError) as err:
        raise VideoDecodeError(
            f"{path}: cannot decode this {codec} video with PyAV {av.__version__} "
            f"({type(err).__name__}: {err}); {_decode_hint(codec)}"
        ) from None
    raise VideoDecodeError(
        f"{path}: the video ends after {found} of the {len(times)} frames asked for "
        f"(t={times[0]:.4f} .. {times[-1]:.4f} s)"
    )


def _stream_end(stream: Any) -> float | None:
    """When the stream's last frame stops showing (seconds), from the container's header;
    None where the container does not record a duration."""
    if stream.duration is None:
        return None
    return float((stream.duration + (stream.start_time or 0)) * stream.time_base)


def pick_encoder(codec: str) -> str:
    """The first encoder PyAV has for ``codec`` (``"av1"``, ``"h264"``).

    Raises:
        ValueError: If PyAV has none of them (naming those tried).
    """
    av = require("av")
    tried = ENCODERS.get(codec, (codec,))
    for name in tried:
        try:
            av.codec.Codec(name, "w")
        except av.codec.codec.UnknownCodecError:
            continue
        return name
    raise ValueError(
        f"PyAV {av.__version__} has no {codec} encoder (tried {list(tried)}); pass another "
        f"codec (one of {list(ENCODERS)}) or install a PyAV build with one"
    )


class VideoWriter:
    """Append ``(H, W, 3)`` uint8 frames to one yuv420p mp4 at ``fps``; atomic on `close`.

    ``gop`` (keyframe interval) and ``crf`` (quality; lower is closer to the frames) default
    to LeRobot's: with a keyframe every 2 frames a reader seeking to any episode of a shared
    file decodes at most one frame it does not keep. Frame ``i`` is shown at ``i / fps`` s.

    Attributes:
        encoder: The FFmpeg encoder used (e.g. ``"libsvtav1"``).
        frames: Frames written so far.
        encoded_frames: Frames the encoder has given back as packets (it holds a few back).
        encoded_bytes: Bytes of those packets (what the file holds, less the mp4 index).
    """

    def __init__(
        self, path: Path, fps: int, codec: str = "av1", gop: int = 2, crf: int = 30
    ) -> None:
        self._av = require("av")
        self.encoder = pick_encoder(codec)
        self.path, self.fps, self.frames = Path(path), fps, 0
        self.encoded_frames = self.encoded_bytes = 0
        self._options = {"g": str(gop), "crf": str(crf)}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.name}.tmp")
        self._container = self._av.open(str(self._tmp), "w", format="mp4")
        self._stream = None

    def write(self, frames: np.ndarray) -> None:
        """Append ``frames`` ``(T, H, W, 3)`` uint8 (every call the same H and W)."""
        for image in frames:
            if self._stream is None:
                stream = self._container.add_stream(self.encoder, rate=Fraction(self.fps))
                stream.height, stream.width = image.shape[:2]
                stream.pix_fmt = "yuv420p"
                stream.options = self._options
                self._stream = stream
            frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
            frame.pts = self.frames
            self._mux(self._stream.encode(frame))
            self.frames += 1

    @property
    def size_estimate(self) -> float:
        """Bytes the frames written so far will take: those encoded, and as many again per
        frame for those the encoder still holds (0 before its first packet)."""
        if not self.encoded_frames:
            return 0.0
        return self.encoded_bytes / self.encoded_frames * self.frames

    def _mux(self, packets: list) -> None:
        self.encoded_frames += len(packets)
        self.encoded_bytes += sum(packet.size for packet in packets)
        self._container.mux(packets)

    def close(self) -> None:
        """Flush the encoder and move the file into place."""
        if self._stream is not None:
            self._mux(self._stream.encode())
        self._container.close()
        os.replace(self._tmp, self.path)

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type: object, *rest: object) -> None:
        if exc_type is None:
            self.close()
        else:  # leave no half-written file behind
            self._container.close()
            self._tmp.unlink(missing_ok=True)
