"""Writing frames to MP4 (H.264) and WebM (VP9) with imageio-ffmpeg's bundled ffmpeg.

Both encoders run as their own ffmpeg processes fed frame by frame, so encoding
overlaps rendering. Settings are fixed and single-threaded, and ``+bitexact`` keeps
ffmpeg's version string and timestamps out of the containers, so the same frames
give byte-identical files with the same ffmpeg build.
"""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path

import numpy as np

from app.rendering.errors import RenderError

#: ffmpeg output options after ``-vcodec libx264 -pix_fmt yuv420p``.
MP4_OPTIONS = [
    "-preset", "veryfast", "-crf", "23", "-threads", "1",
    "-movflags", "+faststart", "-fflags", "+bitexact", "-flags:v", "+bitexact", "-map_metadata", "-1",
]
#: ffmpeg output options after ``-vcodec libvpx-vp9 -pix_fmt yuv420p`` (constant quality, fast).
WEBM_OPTIONS = [
    "-b:v", "0", "-crf", "34", "-deadline", "realtime", "-cpu-used", "8", "-threads", "1", "-row-mt", "0",
    "-fflags", "+bitexact", "-flags:v", "+bitexact", "-map_metadata", "-1",
]
REQUIRED_ENCODERS = ("libx264", "libvpx-vp9")


def ffmpeg_exe() -> str:
    import imageio_ffmpeg

    return imageio_ffmpeg.get_ffmpeg_exe()


@functools.cache
def ffmpeg_version() -> str:
    """First line of ``ffmpeg -version``."""
    out = subprocess.run([ffmpeg_exe(), "-version"], capture_output=True, text=True, check=True).stdout
    return out.splitlines()[0] if out else "unknown"


#: The distributions a render depends on, recorded with every rendered study.
RENDERING_PACKAGES = ("mujoco", "gymnasium-robotics", "imageio", "imageio-ffmpeg", "numpy", "pillow")


def rendering_versions() -> dict[str, str]:
    """Versions of Python, :data:`RENDERING_PACKAGES` ("missing" if absent) and the bundled ffmpeg, by name."""
    from pipeline.outputs import package_versions

    return {**package_versions(RENDERING_PACKAGES, absent="missing"), "ffmpeg": ffmpeg_version()}


@functools.cache
def check_encoders() -> None:
    """Raise RenderError unless the bundled ffmpeg has libx264 and libvpx-vp9."""
    out = subprocess.run(
        [ffmpeg_exe(), "-hide_banner", "-encoders"], capture_output=True, text=True, check=True
    ).stdout
    names = {line.split()[1] for line in out.splitlines() if len(line.split()) > 1}
    missing = [e for e in REQUIRED_ENCODERS if e not in names]
    if missing:
        raise RenderError(f"ffmpeg at {ffmpeg_exe()} lacks encoder(s) {', '.join(missing)}")


class ClipEncoder:
    """Encodes one clip to an MP4 and a WebM file at once; use as a context manager.

    ``add(frame)`` takes uint8 RGB frames of shape (height, width, 3).
    """

    def __init__(self, mp4: Path, webm: Path, width: int, height: int, fps: int):
        import imageio_ffmpeg

        check_encoders()
        self.size = (width, height)
        common = dict(size=self.size, fps=fps, pix_fmt_out="yuv420p", quality=None, macro_block_size=2)
        self._writers = [
            imageio_ffmpeg.write_frames(str(mp4), codec="libx264", output_params=MP4_OPTIONS, **common),
            imageio_ffmpeg.write_frames(str(webm), codec="libvpx-vp9", output_params=WEBM_OPTIONS, **common),
        ]
        for w in self._writers:
            w.send(None)  # start ffmpeg

    def add(self, frame: np.ndarray) -> None:
        if frame.shape != (self.size[1], self.size[0], 3) or frame.dtype != np.uint8:
            expected = (self.size[1], self.size[0], 3)
            raise ValueError(f"frame must be uint8 of shape {expected}, got {frame.dtype} {frame.shape}")
        data = np.ascontiguousarray(frame)
        for w in self._writers:
            w.send(data)

    def close(self) -> None:
        for w in self._writers:
            w.close()

    def __enter__(self) -> ClipEncoder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_poster(frame: np.ndarray, path: Path) -> None:
    """Save an RGB uint8 frame (height, width, 3) as a JPEG (quality 90)."""
    import imageio.v3 as iio

    iio.imwrite(path, frame, extension=".jpg", quality=90)
