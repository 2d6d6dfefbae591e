"""``intentgate perceive`` and ``intentgate bench perception``.

>>> import argparse
>>> p = argparse.ArgumentParser(); sub = p.add_subparsers()
>>> register(sub)
>>> a = p.parse_args(["perceive", "clip.mp4", "--out", "perc"])
>>> a.weights.endswith("yolox_nano.onnx"), a.detector
(True, 'yolox-onnx')
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

from .config import PERCEPTION_V2, PRESETS, PerceptionConfig

#: Default detector weights, relative to the working directory (the shared data beside the repo).
DEFAULT_WEIGHTS = str(Path("..") / "shared" / "data" / "weights" / "yolox_nano.onnx")
#: Default YOLOv8n weights of the optional ultralytics comparison in ``bench perception``.
DEFAULT_ULTRALYTICS_WEIGHTS = str(Path("..") / "shared" / "data" / "weights" / "yolov8n_int8.tflite")


def _add_common(p: argparse.ArgumentParser) -> None:
    from .detect import detector_names

    p.add_argument("video", help="dashcam video file (or a folder of frames)")
    p.add_argument("--preset", default="v2", choices=sorted(PRESETS),
                   help="frozen perception preset the other options override (default: %(default)s; v1 = the "
                        "first release's bottom-centre lateral, border `during` at any range, 0.6 s lateral rate)")
    p.add_argument("--weights", default=DEFAULT_WEIGHTS,
                   help="detector weights file (default: %(default)s, relative to the working directory)")
    p.add_argument("--detector", default=PERCEPTION_V2.detector.backend, choices=list(detector_names()),
                   help="detector backend (default: %(default)s)")
    p.add_argument("--camera-height", type=float, default=PERCEPTION_V2.camera.height_m,
                   help="camera height above the road, m (default: %(default)s)")
    p.add_argument("--hfov", type=float, default=PERCEPTION_V2.camera.hfov_deg,
                   help="horizontal field of view, deg (default: %(default)s); ignored with --fx")
    p.add_argument("--fx", type=float, default=None,
                   help="focal length, px, intrinsics instead of --hfov (default: from --hfov)")
    p.add_argument("--cx", type=float, default=None, help="principal-point column, px (default: image centre)")
    p.add_argument("--ego-speed", type=float, default=PERCEPTION_V2.descriptors.ego_speed_mps,
                   help="nominal ego speed written to the descriptors, m/s (default: %(default)s)")
    p.add_argument("--lane-order", type=int, choices=(1, 2), default=PERCEPTION_V2.lanes.order,
                   help="lane fit order: 1 straight, 2 second order (default: %(default)s)")
    p.add_argument("--threads", type=int, default=PERCEPTION_V2.detector.threads,
                   help="detector threads (default: %(default)s)")
    p.add_argument("--fps", type=float, default=None,
                   help="override the video frame rate, frames/s (default: the file's rate)")
    p.add_argument("--max-frames", type=int, default=None,
                   help="stop after this many frames (default: all; 100 in bench perception)")


def config_from_args(args: argparse.Namespace) -> PerceptionConfig:
    """A new frozen config from the command-line overrides (its hash changes with them)."""
    c = PRESETS[getattr(args, "preset", "v2")]
    return c.replace(
        detector=dataclasses.replace(c.detector, backend=args.detector, threads=args.threads),
        lanes=dataclasses.replace(c.lanes, order=args.lane_order),
        camera=dataclasses.replace(c.camera, height_m=args.camera_height, hfov_deg=args.hfov, fx=args.fx,
                                   cx=args.cx),
        descriptors=dataclasses.replace(c.descriptors, ego_speed_mps=args.ego_speed),
    )


def _parse_frames(s: str | None) -> tuple[int, ...] | None:
    if not s:
        return None
    try:
        return tuple(int(v) for v in s.split(",") if v.strip())
    except ValueError:
        raise ValueError(f"--figure-frames must be comma-separated frame indices, got {s!r}") from None


def cmd_perceive(args: argparse.Namespace) -> int:
    from .detect import make_detector
    from .pipeline import FrameSource, perceive

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file; give a folder")
    if args.json and Path(args.json).is_dir():
        raise ValueError(f"--json {args.json} is a folder; give a file path")
    if args.max_frames is not None and args.max_frames < 1:
        raise ValueError(f"--max-frames must be >= 1, got {args.max_frames}")
    cfg = config_from_args(args)  # bad --fx / --ego-speed / --camera-height: a clear ValueError
    source = FrameSource.open(args.video, args.fps)  # clear errors before the weights are loaded
    weights = Path(args.weights)
    if not weights.is_file():
        raise FileNotFoundError(f"detector weights not found: {weights} (pass --weights PATH)")
    try:
        detector = make_detector(weights, cfg.detector)
    except ImportError as exc:  # an optional backend that is not installed: a clear message, no traceback
        print(f"intentgate: error: {exc}", file=sys.stderr)
        return 2
    progress = not args.quiet and sys.stderr.isatty()
    result = perceive(source, detector, cfg, args.out, figures=not args.no_figures, video=not args.no_video,
                      figure_frames=_parse_frames(args.figure_frames), progress=progress,
                      max_frames=args.max_frames)
    if result.truncated:
        print(f"intentgate: warning: {args.video}: decoding stopped after {result.frames} of "
              f"{result.frames_expected or '?'} frames (truncated or damaged file); the descriptors cover "
              f"those frames only", file=sys.stderr)
    if result.unreadable_frames:
        print(f"intentgate: warning: {args.video}: {result.unreadable_frames} image(s) could not be decoded "
              f"(kept as frames without detections)", file=sys.stderr)
    text = json.dumps(result.to_json(), indent=2, allow_nan=False)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")
    if not args.quiet:
        print(format_summary(result.to_json()))
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from .bench import format_bench, run_bench

    if not Path(args.weights).is_file():
        raise FileNotFoundError(f"detector weights not found: {args.weights} (pass --weights PATH)")
    res = run_bench(args.video, args.weights, config_from_args(args), frames=args.max_frames or 100,
                    repeats=args.repeats, compare_ultralytics=not args.no_ultralytics,
                    ultralytics_weights=args.ultralytics_weights)
    print(format_bench(res))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0


def format_summary(r: dict[str, Any]) -> str:
    """Human summary of `perceive`: frames, lanes, tracks, fps and where the outputs are."""
    fps = r["stage_fps"]
    lw = f"{r['lane_width_m']:.2f} m" if r.get("lane_width_m") is not None else "n/a"
    out = Path(r["descriptors_path"]).parent
    return (f"perceived {Path(r['video']).name}: {r['frames']} frames at {r['fps_video']:.1f} fps, lane fits "
            f"{100 * r['lane_fit_rate']:.0f} %, lane width {lw}, horizon {r['horizon_px']:.0f} px, "
            f"{r['tracks']} tracks, {r['detections']} detections ({r['detector']})\n"
            f"speed: {fps['total']:.1f} fps end to end (detect {fps['detect']:.1f}, track {fps['track']:.1f}, "
            f"lanes {fps['lanes']:.1f} fps)\n"
            f"wrote {r['descriptors_path']}, {out / 'summary.json'} and the pictures in {out}/")


def register(subparsers: Any) -> None:
    """Add ``perceive`` to the top-level command parser."""
    p = subparsers.add_parser(
        "perceive", help="monocular perception: video → descriptors.jsonl, overlay figures, annotated MP4",
        description="Detect, track, fit lanes and the ground plane on a dashcam clip; write per-frame "
                    "descriptors (JSON Lines) and pictures to --out, a summary to --json.")
    _add_common(p)
    p.add_argument("--out", required=True, help="output folder (descriptors.jsonl, figures, annotated.mp4)")
    p.add_argument("--json", default=None, help="write the summary JSON here (default: not written)")
    p.add_argument("--figure-frames", default=None,
                   help="comma-separated frame indices for the overlay figure (default: one per third)")
    p.add_argument("--no-figures", action="store_true", help="skip the overlay figures")
    p.add_argument("--no-video", action="store_true", help="skip the annotated MP4 (H.264)")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no summary on stdout")
    p.set_defaults(func=cmd_perceive)


def register_bench(bench_subparsers: Any) -> None:
    """Add ``bench perception`` to the benchmark parser."""
    p = bench_subparsers.add_parser(
        "perception", help="per-stage and end-to-end frames per second of the perception stack",
        description="Time lanes, detect, track and descriptors per frame on a clip; print medians.")
    _add_common(p)
    p.add_argument("--repeats", type=int, default=3, help="passes over the frames (default: %(default)s)")
    p.add_argument("--ultralytics-weights", default=DEFAULT_ULTRALYTICS_WEIGHTS,
                   help="YOLOv8n weights for the ultralytics track() comparison, run when the optional extra is "
                        "installed (default: %(default)s)")
    p.add_argument("--no-ultralytics", action="store_true", help="skip the ultralytics comparison")
    p.add_argument("--json", default=None, help="write the result JSON here (default: not written)")
    p.set_defaults(func=cmd_bench, max_frames=100)
