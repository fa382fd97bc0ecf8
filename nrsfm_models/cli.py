"""Command line: ``nrsfm`` (or ``python -m nrsfm_models``) with subcommands

  train    train one configuration: ``--config NAME`` (a bundled config, e.g. akhter) or
           ``--config FILE.json``, ``--set key=value`` overrides,
           ``--resume`` (continue from the run folder's checkpoint), ``--until STEP``;
           runs unchanged under ``torchrun --nproc_per_node N`` (gloo on CPU, nccl on GPU)
  eval     score a run folder's model on its sequences (or on ``--sequence``), write plots
  demo     the main job: the full model against the C3DPO baseline and "without GPA" on a
           bundled real sequence, a metrics table and the plots
  ablate   the paper's ablation rows (Table 3) on bundled sequences
  accuracy the full model and the C3DPO baseline on the five Akhter sequences against BMM
  results  accuracy + ablate, written to docs/results.md (the one command behind that file)

Sequences (``--sequence``, ``--set sequence=...``) are files or bundled names: ``akhter_drink``
(the copies in bundled/npz), ``akhter2008/drink.mat``, ``cmu_mocap_bvh/scaled_131_01.bvh``.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, replace
from pathlib import Path

from . import experiments
from .config import TrainConfig, config_from_dict, load_config, parse_overrides
from .data.sequence import DataError
from .resources import PackageDataMissing

ROOT = Path(__file__).resolve().parents[1]


def config_from_args(args) -> TrainConfig:
    try:
        cfg = load_config(args.config) if args.config else TrainConfig()
        return config_from_dict(parse_overrides(args.set), cfg)
    except (FileNotFoundError, ValueError) as exc:  # a missing or malformed config: a message, no traceback
        raise SystemExit(str(exc)) from None


def _train(args) -> None:
    from .training import train

    cfg = config_from_args(args)
    result = train(cfg, progress=not args.quiet, resume=args.resume, until=args.until)
    if result:
        print(json.dumps({k: v for k, v in result.items() if k not in ("per_sequence",)}, indent=2))


def _eval(args) -> None:
    from .evaluation import report
    from .training import load_run, load_sequence, write_plots

    cfg, model = load_run(args.run)
    sequences = [load_sequence(p) for p in args.sequence or cfg.sequence_paths()]
    result = report(model, sequences, cfg.window)
    out = Path(args.out or args.run)
    out.mkdir(parents=True, exist_ok=True)
    (out / "eval_metrics.json").write_text(json.dumps(result, indent=2) + "\n")
    if not args.no_plots:
        write_plots(model, sequences[0], cfg.window, out)
    print(experiments.metrics_table(result["per_sequence"]))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="nrsfm", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train one configuration")
    t.add_argument("--config", help="a bundled config's name (e.g. akhter; a wrong name lists them) or a JSON "
                                    "file of TrainConfig fields")
    t.add_argument("--set", action="append", help="override one field, e.g. --set steps=500")
    t.add_argument("--resume", action="store_true", help="continue from out_dir/checkpoint.pt")
    t.add_argument("--until", type=int, help="stop (with a checkpoint) after this step")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    e = sub.add_parser("eval", help="score a trained run")
    e.add_argument("run", help="a run folder (config.json + model.pt or checkpoint.pt)")
    e.add_argument("--sequence", nargs="+", help="sequences to score instead of the run's own")
    e.add_argument("--out", help="folder for eval_metrics.json and the plots (default: the run folder)")
    e.add_argument("--no-plots", action="store_true")
    d = sub.add_parser("demo", help="the main job: full model vs baselines on a real sequence")
    d.add_argument("--steps", type=int, default=experiments.DEMO_STEPS)
    d.add_argument("--sequence", default=TrainConfig.sequence, help="a file or a bundled name (default %(default)s)")
    d.add_argument("--out-dir", default="runs/demo")
    for name, helptext, steps in (("ablate", "the paper's ablation rows on bundled sequences", experiments.ABLATION_STEPS),
                                  ("accuracy", "full model and C3DPO on the Akhter sequences vs BMM", experiments.ACCURACY_STEPS),
                                  ("results", "accuracy + ablate into docs/results.md", None)):
        a = sub.add_parser(name, help=helptext)
        if steps is not None:
            a.add_argument("--steps", type=int, default=steps)
        a.add_argument("--out-dir", default=f"runs/{name}")
        a.add_argument("--workers", type=int, default=2, help="runs at a time, one CPU thread each")
        if name == "results":
            a.add_argument("--results", default=str(ROOT / "docs" / "results.md"), help="the file to update")
        if name == "accuracy":
            for key, value in experiments.ACCURACY_WINDOWS.items():
                a.add_argument(f"--{key}", type=int, default=value, help=f"training {key} (default {value})")
    args = parser.parse_args(argv)
    try:
        _run(args)
    except (DataError, PackageDataMissing) as exc:  # an unknown sequence, a bad file, a broken install: a message
        raise SystemExit(str(exc)) from None


def _run(args) -> None:
    if args.command == "train":
        _train(args)
    elif args.command == "eval":
        _eval(args)
    elif args.command == "demo":
        experiments.demo(args.steps, args.sequence, args.out_dir)
    elif args.command == "ablate":
        print(experiments.ablate(args.steps, args.out_dir, args.workers))
    elif args.command == "accuracy":
        windows = {k: getattr(args, k) for k in experiments.ACCURACY_WINDOWS}
        print(experiments.accuracy(args.steps, args.out_dir, args.workers, windows))
    else:
        experiments.write_results(args.out_dir, Path(args.results), args.workers)


if __name__ == "__main__":
    main(sys.argv[1:])
