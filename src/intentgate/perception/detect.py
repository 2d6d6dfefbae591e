"""Vehicle detectors behind a registry: ``yolox-onnx`` (onnxruntime) and ``ultralytics`` (optional).

A detector maps one BGR frame ``(H, W, 3) uint8`` to `Detections` in frame pixels, vehicle classes
only. Backends are registered by name; `make_detector` refuses unknown names and `register_detector`
refuses duplicates.

>>> boxes = np.array([[0, 0, 10, 10], [1, 1, 10, 10], [20, 20, 30, 30]], float)
>>> nms(boxes, np.array([0.9, 0.8, 0.7]), 0.5).tolist()
[0, 2]
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from .config import DetectorConfig

#: The 80 COCO class names in the order YOLOX / YOLOv8 COCO heads emit them.
COCO_CLASSES: tuple[str, ...] = (
    "person", "bicycle", "car", "motorcycle", "airplane", "bus", "train", "truck", "boat",
    "traffic light", "fire hydrant", "stop sign", "parking meter", "bench", "bird", "cat", "dog",
    "horse", "sheep", "cow", "elephant", "bear", "zebra", "giraffe", "backpack", "umbrella",
    "handbag", "tie", "suitcase", "frisbee", "skis", "snowboard", "sports ball", "kite",
    "baseball bat", "baseball glove", "skateboard", "surfboard", "tennis racket", "bottle",
    "wine glass", "cup", "fork", "knife", "spoon", "bowl", "banana", "apple", "sandwich", "orange",
    "broccoli", "carrot", "hot dog", "pizza", "donut", "cake", "chair", "couch", "potted plant",
    "bed", "dining table", "toilet", "tv", "laptop", "mouse", "remote", "keyboard", "cell phone",
    "microwave", "oven", "toaster", "sink", "refrigerator", "book", "clock", "vase", "scissors",
    "teddy bear", "hair drier", "toothbrush",
)


class WeightsError(ValueError):
    """A weights file is missing, of the wrong kind, or does not match the backend."""


@dataclass(frozen=True, slots=True)
class Detections:
    """Detections of one frame.

    ``xyxy`` is (n, 4) float, frame pixels (x1, y1, x2, y2); ``score`` (n,) float in [0, 1];
    ``class_id`` (n,) int COCO index; ``class_names`` the COCO names table.
    """

    xyxy: np.ndarray  # (n, 4) float px
    score: np.ndarray  # (n,) float
    class_id: np.ndarray  # (n,) int
    class_names: tuple[str, ...] = COCO_CLASSES

    def __len__(self) -> int:
        return int(self.xyxy.shape[0])

    @staticmethod
    def empty() -> Detections:
        return Detections(np.zeros((0, 4)), np.zeros(0), np.zeros(0, dtype=int))

    def names(self) -> list[str]:
        """Class name per detection."""
        return [self.class_names[int(c)] for c in self.class_id]


class Detector(Protocol):
    """A detector backend: ``name`` plus ``__call__(frame) -> Detections``."""

    name: str

    def __call__(self, frame: np.ndarray) -> Detections: ...


DetectorFactory = Callable[[Path, DetectorConfig], Detector]
_REGISTRY: dict[str, DetectorFactory] = {}


def register_detector(name: str, factory: DetectorFactory) -> None:
    """Register a detector factory ``factory(weights_path, cfg)``; duplicate names are refused."""
    if name in _REGISTRY:
        raise ValueError(f"detector {name!r} already registered")
    _REGISTRY[name] = factory


def detector_names() -> tuple[str, ...]:
    """Registered backend names."""
    return tuple(_REGISTRY)


def make_detector(weights: str | os.PathLike[str], cfg: DetectorConfig) -> Detector:
    """Build the backend ``cfg.backend`` on a user-supplied weights file.

    Raises:
        KeyError: unknown backend.
        FileNotFoundError: the weights file does not exist.
        WeightsError: the file is not a model this backend can run.
    """
    if cfg.backend not in _REGISTRY:
        raise KeyError(f"unknown detector {cfg.backend!r}; known: {sorted(_REGISTRY)}")
    path = Path(weights)
    if not path.is_file():
        raise FileNotFoundError(f"detector weights not found: {path}")
    return _REGISTRY[cfg.backend](path, cfg)


def class_ids(names: tuple[str, ...], table: tuple[str, ...] = COCO_CLASSES) -> np.ndarray:
    """Indices of ``names`` in ``table``; unknown names raise `ValueError`."""
    bad = [n for n in names if n not in table]
    if bad:
        raise ValueError(f"unknown class names {bad}; expected COCO names such as 'car'")
    return np.array([table.index(n) for n in names], dtype=int)


def nms(boxes: np.ndarray, scores: np.ndarray, iou: float) -> np.ndarray:
    """Greedy non-maximum suppression.

    Args:
        boxes: (n, 4) float x1, y1, x2, y2.
        scores: (n,) float.
        iou: suppress a box whose IoU with a kept, higher-scored box exceeds this.

    Returns:
        (k,) int indices of the kept boxes, highest score first.
    """
    if len(boxes) == 0:
        return np.zeros(0, dtype=int)
    x1, y1, x2, y2 = boxes.T
    area = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    order = np.argsort(-scores, kind="stable")
    keep: list[int] = []
    while order.size:
        i = int(order[0])
        keep.append(i)
        rest = order[1:]
        w = np.clip(np.minimum(x2[i], x2[rest]) - np.maximum(x1[i], x1[rest]), 0, None)
        h = np.clip(np.minimum(y2[i], y2[rest]) - np.maximum(y1[i], y1[rest]), 0, None)
        inter = w * h
        union = area[i] + area[rest] - inter
        ov = np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)
        order = rest[ov <= iou]
    return np.array(keep, dtype=int)


def letterbox(frame: np.ndarray, size: tuple[int, int], pad_value: int) -> tuple[np.ndarray, float]:
    """Resize keeping aspect ratio into the top-left of a ``size = (h, w)`` canvas.

    Returns:
        ((h, w, 3) uint8 canvas, scale) where network px = frame px × scale.
    """
    import cv2

    h, w = size
    r = min(h / frame.shape[0], w / frame.shape[1])
    nh, nw = int(round(frame.shape[0] * r)), int(round(frame.shape[1] * r))
    canvas = np.full((h, w, 3), pad_value, dtype=np.uint8)
    canvas[:nh, :nw] = cv2.resize(frame, (nw, nh), interpolation=cv2.INTER_LINEAR)
    return canvas, r


def yolox_grid(size: tuple[int, int], strides: tuple[int, ...] = (8, 16, 32)) -> tuple[np.ndarray, np.ndarray]:
    """Anchor-free grid of a YOLOX head.

    Returns:
        ((n, 2) float cell x, y indices, (n, 1) float stride), n = Σ (h/s)·(w/s).

    >>> g, s = yolox_grid((416, 416))
    >>> g.shape, s.shape, g[53].tolist(), float(s[-1, 0])
    ((3549, 2), (3549, 1), [1.0, 1.0], 32.0)
    """
    grids, st = [], []
    for s in strides:
        hs, ws = size[0] // s, size[1] // s
        yv, xv = np.meshgrid(np.arange(hs), np.arange(ws), indexing="ij")
        grids.append(np.stack((xv, yv), 2).reshape(-1, 2))
        st.append(np.full((hs * ws, 1), s))
    return np.concatenate(grids).astype(np.float64), np.concatenate(st).astype(np.float64)


def decode_yolox(raw: np.ndarray, size: tuple[int, int], scale: float, keep_ids: np.ndarray,
                 cfg: DetectorConfig, frame_shape: tuple[int, int] | None = None) -> Detections:
    """Decode raw YOLOX head output into frame-pixel detections of the kept classes.

    Args:
        raw: (n, 5 + n_classes) float: cell offsets dx, dy, log w, log h (in strides), objectness,
            class probabilities (sigmoid already applied, as the ONNX export emits).
        size: network input (h, w) px.
        scale: letterbox scale (network px per frame px).
        keep_ids: (k,) int class indices to keep.
        cfg: thresholds.
        frame_shape: (H, W) to clip boxes to, or None.
    """
    grid, stride = yolox_grid(size)
    if raw.shape[0] != grid.shape[0]:
        raise WeightsError(f"YOLOX output has {raw.shape[0]} rows, expected {grid.shape[0]} for input {size}")
    raw = raw.astype(np.float64)
    xy = (raw[:, :2] + grid) * stride
    wh = np.exp(np.clip(raw[:, 2:4], -10, 10)) * stride
    cls_scores = raw[:, 5:][:, keep_ids] * raw[:, 4:5]
    best = np.argmax(cls_scores, axis=1)
    score = cls_scores[np.arange(len(best)), best]
    m = score >= cfg.score_threshold
    if not np.any(m):
        return Detections.empty()
    xy, wh, score, cid = xy[m], wh[m], score[m], keep_ids[best[m]]
    boxes = np.concatenate((xy - wh / 2, xy + wh / 2), axis=1) / scale
    if frame_shape is not None:
        boxes[:, [0, 2]] = np.clip(boxes[:, [0, 2]], 0, frame_shape[1] - 1)
        boxes[:, [1, 3]] = np.clip(boxes[:, [1, 3]], 0, frame_shape[0] - 1)
    ok = ((boxes[:, 2] - boxes[:, 0]) >= cfg.min_box_px) & ((boxes[:, 3] - boxes[:, 1]) >= cfg.min_box_px)
    boxes, score, cid = boxes[ok], score[ok], cid[ok]
    if cfg.class_agnostic_nms:
        keep = nms(boxes, score, cfg.nms_iou)
    else:
        keep_l = [np.flatnonzero(cid == c)[nms(boxes[cid == c], score[cid == c], cfg.nms_iou)]
                  for c in np.unique(cid)]
        keep = np.concatenate(keep_l) if keep_l else np.zeros(0, dtype=int)
        keep = keep[np.argsort(-score[keep], kind="stable")]
    return Detections(boxes[keep], score[keep], cid[keep].astype(int))


class YoloxOnnx:
    """YOLOX (official ONNX export: BGR 0-255 input, letterboxed top-left, raw grid output)."""

    name = "yolox-onnx"

    def __init__(self, weights: Path, cfg: DetectorConfig) -> None:
        try:
            import onnxruntime as ort
        except ImportError as exc:  # pragma: no cover - the perception extra installs it
            raise ImportError("the yolox-onnx detector needs onnxruntime: pip install 'intentgate[perception]'") \
                from exc
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = cfg.threads
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(weights), sess_options=opts,
                                                providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types
            raise WeightsError(f"{weights} is not an ONNX model onnxruntime can load "
                               f"({type(exc).__name__}: {str(exc)[:160]})") from exc
        inp = self.session.get_inputs()[0]
        out = self.session.get_outputs()[0]
        shape = inp.shape
        if len(shape) != 4 or shape[1] != 3 or not all(isinstance(s, int) for s in shape[2:]):
            raise WeightsError(f"{weights}: expected a 1x3xHxW image input, got {shape}")
        self.size: tuple[int, int] = (int(shape[2]), int(shape[3]))
        n_out = out.shape[-1] if isinstance(out.shape[-1], int) else None
        if n_out is not None and n_out != 5 + len(COCO_CLASSES):
            raise WeightsError(f"{weights}: output width {n_out} is not a YOLOX COCO head (85)")
        self.input_name = inp.name
        self.cfg = cfg
        self.keep_ids = class_ids(cfg.classes)

    def __call__(self, frame: np.ndarray) -> Detections:
        canvas, r = letterbox(frame, self.size, self.cfg.pad_value)
        blob = np.ascontiguousarray(canvas.transpose(2, 0, 1)[None], dtype=np.float32)
        raw = self.session.run(None, {self.input_name: blob})[0]
        raw = np.asarray(raw).reshape(-1, raw.shape[-1])
        return decode_yolox(raw, self.size, r, self.keep_ids, self.cfg, frame.shape[:2])


class UltralyticsDetector:
    """YOLOv8 (.pt / .onnx / .tflite) through the optional ``ultralytics`` package (AGPL-3.0)."""

    name = "ultralytics"

    def __init__(self, weights: Path, cfg: DetectorConfig) -> None:
        try:
            from ultralytics import YOLO  # type: ignore[import-not-found]
        except ImportError as exc:
            raise ImportError("the ultralytics detector needs the optional extra (AGPL-3.0, pulls in torch): "
                              "pip install 'intentgate[ultralytics]'") from exc
        try:
            self.model: Any = YOLO(str(weights), task="detect")
        except Exception as exc:
            raise WeightsError(f"ultralytics cannot load {weights}: {exc}") from exc
        names = self.model.names
        self.table: tuple[str, ...] = tuple(names[i] for i in sorted(names)) if isinstance(names, dict) \
            else tuple(names)
        self.keep_ids = class_ids(cfg.classes, self.table)
        self.cfg = cfg

    def __call__(self, frame: np.ndarray) -> Detections:
        res = self.model.predict(frame, conf=self.cfg.score_threshold, iou=self.cfg.nms_iou,
                                 classes=self.keep_ids.tolist(), agnostic_nms=self.cfg.class_agnostic_nms,
                                 verbose=False)[0]
        b = res.boxes
        xyxy = np.asarray(b.xyxy.cpu().numpy() if hasattr(b.xyxy, "cpu") else b.xyxy, dtype=float)
        sc = np.asarray(b.conf.cpu().numpy() if hasattr(b.conf, "cpu") else b.conf, dtype=float)
        ci = np.asarray(b.cls.cpu().numpy() if hasattr(b.cls, "cpu") else b.cls).astype(int)
        ok = ((xyxy[:, 2] - xyxy[:, 0]) >= self.cfg.min_box_px) & ((xyxy[:, 3] - xyxy[:, 1]) >= self.cfg.min_box_px)
        return Detections(xyxy[ok], sc[ok], ci[ok], self.table)


register_detector("yolox-onnx", YoloxOnnx)
register_detector("ultralytics", UltralyticsDetector)
