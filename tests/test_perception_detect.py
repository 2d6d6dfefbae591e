"""Detector registry, YOLOX grid decode and NMS; the real model on a real frame (skips without weights)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from intentgate.perception import detect
from intentgate.perception.config import DetectorConfig

DATA = Path(os.environ.get("INTENTGATE_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
WEIGHTS = DATA / "weights" / "yolox_nano.onnx"


def _weights() -> Path:
    if not WEIGHTS.is_file():
        pytest.skip(f"YOLOX weights absent: {WEIGHTS} (set INTENTGATE_DATA)")
    pytest.importorskip("onnxruntime")
    return WEIGHTS


def test_registry_refuses_duplicates_and_unknown_names() -> None:
    assert {"yolox-onnx", "ultralytics"} <= set(detect.detector_names())
    with pytest.raises(ValueError, match="already registered"):
        detect.register_detector("yolox-onnx", detect.YoloxOnnx)
    with pytest.raises(KeyError, match="unknown detector"):
        detect.make_detector(WEIGHTS, DetectorConfig(backend="nope"))


def test_missing_weights_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="weights not found"):
        detect.make_detector(tmp_path / "none.onnx", DetectorConfig())


def test_wrong_kind_of_weights_is_a_clear_error(tmp_path: Path) -> None:
    pytest.importorskip("onnxruntime")
    bad = tmp_path / "bad.onnx"
    bad.write_text("this is not a model\n")
    with pytest.raises(detect.WeightsError, match="not an ONNX model"):
        detect.make_detector(bad, DetectorConfig())
    tflite = DATA / "weights" / "yolov8n_int8.tflite"
    if tflite.is_file():
        with pytest.raises(detect.WeightsError):
            detect.make_detector(tflite, DetectorConfig())


def test_nms_reference() -> None:
    boxes = np.array([[0, 0, 10, 10], [0, 0, 10, 9], [5, 0, 15, 10], [50, 50, 60, 60]], float)
    scores = np.array([0.9, 0.95, 0.5, 0.3])
    # IoU(0,1) = 0.9 → suppressed; IoU(1,2) = 45/145 = 0.31 → kept at 0.45
    assert detect.nms(boxes, scores, 0.45).tolist() == [1, 2, 3]
    assert detect.nms(boxes, scores, 0.30).tolist() == [1, 3]
    assert detect.nms(np.zeros((0, 4)), np.zeros(0), 0.5).tolist() == []


def test_decode_places_a_box_from_grid_offsets() -> None:
    size = (416, 416)
    grid, stride = detect.yolox_grid(size)
    raw = np.zeros((grid.shape[0], 85))
    raw[:, 2:4] = -5.0
    # stride-16 cell (col 10, row 20): index 52*52 + 20*26 + 10
    k = 52 * 52 + 20 * 26 + 10
    assert grid[k].tolist() == [10.0, 20.0] and stride[k, 0] == 16.0
    raw[k, :4] = [0.5, 0.25, np.log(4.0), np.log(2.0)]  # centre (168, 324) px, 64 x 32 px
    raw[k, 4] = 0.9
    raw[k, 5 + detect.COCO_CLASSES.index("truck")] = 0.8
    raw[k + 1, 4] = 0.9
    raw[k + 1, 5 + detect.COCO_CLASSES.index("person")] = 0.99  # not a vehicle: dropped
    cfg = DetectorConfig()
    out = detect.decode_yolox(raw, size, 0.5, detect.class_ids(cfg.classes), cfg)
    assert len(out) == 1 and out.names() == ["truck"]
    assert out.score[0] == pytest.approx(0.72)
    # network px → frame px: divide by the letterbox scale 0.5
    assert out.xyxy[0].tolist() == pytest.approx([272.0, 616.0, 400.0, 680.0])


def test_decode_rejects_a_mismatched_head() -> None:
    cfg = DetectorConfig()
    with pytest.raises(detect.WeightsError, match="rows"):
        detect.decode_yolox(np.zeros((100, 85)), (416, 416), 1.0, detect.class_ids(cfg.classes), cfg)


def test_class_ids_validate_names() -> None:
    assert detect.class_ids(("car", "bus")).tolist() == [2, 5]
    with pytest.raises(ValueError, match="unknown class"):
        detect.class_ids(("spaceship",))


def test_letterbox_scale_and_padding() -> None:
    pytest.importorskip("cv2")
    img = np.full((540, 960, 3), 200, np.uint8)
    canvas, r = detect.letterbox(img, (416, 416), 114)
    assert r == pytest.approx(416 / 960)
    assert canvas.shape == (416, 416, 3) and canvas[0, 0, 0] == 200 and canvas[-1, -1, 0] == 114


def test_yolox_on_a_real_frame() -> None:
    cv2 = pytest.importorskip("cv2")
    w = _weights()
    img_path = DATA / "video" / "images" / "solidWhiteRight.jpg"
    if not img_path.is_file():
        pytest.skip(f"still image absent: {img_path}")
    det = detect.make_detector(w, DetectorConfig())
    out = det(cv2.imread(str(img_path)))
    assert len(out) >= 2 and set(out.names()) <= {"car", "truck", "bus", "motorcycle"}
    # the red pickup at the left border, measured by hand: x 0-92, y 288-360 px
    best = int(np.argmax(out.score))
    assert out.xyxy[best].tolist() == pytest.approx([0, 288, 92, 362], abs=10)
    assert out.score[best] > 0.6
    # the dark car ahead in the second lane to the left: x 300-335, y 299-327 px
    ious = [_iou(b, np.array([300, 299, 335, 327])) for b in out.xyxy]
    assert max(ious) > 0.6
    # deterministic
    again = det(cv2.imread(str(img_path)))
    assert np.allclose(again.xyxy, out.xyxy)


def test_vehicle_classes_are_configurable() -> None:
    cv2 = pytest.importorskip("cv2")
    w = _weights()
    img = cv2.imread(str(DATA / "video" / "images" / "test1.jpg"))
    if img is None:
        pytest.skip("test1.jpg absent")
    assert len(detect.make_detector(w, DetectorConfig())(img)) >= 2
    assert len(detect.make_detector(w, DetectorConfig(classes=("bus",)))(img)) == 0


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def test_ultralytics_backend_without_the_extra_is_a_clear_error(tmp_path: Path) -> None:
    try:
        import ultralytics  # noqa: F401
    except ImportError:
        f = tmp_path / "yolov8n.pt"
        f.write_bytes(b"\0")
        with pytest.raises(ImportError, match=r"intentgate\[ultralytics\]"):
            detect.make_detector(f, DetectorConfig(backend="ultralytics"))
        pytest.skip("ultralytics not installed (optional AGPL extra); the clear error was checked")
    tflite = DATA / "weights" / "yolov8n_int8.tflite"
    if not tflite.is_file():
        pytest.skip("YOLOv8 weights absent")
    cv2 = pytest.importorskip("cv2")
    det = detect.make_detector(tflite, DetectorConfig(backend="ultralytics"))
    out = det(cv2.imread(str(DATA / "video" / "images" / "test1.jpg")))
    assert len(out) >= 1 and set(out.names()) <= {"car", "truck", "bus", "motorcycle"}
