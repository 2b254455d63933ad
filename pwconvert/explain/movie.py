"""Episode replays as files: MP4 (H.264, through PyAV's bundled ffmpeg) or an animated GIF, chosen by the suffix.

MP4 is what people share and players seek in; GIF stays for places that show only images. Either is written
beside its target and renamed over it, so an interrupted replay leaves no half-written movie.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import BinaryIO

import numpy as np
from PIL import Image

from pwconvert.errors import BundleError

FORMATS = {".mp4": "MP4 (H.264)", ".gif": "animated GIF"}
CRF = 23
"""x264's constant quality (its own default): small files, text on the bars stays legible."""
ROW_ALIGN = 128
"""Frames are padded to a width that is a multiple of this. FFmpeg lays each plane's rows out on 64-byte lines and
leaves the bytes past the width unset; x264 reads them, and the same frames then gave different bytes from run to
run. At a multiple of 128 pixels the chroma rows (half the width) fill their lines, and the output is repeatable."""
PRESET = "veryfast"
"""x264's speed preset: a wrap encodes its replay, and x264's default (medium) takes about as long as the episode."""


def movie_format(path: Path) -> str:
    """The format `path`'s suffix asks for; an unknown suffix is refused before any episode is played."""
    suffix = Path(path).suffix.lower()
    if suffix not in FORMATS:
        known = " or ".join(f"{s} ({name})" for s, name in FORMATS.items())
        raise BundleError(f"{path}: pwconvert writes an episode replay as {known}, not '{suffix or 'no suffix'}'. Give -o a name ending in one of these.")
    return suffix


def write_movie(frames: Iterable[Image.Image], out: Path, fps: int, encoded: Callable[[], None] | None = None) -> Path:
    """Encode `frames` (all one size) at `fps` into `out`, by its suffix; `encoded` is called after each frame."""
    suffix = movie_format(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = out.with_name(f".{out.name}.partial")
    counted = _counted(frames, encoded)
    try:
        if suffix == ".gif":
            first = next(counted, None)
            if first is None:
                raise BundleError(f"{out}: the episode has no steps, so there is nothing to write.")
            first.save(staging, format="GIF", save_all=True, append_images=counted, duration=max(20, round(1000 / fps)), loop=0, optimize=False)
        else:
            with open(staging, "wb") as handle:
                encode_mp4(counted, handle, fps)
        os.replace(staging, out)
    finally:
        staging.unlink(missing_ok=True)
    return out


def _counted(frames: Iterable[Image.Image], encoded: Callable[[], None] | None) -> Iterator[Image.Image]:
    """The frames, reporting each one as the encoder takes the next (PIL's GIF writer pulls them one by one)."""
    for frame in frames:
        yield frame
        if encoded is not None:
            encoded()


def encode_mp4(frames: Iterable[Image.Image], target: BinaryIO, fps: int) -> int:
    """H.264 in yuv420p (what every player decodes) into a seekable binary file; returns the frame count.

    Frames are padded with white on the right to a multiple of ROW_ALIGN and at the bottom to an even height
    (yuv420p). The same frames give the same bytes (one x264 thread, nothing time-dependent in the container), so
    bundles stay byte-identical across wraps.
    """
    import av

    count = 0
    with av.open(target, mode="w", format="mp4") as container:
        stream = None
        for frame in frames:
            rgb = np.asarray(frame.convert("RGB"))
            if stream is None:
                height, width = rgb.shape[0] + rgb.shape[0] % 2, -(-rgb.shape[1] // ROW_ALIGN) * ROW_ALIGN
                stream = container.add_stream("libx264", rate=fps, options={"crf": str(CRF), "preset": PRESET, "threads": "1"})
                stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
            canvas = np.full((stream.height, stream.width, 3), 255, np.uint8)
            part = rgb[: stream.height, : stream.width]
            canvas[: part.shape[0], : part.shape[1]] = part
            for packet in stream.encode(av.VideoFrame.from_ndarray(canvas, format="rgb24")):
                container.mux(packet)
            count += 1
        if stream is None:
            raise BundleError("the episode has no steps, so there is no movie to write.")
        for packet in stream.encode():
            container.mux(packet)
    return count
