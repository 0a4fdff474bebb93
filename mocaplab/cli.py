"""The ``mocaplab`` command: ``new``, ``synth``, ``demo`` and ``bench``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .errors import MocaplabError

#: The benchmarks ``mocaplab bench`` runs (the keys of ``mocaplab.bench.BENCHES``, named here
#: so that ``--help`` lists them without importing every benchmark).
BENCH_STAGES = ("synth", "calib", "lsm", "surface", "track", "body", "fit", "loading", "engine")

__all__ = ["main"]


def _cmd_synth(args) -> int:
    from data_synth import load_config, preset, synthesize
    from data_synth.studio import describe

    cfg = preset(args.preset, seed=args.seed)
    if args.config:
        cfg = load_config(args.config, cfg)
    ds = synthesize(args.dir, cfg, progress=not args.quiet, overwrite=args.overwrite)
    print(describe(ds))
    print(f"written to {ds.root}")
    return 0


def _cmd_new(args) -> int:
    from .dataset import create_dataset

    _, notes = create_dataset(
        args.dataset, args.frames, calibration=args.calibration or (), names=args.names,
        rig=args.rig, interlaced=args.interlaced, first_field=args.first_field, fps=args.fps,
        bar_length=args.bar_length, focal=args.focal, name=args.name, copy=args.copy,
        overwrite=args.overwrite)
    for line in notes:
        print(line)
    return 0


def _cmd_bench(args) -> int:
    from .bench import format_table, run_bench

    results = run_bench(args.stage, args.dataset)
    if args.json:
        print(json.dumps(results[0] if len(results) == 1 else results, indent=2))
    else:
        print(format_table(results))
    return 0


def _cmd_demo(args) -> int:
    from .report import run_demo

    report = run_demo(Path(args.out), preset=args.preset, seed=args.seed, dataset=args.dataset,
                      timeout=args.timeout)
    print(f"report: {report}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mocaplab", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    n = sub.add_parser("new", help="write dataset.json for your own recording, by looking into "
                       "its videos or image folders")
    n.add_argument("dataset", help="dataset folder (made if missing)")
    n.add_argument("--frames", nargs="+", required=True, metavar="PATH",
                   help="one video or image folder per camera, of the subject")
    n.add_argument("--calibration", nargs="+", metavar="PATH",
                   help="the reference-bar recording, one per camera in the same order")
    n.add_argument("--names", nargs="+", metavar="NAME",
                   help="camera names (default: the files' names)")
    n.add_argument("--rig", help="calibration.toml (anipose, Pose2Sim) or rig.json of these "
                   "cameras, written as rig.json")
    n.add_argument("--interlaced", type=int, choices=[0, 1], metavar="PARITY",
                   help="the frames are interlaced; process the field of this parity (0 or 1)")
    n.add_argument("--first-field", type=int, choices=[0, 1], help="the field exposed first")
    n.add_argument("--fps", type=float, help="frames per second (default: the videos')")
    n.add_argument("--bar-length", type=float, metavar="M", help="reference bar length, metres")
    n.add_argument("--focal", type=float, metavar="PX",
                   help="focal length guess for the calibration, pixels")
    n.add_argument("--name", help="dataset name (default: the folder's)")
    n.add_argument("--copy", action="store_true",
                   help="copy the files into the dataset (default: refer to them where they are)")
    n.add_argument("--overwrite", action="store_true", help="replace an existing dataset.json")
    n.set_defaults(func=_cmd_new)

    s = sub.add_parser("synth", help="synthesize a studio dataset with full ground truth")
    s.add_argument("dir", help="dataset folder to create")
    s.add_argument("--preset", default="default", choices=["default", "small", "photo"])
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--config", help="TOML file overriding studio parameters")
    s.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    s.set_defaults(func=_cmd_synth)

    d = sub.add_parser("demo", help="synthesize, run every stage and write an HTML report")
    d.add_argument("--out", default="runs/demo", help="output folder (default runs/demo)")
    d.add_argument("--preset", default="default", choices=["default", "small", "photo"])
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--dataset", help="use this dataset folder instead of synthesizing one")
    d.add_argument("--timeout", type=int, default=900,
                   help="seconds a notebook cell may run before the demo stops it (default 900)")
    d.set_defaults(func=_cmd_demo)

    b = sub.add_parser("bench", help="measure a stage against ground truth and peers")
    b.add_argument("stage", help=f"one of {', '.join(BENCH_STAGES)}, or all")
    b.add_argument("--dataset", help="studio dataset folder (default: the default preset)")
    b.add_argument("--json", action="store_true", help="print the JSON form")
    b.set_defaults(func=_cmd_bench)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except MocaplabError as e:
        print(f"mocaplab {args.command}: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
