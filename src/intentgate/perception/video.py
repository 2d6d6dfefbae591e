"""H.264 MP4 writing (PyAV, whose wheel ships FFmpeg with libx264) and the gate-state overlay.

Browsers play H.264 (``avc1``) in MP4; OpenCV's built-in ``mp4v`` writer gives MPEG-4 Part 2, which
they do not. `VideoWriter` encodes BGR frames ``(H, W, 3) uint8`` with libx264 (yuv420p, even frame
size) and falls back to OpenCV's ``mp4v`` only when PyAV is missing; `codec` says which ran.

>>> import tempfile
>>> p = Path(tempfile.mkdtemp()) / "grey.mp4"
>>> with VideoWriter(p, 10.0, (64, 48)) as w:
...     for i in range(5):
...         w.write(np.full((48, 64, 3), 40 * i, np.uint8))
>>> probe_codec(p), sum(1 for _ in read_frames(p))
('h264', 5)
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

#: Risk state → BGR banner colour and letter.
RISK_STYLE: dict[str, tuple[tuple[int, int, int], str]] = {
    "green": ((60, 142, 46), "G"),
    "yellow": ((37, 168, 249), "Y"),
    "red": ((40, 40, 198), "R"),
    "off": ((110, 110, 110), "-"),
}


def _have_av() -> bool:
    """True when PyAV (FFmpeg with libx264) is importable."""
    import importlib.util

    return importlib.util.find_spec("av") is not None


class VideoWriter:
    """Write BGR frames to an MP4: H.264 through PyAV, else MPEG-4 Part 2 through OpenCV.

    Args:
        path: output ``.mp4``.
        fps: frames per second.
        size: ``(width, height)`` px of the frames that will be written.
        crf: x264 constant rate factor (lower = better quality, bigger file).
    """

    def __init__(self, path: str | Path, fps: float, size: tuple[int, int], crf: int = 23) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.size = size
        self.frames = 0
        self._cv: Any = None
        self._container: Any = None
        if _have_av():
            import av

            w, h = size
            self._container = av.open(str(self.path), mode="w")
            rate = Fraction(fps).limit_denominator(1001) if fps > 0 and math.isfinite(fps) else Fraction(30)
            self._stream = self._container.add_stream("libx264", rate=rate)
            self._stream.width, self._stream.height = w - w % 2, h - h % 2  # yuv420p needs even sizes
            self._stream.pix_fmt = "yuv420p"
            self._stream.options = {"crf": str(crf), "preset": "veryfast"}
            self.codec = "h264"
        else:
            import cv2

            self._cv = cv2.VideoWriter(str(self.path), cv2.VideoWriter.fourcc(*"mp4v"), fps, size)
            if not self._cv.isOpened():
                raise OSError(f"cannot open a video writer for {self.path}")
            self.codec = "mpeg4"

    def write(self, bgr: np.ndarray) -> None:
        """Append one ``(H, W, 3) uint8`` BGR frame of the size given at construction."""
        if self._cv is not None:
            self._cv.write(bgr)
        else:
            import av

            w, h = self._stream.width, self._stream.height
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(bgr[:h, :w]), format="bgr24")
            for packet in self._stream.encode(frame):
                self._container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        """Flush the encoder and close the file (idempotent)."""
        if self._cv is not None:
            self._cv.release()
            self._cv = None
        elif self._container is not None:
            for packet in self._stream.encode():
                self._container.mux(packet)
            self._container.close()
            self._container = None

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def probe_codec(path: str | Path) -> str:
    """Codec name of the first video stream of ``path`` (e.g. ``h264``); needs PyAV."""
    import av

    with av.open(str(path)) as c:
        return str(c.streams.video[0].codec_context.name)


def read_frames(path: str | Path) -> Any:
    """Yield the BGR frames ``(H, W, 3) uint8`` of a video file (PyAV, else OpenCV)."""
    if _have_av():
        import av

        with av.open(str(path)) as c:
            for frame in c.decode(video=0):
                yield frame.to_ndarray(format="bgr24")
        return
    import cv2

    cap = cv2.VideoCapture(str(path))
    try:
        while True:
            ok, im = cap.read()
            if not ok:
                return
            yield im
    finally:
        cap.release()


def _fps(path: str | Path) -> float:
    try:
        import av

        with av.open(str(path)) as c:
            rate = c.streams.video[0].average_rate
            return float(rate) if rate else 30.0
    except ImportError:
        import cv2

        cap = cv2.VideoCapture(str(path))
        fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
        cap.release()
        return float(fps)


def draw_gate_banner(img: np.ndarray, risk: str, s_bar: float, theta: tuple[float, float], label: str,
                     t: float) -> np.ndarray:
    """The frame with a G/Y/R banner strip on top: state, s̄, label, t and an s̄ bar with θ_on / θ_off ticks.

    Returns a new ``(H + banner, W, 3) uint8`` BGR image (the frame itself is not covered).
    """
    import cv2

    h, w = img.shape[:2]
    colour, letter = RISK_STYLE.get(risk, RISK_STYLE["off"])
    bh = banner_height(h)
    img = np.concatenate([np.empty((bh, w, 3), np.uint8), img], axis=0)
    img[:bh] = colour
    font = cv2.FONT_HERSHEY_SIMPLEX
    scale = bh / 40
    cv2.putText(img, letter, (8, int(bh * 0.8)), font, scale * 1.3, (255, 255, 255), 3, cv2.LINE_AA)
    text = f"{risk.upper():<6} s_bar {s_bar:.2f}  {label}  t={t:.1f}s"
    cv2.putText(img, text, (int(bh * 1.2), int(bh * 0.68)), font, scale * 0.8, (255, 255, 255), 2, cv2.LINE_AA)
    x0, x1 = int(w * 0.62), w - 10
    y0, y1 = int(bh * 0.3), int(bh * 0.7)
    cv2.rectangle(img, (x0, y0), (x1, y1), (255, 255, 255), 1)
    fill = x0 + int((x1 - x0) * min(max(s_bar, 0.0), 1.0))
    cv2.rectangle(img, (x0, y0), (fill, y1), (255, 255, 255), -1)
    for th, width in zip(theta, (3, 1), strict=True):  # θ_on thick, θ_off thin, dark on every banner colour
        xt = x0 + int((x1 - x0) * th)
        cv2.line(img, (xt, y0 - 4), (xt, y1 + 4), (20, 20, 20), width)
    return img


def banner_height(frame_height: int) -> int:
    """Px height of the gate banner strip for a frame ``frame_height`` px tall (even, for yuv420p)."""
    return 2 * max(14, frame_height // 28)


def overlay_gate_state(video: str | Path, dest: str | Path, risk: Sequence[str], s_bar: Sequence[float],
                       dt: float, theta: tuple[float, float], label: str = "", t_offset: float = 0.0,
                       n_frames: int | None = None) -> Path:
    """Re-encode ``video`` as H.264 with the per-cycle gate state in a banner above every frame.

    Args:
        video: the replayed clip (``annotated.mp4`` from ``perceive`` or the source clip).
        dest: output MP4.
        risk: per cycle risk value (``green``/``yellow``/``red``), cycle k covers [k·dt, (k+1)·dt) s.
        s_bar: per cycle smoothed divergence, same length as ``risk``.
        dt: s, cycle period.
        theta: (θ_on, θ_off) ticks on the s̄ bar.
        label: text after s̄ (e.g. ``v2b full``).
        t_offset: s, clip time of cycle 0.
        n_frames: stop after this many frames (None: all).
    """
    if len(risk) != len(s_bar) or not risk:
        raise ValueError("risk and s_bar must be non-empty and of equal length")
    fps = _fps(video)
    writer: VideoWriter | None = None
    frames = read_frames(video)
    i = -1
    try:
        while True:
            try:
                im = next(frames)
            except StopIteration:
                break
            except Exception as exc:  # noqa: BLE001 - a decoder error mid-stream: keep what decoded, as perceive
                if writer is None:
                    raise ValueError(f"{video}: cannot decode a frame ({type(exc).__name__}: {exc}); damaged "
                                     "clip? give the clip perceive read") from None
                print(f"intentgate: warning: {video}: decoding stopped after {i + 1} frames "
                      f"({type(exc).__name__}); {dest} holds those frames (damaged or truncated clip)",
                      file=sys.stderr)
                break
            i += 1
            if n_frames is not None and i >= n_frames:
                break
            t = i / fps - t_offset
            k = min(max(int(math.floor(t / dt + 1e-9)), 0), len(risk) - 1)
            out = draw_gate_banner(im, risk[k], float(s_bar[k]), theta, label, t)
            if writer is None:
                writer = VideoWriter(dest, fps, (out.shape[1], out.shape[0]))
            writer.write(out)
    finally:
        if writer is not None:
            writer.close()
    if writer is None:
        raise ValueError(f"{video}: no readable frames")
    return Path(dest)
