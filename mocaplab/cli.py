"""The mocaplab command: new, synth, run, demo and bench.

Every subcommand's --help says what it does and lists its flags; the README
(section Commands) documents the same flags.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

from .errors import MocaplabError

#: The benchmarks ``mocaplab bench`` runs (the keys of ``mocaplab.bench.BENCHES``, named here
#: so that ``--help`` lists them without importing every benchmark).
BENCH_STAGES = ("synth", "calib", "lsm", "surface", "track", "body", "fit", "loading", "engine")

#: The stages ``mocaplab run`` knows, in the order they run.
RUN_STAGES = ("calibration", "surface", "tracking", "fitting")

__all__ = ["build_parser", "main", "open_scheduler"]

_DESCRIPTION = """Measure people from synchronized video: calibrate the cameras, measure dense
surfaces, track them and fit a body model.

Run "mocaplab COMMAND --help" for a command's flags."""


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
        overwrite=args.overwrite, bit_depth=args.bit_depth)
    for line in notes:
        print(line)
    return 0


def _cmd_bench(args) -> int:
    from .bench import format_table, run_bench

    results = run_bench(args.stage, args.dataset)
    if args.json:
        results = [json_form(r) for r in results]
        print(json.dumps(results[0] if len(results) == 1 else results, indent=2))
    else:
        print(format_table(results))
    return 0


FIGURE_KEYS = ("name", "value", "unit", "goal", "met", "note")
"""The keys every figure of ``bench --json`` has (``null`` where there is nothing to say);
``peer`` is there only where a peer was measured beside it."""


def json_form(result: dict) -> dict:
    """A benchmark result with every figure holding every key of :data:`FIGURE_KEYS`."""
    figures = [{**{k: f.get(k) for k in FIGURE_KEYS}, **({"peer": f["peer"]} if f.get("peer")
                                                        else {})}
               for f in result.get("figures", [])]
    return {**result, "figures": figures}


def open_scheduler(scheduler: str):
    """The executor the stages run on, as a context manager.

    ``"serial"`` gives ``None`` (everything in this process), ``"processes"``
    a pool of one worker process per core, each running the compiled kernels
    on its share of the cores; any other string (a Dask scheduler address
    ``tcp://HOST:PORT``, ``"local"``) goes to the distributed engine
    (:func:`mocaplab.engine.open_executor`, which opens all of them).
    """
    from .engine import open_executor

    return open_executor(scheduler)


def _cmd_run(args) -> int:
    from .report import run_stages

    stages = RUN_STAGES if args.stages is None else tuple(args.stages)
    with open_scheduler(args.scheduler) as executor:
        index = run_stages(args.dataset, stages, explicit=args.stages is not None,
                           executor=executor, out=args.out, frames=tuple(args.frames),
                           force=args.force, progress=not args.quiet)
    print(f"report: {index}")
    return 0


def _cmd_demo(args) -> int:
    from .report import run_demo

    report = run_demo(Path(args.out), preset=args.preset, seed=args.seed, dataset=args.dataset,
                      timeout=args.timeout, progress=not args.quiet)
    print(f"report: {report}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mocaplab", description=_DESCRIPTION,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    n = sub.add_parser("new", help="write dataset.json for your own recording",
                       description="Write dataset.json for your own recording by looking into "
                       "its videos or image folders (one per camera): frame counts, sizes, "
                       "frame rate. The files are referred to where they are unless --copy.")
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
    n.add_argument("--bit-depth", type=int, choices=[8, 10, 12, 14, 16],
                   help="significant bits of 16-bit image files (12: values 0..4095); "
                   "default: found from each folder's first, middle and last images")
    n.add_argument("--name", help="dataset name (default: the folder's)")
    n.add_argument("--copy", action="store_true",
                   help="copy the files into the dataset (default: refer to them where they are)")
    n.add_argument("--overwrite", action="store_true", help="replace an existing dataset.json")
    n.set_defaults(func=_cmd_new)

    s = sub.add_parser("synth", help="synthesize a studio dataset with full ground truth",
                       description="Synthesize a studio dataset (a textured walker seen by a "
                       "calibrated rig, a reference-bar sequence) with its full ground truth.")
    s.add_argument("dir", help="dataset folder to create")
    s.add_argument("--preset", default="default", choices=["default", "small", "photo"],
                   help="studio preset (default: default, 30 interlaced frames of 768x576; "
                   "small: a few seconds to make; photo: photographic textures)")
    s.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    s.add_argument("--config", help="TOML file overriding studio parameters")
    s.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    s.set_defaults(func=_cmd_synth)

    r = sub.add_parser("run", help="run the stages on a dataset and write an HTML report",
                       description="Run the chosen stages on a dataset (made with mocaplab new or "
                       "mocaplab synth), in order, and write an HTML report of their precision "
                       "figures, coverage, survival and fit residuals. A rerun resumes: a stage "
                       "whose inputs and settings are unchanged is not computed again. Stops "
                       "with a non-zero exit when a stage produces nothing (no points, no "
                       "trajectories).")
    r.add_argument("dataset", help="dataset folder (with dataset.json)")
    r.add_argument("--stages", nargs="+", choices=RUN_STAGES, metavar="STAGE",
                   help=f"stages to run, among {', '.join(RUN_STAGES)} (default: all of them; "
                   "calibration is skipped when the dataset has a rig.json and no bar "
                   "recording, fitting when there is no clicks.json)")
    r.add_argument("--scheduler", default="serial", metavar="serial|processes|tcp://HOST:PORT",
                   help="where the stages' work runs: serial (this process, the default), "
                   "processes (one worker process per core) or a Dask scheduler address")
    r.add_argument("--frames", nargs="+", type=int, default=[0], metavar="K",
                   help="frames whose surface is measured (default 0; tracking starts at the "
                   "first)")
    r.add_argument("--out", metavar="DIR", help="report folder (default DATASET/report)")
    r.add_argument("--force", action="store_true",
                   help="compute every chosen stage again, even when its saved result is up to "
                   "date")
    r.add_argument("--quiet", action="store_true", help="no progress bars")
    r.set_defaults(func=_cmd_run)

    d = sub.add_parser("demo", help="synthesize the studio, run every stage and notebook, write "
                       "the HTML report",
                       description="Synthesize the default studio dataset (kept while its "
                       "parameters are unchanged), execute every notebook on it and write "
                       "OUT/report/index.html: the figures measured against the studio's truth "
                       "beside their goals, a picture per stage, the notebooks as HTML and the "
                       "exports. A rerun skips what is up to date.")
    d.add_argument("--out", default="runs/demo", metavar="DIR",
                   help="output folder (default runs/demo)")
    d.add_argument("--preset", default="default", choices=["default", "small", "photo"],
                   help="studio preset to synthesize (default: default)")
    d.add_argument("--seed", type=int, default=0, help="random seed of the studio (default 0)")
    d.add_argument("--dataset", help="use this dataset folder instead of synthesizing one")
    d.add_argument("--timeout", type=int, default=900,
                   help="seconds a notebook cell may run before the demo stops it (default 900)")
    d.add_argument("--quiet", action="store_true", help="no progress bars")
    d.set_defaults(func=_cmd_demo)

    b = sub.add_parser("bench", help="measure a stage against the studio's ground truth and peers",
                       description="Measure a stage against the studio's ground truth (and a "
                       "peer where one overlaps) and print its figures beside their goals. "
                       f"Benchmarks: {', '.join(BENCH_STAGES)}, or all of them.")
    b.add_argument("stage", metavar="STAGE", help=f"one of {', '.join(BENCH_STAGES)}, or all")
    b.add_argument("--dataset", help="studio dataset folder (default: the default preset)")
    b.add_argument("--json", action="store_true",
                   help="print JSON: every figure with name, value, unit, goal, met and note "
                   "(null where there is none), and peer where one was measured")
    b.set_defaults(func=_cmd_bench)
    return p


def cli_words(message: str) -> str:
    """An error message as the command line says it: ``--overwrite`` for ``overwrite=True``."""
    message = re.sub(r"\(pass --overwrite on the command line, overwrite=True in Python\)",
                     "(pass --overwrite to replace it)", message)
    message = re.sub(r"overwrite=True,? or --overwrite,? ", "--overwrite ", message)
    return message.replace("overwrite=True", "--overwrite")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except MocaplabError as e:
        print(f"mocaplab {args.command}: {cli_words(str(e))}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
