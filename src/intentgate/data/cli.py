"""``intentgate corpus build|stats|gallery`` and ``intentgate bench corpus``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from .corpus import (
    ENGINES,
    CorpusError,
    build_corpus,
    corpus_stats,
    format_composition,
    format_table,
    windows_per_second,
)


def _build(args: argparse.Namespace) -> int:
    readers = tuple(args.readers.split(",")) if args.readers else None
    try:
        rep = build_corpus(Path(args.data), Path(args.out), engine=args.engine, workers=args.workers,
                           strict=args.strict, readers=readers, quiet=args.quiet)
    except CorpusError as exc:
        print(f"intentgate corpus build: {exc}", file=sys.stderr)
        return 1
    for f, reason in rep.skipped:
        print(f"skipped {f}: {reason}", file=sys.stderr)
    print(f"wrote {rep.out}: {rep.windows} windows, {rep.scenes} scenes, {rep.interactions} interactions "
          f"in {rep.seconds:.1f} s ({windows_per_second(rep):.0f} windows/s, engine {args.engine})")
    print(format_table(rep.out))
    return 0


def _stats(args: argparse.Namespace) -> int:
    if args.json and Path(args.json).is_dir():
        raise ValueError(f"--json {args.json} is a folder; give a file path")
    stats = corpus_stats(Path(args.corpus))
    print(format_table(Path(args.corpus)))
    print(f"scenes {stats['scenes']} (train {len(stats['split']['train_scenes'])}, "
          f"val {len(stats['split']['val_scenes'])}), tracks {stats['tracks']}, "
          f"interactions {stats['interactions']}, nominal scenes {stats['nominal_scenes']}, "
          f"schema {stats['schema_version']}, config {stats['config_hash']}")
    print(f"positive (block/merge) tracks {stats['positive_tracks']}, pseudo-ego scenes "
          f"{stats['pseudo_ego_scenes']}, duplicates dropped {stats['duplicate_scenes']}, scenes merged into "
          f"another's split (shared traffic) {stats['merged_scenes']}")
    print(format_composition(stats["split_by_source"]))
    if args.json:
        Path(args.json).write_text(json.dumps(stats, indent=2) + "\n")
    return 0


def _gallery(args: argparse.Namespace) -> int:
    from .gallery import GalleryConfig, GalleryError, build_gallery, build_window_gallery

    try:
        gcfg = GalleryConfig(per_cell=args.per_cell, seed=args.seed, columns=args.columns, dpi=args.dpi,
                             sources=tuple(args.sources.split(",")) if args.sources else (),
                             labels=tuple(args.labels.split(",")) if args.labels else ())
        if args.window:
            paths = build_window_gallery(Path(args.corpus), Path(args.out), Path(args.data), args.window, gcfg,
                                         log=None if args.quiet else print)
            print(f"wrote {len(paths)} window panels to {args.out}")
            return 0
        paths = build_gallery(Path(args.corpus), Path(args.out), Path(args.data), gcfg,
                              log=None if args.quiet else print)
    except GalleryError as exc:
        print(f"intentgate corpus gallery: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {len(paths)} gallery grids to {args.out}")
    return 0


def _bench(args: argparse.Namespace) -> int:
    """Build the corpus with each engine, print windows/s for each and their ratio, and compare the engines'
    outputs byte for byte (the SHA-256 of every data file the manifest lists); exit 1 when they differ."""
    import tempfile

    from .readers import discover_all
    from .store import CONTENT_KEY

    items = discover_all(Path(args.data))
    if args.limit:
        items = items[: args.limit]
    out: dict[str, Any] = {}
    digests: dict[str, dict[str, str]] = {}
    engines = args.engines.split(",")
    for i, engine in enumerate(engines):
        name = engine if engines.count(engine) == 1 else f"{engine}#{engines[:i + 1].count(engine)}"
        with tempfile.TemporaryDirectory() as tmp:
            rep = build_corpus(Path(args.data), Path(tmp), engine=engine, workers=args.workers, items=items,
                               quiet=True)
            digests[name] = dict(json.loads((Path(tmp) / "manifest.json").read_text())[CONTENT_KEY])
        out[name] = {"windows": rep.windows, "seconds": round(rep.seconds, 3),
                     "windows_per_s": round(windows_per_second(rep), 1), "content_sha256": digests[name]}
        print(f"{name:>6}: {rep.windows} windows in {rep.seconds:.2f} s = "
              f"{windows_per_second(rep):.0f} windows/s ({args.workers} workers, {len(items)} files)")
    if "local" in out and "ray" in out:
        print(f"ray / local throughput: {out['ray']['windows_per_s'] / out['local']['windows_per_s']:.2f}")
    first, *rest = digests
    differ = sorted({name for e in rest for name in digests[first].keys() | digests[e].keys()
                     if digests[first].get(name) != digests[e].get(name)})
    out["identical"] = not differ
    if rest:
        print(f"outputs {'identical' if not differ else 'DIFFER'} across {', '.join(digests)}"
              + (f": {', '.join(differ)}" if differ else " (SHA-256 of every data file)"))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0 if not differ else 1


def register(sub: Any) -> None:
    """Add ``corpus build`` and ``corpus stats`` to the top-level subparsers."""
    p = sub.add_parser("corpus", help="build / inspect the rule-labelled interaction corpus (docs/spec.md §3)")
    csub = p.add_subparsers(dest="corpus_command", metavar="ACTION", required=True)
    b = csub.add_parser("build", help="read every dataset under DATA and write the corpus",
                        description="Read scenarionet / av2 / commonroad / kitti data under DATA, label "
                                    "windows (docs/spec.md §3), mine interactions and write Parquet + manifest.")
    b.add_argument("data", help="data folder (e.g. ../shared/data)")
    b.add_argument("--out", required=True, help="corpus folder to write")
    b.add_argument("--engine", choices=ENGINES, default="local",
                   help="local process pool or Ray tasks (default: %(default)s)")
    b.add_argument("--workers", type=int, default=None, help="processes / Ray CPUs (default: all cores)")
    b.add_argument("--strict", action="store_true", help="fail (write nothing) on any bad file or track")
    b.add_argument("--readers", default=None, help="comma-separated reader names (default: all)")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.set_defaults(func=_build)
    s = csub.add_parser("stats", help="print the label distribution of a corpus",
                        description="Print the label table of a corpus and optionally write its stats JSON.")
    s.add_argument("corpus", help="corpus folder")
    s.add_argument("--json", default=None, help="write the stats JSON here (default: not written)")
    s.set_defaults(func=_stats)
    from .gallery import GalleryConfig

    gd = GalleryConfig()
    g = csub.add_parser("gallery", help="bird's-eye PNG grids of random windows per source × label",
                        description="For each source × label of CORPUS, draw random windows (ego and agent over "
                                    "t … t + 2 s, lane lines, the label and the quantities that decided it) "
                                    "from the scenes re-read via the data files its manifest lists.",
                        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    g.add_argument("corpus", help="corpus folder (with manifest.json)")
    g.add_argument("--out", default="gallery", help="folder for the PNGs (<source>__<label>.png)")
    g.add_argument("--data", default="../shared/data", help="data folder the corpus was built from")
    g.add_argument("--per-cell", type=int, default=gd.per_cell, help="windows per source × label grid")
    g.add_argument("--seed", type=int, default=gd.seed, help="seed of the window draw (same seed, same pictures)")
    g.add_argument("--columns", type=int, default=gd.columns, help="panels per row")
    g.add_argument("--dpi", type=int, default=gd.dpi, help="PNG resolution")
    g.add_argument("--sources", default="", help="comma-separated sources to draw (default: all)")
    g.add_argument("--labels", default="", help="comma-separated labels to draw (default: all)")
    g.add_argument("--window", action="append", default=[], metavar="SOURCE/SCENE/AGENT@T",
                   help="draw this window instead of random ones (repeatable; AGENT may be an id prefix), e.g. "
                        "scenarionet-nuscenes/scene-0061/22907d34@11.0")
    g.add_argument("--quiet", action="store_true", help="do not print each written file")
    g.set_defaults(func=_gallery)


def register_bench(sub: Any) -> None:
    """Add ``bench corpus``: corpus-build throughput, local vs Ray."""
    p = sub.add_parser("corpus", help="corpus-build throughput (windows/s), local vs Ray",
                       description="Build the corpus with each engine into a temp dir and report windows/s.")
    p.add_argument("data", help="data folder (e.g. ../shared/data)")
    p.add_argument("--workers", type=int, default=2, help="processes / Ray CPUs (default: %(default)s)")
    p.add_argument("--engines", default="local,ray", help="comma-separated engines to time (default: %(default)s)")
    p.add_argument("--limit", type=int, default=0, help="only the first N files, 0 = all (default: %(default)s)")
    p.add_argument("--json", default=None, help="write results JSON here (default: not written)")
    p.set_defaults(func=_bench)
