"""Overlay videos: frames written as an MP4 (OpenCV's writer) or an animated GIF (imageio)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from mpf6d.errors import Mpf6dError

VIDEO_SUFFIXES = (".mp4", ".gif")


class VideoWriter:
    """Appends RGB uint8 frames ``(H, W, 3)`` to ``path`` (``.mp4`` or ``.gif``) at ``fps`` frames/s.

    A GIF keeps every frame in memory until :meth:`close` (short clips); an MP4 streams to disk.
    """

    def __init__(self, path: str | Path, fps: float = 15.0) -> None:
        self.path = Path(path)
        if self.path.suffix.lower() not in VIDEO_SUFFIXES:
            raise Mpf6dError(f"a video must end in {' or '.join(VIDEO_SUFFIXES)}", self.path)
        if not fps > 0:
            raise Mpf6dError(f"video frames/s must be > 0, got {fps}")
        self.fps = float(fps)
        self.frames = 0
        self._writer = None
        self._gif: list[np.ndarray] = []

    def append(self, rgb: np.ndarray) -> None:
        rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
        if self.path.suffix.lower() == ".gif":
            self._gif.append(rgb)
        else:
            import cv2

            if self._writer is None:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                h, w = rgb.shape[:2]
                self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (w, h))
                if not self._writer.isOpened():
                    raise Mpf6dError("OpenCV cannot write MP4 here: write a .gif instead", self.path)
            self._writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        self.frames += 1

    def close(self) -> Path | None:
        """Finish the file; None when no frame was appended."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None
        elif self._gif:
            import imageio.v2 as imageio

            self.path.parent.mkdir(parents=True, exist_ok=True)
            imageio.mimsave(self.path, self._gif, duration=1.0 / self.fps, loop=0)
            self._gif = []
        return self.path if self.frames else None

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
