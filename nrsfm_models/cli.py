"""Command line: ``nrsfm`` (or ``python -m nrsfm_models``) with subcommands

  reconstruct  your own 2-D tracks in, a 3-D reconstruction (.npz) out: with a trained run
               (``--model RUN_DIR``), or training one on the tracks first
  baseline     the same with a classical method, no training: ``--method bmm`` (Dai et al.'s
               block matrix method, CVPR 2012; complete tracks, frames in temporal order)
  combine      several reconstructions of the same tracks (runs from different seeds) into
               one: each point's depth combined, each frame's disagreement reported
  train    train one configuration: ``--config NAME`` (a bundled config, e.g. akhter) or
           ``--config FILE.json``, ``--set key=value`` overrides,
           ``--resume`` (continue from the run folder's checkpoint), ``--until STEP``;
           runs unchanged under ``torchrun --nproc_per_node N`` (gloo on CPU, nccl on GPU)
  eval     score a run folder's model on its sequences (or on ``--sequence``), write plots
  demo     the main job: the full model against the C3DPO baseline and "without GPA" on a
           bundled real sequence, a metrics table and the plots
  ablate   the paper's ablation rows (Table 3) on bundled sequences
  accuracy the full model and the C3DPO baseline on the five Akhter sequences against BMM, with
           the 64-frame windows once tuned on them (docs/results.md keeps it, labelled tuned)
  unseen   the paper's "all" and "unseen" rows (Table 2): Akhter leave-one-out, CMU 131_01 -> 131_02
  results  the accuracy protocol (protocol.py: the default configuration chosen on development
           data, then three seeds on the Akhter sequences against BMM and zero depth) and the
           seeded ablation, written to docs/results.md (about 3.5 hours on 2 cores from nothing; finished
           runs in --out-dir are reused)

Sequences (``--sequence``, ``--set sequence=...``) are files or bundled names: ``akhter_drink``
(the copies in bundled/npz), ``akhter2008/drink.mat``, ``cmu_mocap_bvh/scaled_131_01.bvh``.
Mistakes (a bad setting, file or folder) print one line and exit with status 2; ``--debug``
shows the traceback. Training uses 1 CPU thread unless ``--threads`` says otherwise.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import experiments
from .config import TrainConfig, config_from_dict, help_text, load_config, parse_overrides
from .errors import ConfigError, Interrupted, UserError

ROOT = Path(__file__).resolve().parents[1]
USER_ERROR = 2  # argparse's status for a bad command line: the same family of mistake
INTERRUPTED = 130  # the shell's status for a Ctrl-C'd program

INPUT_FORMATS = """input formats (missing points: NaN in x or y, or a 0 in the mask):
  .npz   W (F, P, 2), optional mask (F, P), optional ground truth S (F, P, 3)
  .csv   header frame,point,x,y[,visible]; one row per observed point, numbered from 0
  .json  C3DPO keypoints: [{"kp_loc": 2 x P, "kp_vis": P, ...}, ...], one sequence
  .mat   Akhter et al.'s MoCap files (W 2F x P, S 3F x P)
  .bvh   CMU mocap, with seeded synthetic cameras"""

RECONSTRUCT_EPILOG = INPUT_FORMATS + """

output (.npz; F frames, P points; input units, camera frame of the input):
  S (F, P, 3)            the reconstruction: S[..., :2] is the input at observed points, z the
                         depth (centred per frame; its sign is NRSfM's ambiguity)
  W (F, P, 2), mask      the input, NaN where missing
  rotations (F, 3, 3)    per-frame camera rotations
  reprojection_error (F) mean distance of the observed points to the model's reprojection
  scale (F), centroid (F, 2)  the per-window normalisation that was undone
  frame_signs (F), frame_sign_rule  each frame's depth sign after the window chain and the
                         rule that gave it (--frame-signs; factorisation falls back to
                         mean_shape where BMM cannot run)
optional: --csv (frame,point,X,Y,Z,observed), --png (front and side view of one frame),
--animation (.gif, or .mp4 with ffmpeg; needs matplotlib)
"""


def config_from_args(args) -> TrainConfig:
    cfg = load_config(args.config) if args.config else TrainConfig()
    return config_from_dict(parse_overrides(args.set), cfg)


def _set_threads(args) -> None:
    import torch

    if args.threads < 1:
        raise ConfigError(f"--threads must be >= 1 (got {args.threads})")
    torch.set_num_threads(args.threads)


def _train(args) -> None:
    from .training import train

    cfg = config_from_args(args)
    _set_threads(args)
    result = train(cfg, progress=not args.quiet, resume=args.resume, until=args.until, overwrite=args.overwrite)
    if result:
        print(json.dumps({k: v for k, v in result.items() if k not in ("per_sequence", "tracks_fingerprints")}, indent=2))


def _add_frame_signs(p) -> None:
    from .evaluation import DEFAULT_FRAME_SIGNS, FRAME_SIGN_RULES

    p.add_argument("--frame-signs", choices=FRAME_SIGN_RULES, default=DEFAULT_FRAME_SIGNS,
                   help="each frame's depth sign: factorisation = the sign BMM's reconstruction of the same tracks gives "
                        "it (complete tracks only; otherwise mean_shape), mean_shape = the sign that fits the "
                        "sequence's GPA mean shape, none = the window chain's (default %(default)s)")
    _add_depth_spread(p)


def _add_depth_spread(p) -> None:
    from .evaluation import DEFAULT_DEPTH_SPREAD, DEPTH_SPREAD_RULES

    p.add_argument("--depth-spread", choices=DEPTH_SPREAD_RULES, default=DEFAULT_DEPTH_SPREAD,
                   help="each frame's depth magnitude: sequence = scaled by one factor to the magnitude of BMM's depth "
                        "of the same tracks, frame = one factor per frame, none = the model's own "
                        "(default %(default)s)")


def _eval(args) -> None:
    from . import atomic
    from .evaluation import report
    from .reconstruct import missing_points_warning
    from .training import load_run, load_sequence, write_plots

    cfg, model = load_run(args.run)
    sequences = [load_sequence(p) for p in args.sequence or cfg.sequence_paths()]
    for seq in sequences if args.sequence else ():
        warning = missing_points_warning(cfg, seq)
        if warning:
            print(f"{seq.name}: {warning}", file=sys.stderr)
    result = report(model, sequences, min(cfg.window, *(s.n_frames for s in sequences)), dilation=cfg.dilation,
                    frame_signs=args.frame_signs, depth_spread=args.depth_spread)
    out = Path(args.out or args.run)
    out.mkdir(parents=True, exist_ok=True)
    atomic.write_json(out / "eval_metrics.json", result)
    if not args.no_plots:
        write_plots(model, sequences[0], cfg.window, out, dilation=cfg.dilation)
    print(experiments.metrics_table(result["per_sequence"]))


def _reconstruct(args) -> None:
    import time

    import numpy as np

    from . import atomic
    from .protocol_stability import FINALISTS, choose_by_agreement
    from .reconstruct import save_reconstruction
    from .seed_ensemble import combined_export
    from .training import load_sequence

    out = Path(args.out)
    if out.suffix != ".npz":
        raise ConfigError(f"--out must name an .npz file (got {out})")
    _check_reconstruct_options(args)
    _set_threads(args)
    sequence = load_sequence(args.tracks)
    started = time.perf_counter()
    if args.model:
        groups = {None: [Path(m) for m in args.model]}
    else:
        base = Path(args.run_dir or out.with_name(out.stem + "_run"))
        groups = {finalist: [_train_for_reconstruction(args, sequence, base if finalist is None else
                                                       base / experiments._slug(finalist), seed, finalist)
                             for seed in args.seeds or [None]]
                  for finalist in (FINALISTS if args.finalists else [None])}
    reconstructions = {name: [_reconstructed(args, sequence, d) for d in dirs] for name, dirs in groups.items()}
    out.parent.mkdir(parents=True, exist_ok=True)
    if len(groups) == 1 and len(groups[None]) == 1:
        result = reconstructions[None][0]
        save_reconstruction(out, result, args.tracks, groups[None][0])
        error = result["reprojection_error"]
        print(f"wrote {out}: S {result['S'].shape}, mean reprojection error {error[error == error].mean():.4g} "
              f"(input units), {time.perf_counter() - started:.0f} s")
        print(str(result["frame_signs_summary"]))
    else:
        for name, dirs in groups.items():
            for run_dir, one in zip(dirs, reconstructions[name]):
                print(f"{run_dir}: {one['frame_signs_summary']}")
        combinations = {name: combined_export(recs) for name, recs in reconstructions.items()}
        chosen = choose_by_agreement({name: c["disagreement"] for name, c in combinations.items()})
        if len(combinations) > 1:
            for name, combination in combinations.items():
                print(f"{name}: its seeds' disagreement {np.nanmean(combination['disagreement']):.3f} (mean over the "
                      f"frames){'  <- chosen: the least' if name == chosen else ''}")
        result = combinations[chosen]
        extra = {} if chosen is None else {"finalist": np.array(chosen)}
        atomic.save_npz(out, **result, **extra, source=np.array(str(args.tracks)),
                        sources=np.array([str(d) for d in groups[chosen]]))
        print(f"wrote {out}: S {result['S'].shape}, the {result['ensemble_rule']} of {len(groups[chosen])} runs' "
              f"depths{'' if chosen is None else f' ({chosen})'}, {time.perf_counter() - started:.0f} s")
        _print_combination(result)
    _write_views(args, sequence, result["S"], result["mask"])


def _check_reconstruct_options(args) -> None:
    if args.model and (args.config or args.set or args.steps or args.max_seconds or args.seeds or args.finalists):
        raise ConfigError("--config, --set, --steps, --max-seconds, --seeds and --finalists train a model; with --model "
                          "there is nothing to train (give --model several run folders to combine them)")
    if args.seeds is not None and len(set(args.seeds)) != len(args.seeds):
        raise ConfigError(f"--seeds must not repeat a seed (got {args.seeds})")
    if args.finalists and (args.config or not args.seeds or len(args.seeds) < 2):
        raise ConfigError("--finalists trains each of the protocol's finalists with every seed of --seeds (give at "
                          "least two) and keeps the one whose seeds agree best; it takes no --config")


def _train_for_reconstruction(args, sequence, folder: Path, seed, finalist) -> Path:
    """Trains one model for ``nrsfm reconstruct`` into ``folder`` (or ``folder/seed<N>``): the
    TrainConfig defaults (the protocol's, issue 13) or --config, the finalist's keys, --steps,
    --set, the seed."""
    from .protocol import DEV_CANDIDATES
    from .reconstruct import auto_window
    from .training import train

    run_dir = folder if seed is None else folder / f"seed{seed}"
    cfg = load_config(args.config) if args.config else TrainConfig()
    values = {"sequence": str(Path(args.tracks)) if Path(args.tracks).is_file() else args.tracks,
              "out_dir": str(run_dir), **(DEV_CANDIDATES[finalist] if finalist else {}),
              **({"steps": args.steps} if args.steps else {}), **parse_overrides(args.set),
              **({} if seed is None else {"seed": seed})}
    cfg = auto_window(config_from_dict(values, cfg), sequence.n_frames)
    print(f"training {cfg.steps} steps on {sequence.name} ({sequence.n_frames} frames, {sequence.n_points} points), "
          f"seed {cfg.seed}{f', {finalist}' if finalist else ''}, into {run_dir}"
          + (f", at most {args.max_seconds:.0f} s" if args.max_seconds else ""), file=sys.stderr)
    train(cfg, progress=not args.quiet, overwrite=args.overwrite, max_seconds=args.max_seconds)
    return run_dir


def _reconstructed(args, sequence, run_dir: Path) -> dict:
    from .reconstruct import missing_points_warning, reconstruct_tracks
    from .training import load_run

    cfg, model = load_run(run_dir)
    if model.predictor.n_points != sequence.n_points:
        raise ConfigError(f"the model in {run_dir} takes {model.predictor.n_points} points; {args.tracks} has "
                          f"{sequence.n_points}")
    warning = missing_points_warning(cfg, sequence) if args.model else None
    if warning:
        print(f"{run_dir}: {warning}" if len(args.model) > 1 else warning, file=sys.stderr)
    return reconstruct_tracks(model, sequence, cfg.window, dilation=cfg.dilation, frame_signs=args.frame_signs,
                              depth_spread=args.depth_spread)


def _write_views(args, sequence, S, mask) -> None:
    from . import export
    from .plots import sequence_edges

    edges = sequence_edges(sequence)
    if args.csv:
        export.write_csv(args.csv, S, mask)
        print(f"wrote {args.csv}")
    if args.png and export.write_png(args.png, S, edges):
        print(f"wrote {args.png}")
    if args.animation and export.write_animation(args.animation, S, edges):
        print(f"wrote {args.animation}")


BASELINE_EPILOG = INPUT_FORMATS + """

BMM needs every point in every frame (no missing points) and the frames in temporal order (the
sign of each camera is fixed against the previous frame's).

--K: the number of basis shapes. Default: the smallest K whose rank-3K truncation of the
centred tracks leaves at most 0.1 % of their Frobenius norm (no ground truth used), at most
what the tracks allow (3K <= min(2F, P - 1), 5K(K+1)/2 <= 2F).

output (.npz; F frames, P points; input units, camera frame of the input):
  S (F, P, 3)            the reconstruction: x, y are the input up to reprojection_error (BMM
                         truncates its shapes to K bases), z the depth (centred per frame; its
                         global sign is NRSfM's ambiguity)
  S_world (F, P, 3)      the same shapes in BMM's own world frame: S = S_world @ rotations^T + centroid
  W (F, P, 2), mask      the input
  rotations (F, 3, 3)    per-frame camera rotations
  reprojection_error (F) mean distance of the input points to the reconstruction's x, y
  scale (F), centroid (F, 2)  the normalisation that was undone (one scale for the sequence)
  K, converged           the rank used; whether every iterative step met its tolerance
With ground truth in the tracks (.npz S, Akhter .mat), the Akhter/Dai metric and e3D are printed.
optional: --csv, --png, --animation as for reconstruct
"""


def _baseline(args) -> None:
    import time
    import warnings

    import numpy as np

    from . import atomic, export, metrics
    from .baselines.bmm import RANK_RESIDUAL, BMMNotConverged, bmm
    from .plots import sequence_edges
    from .data.tracks import load_sequence

    out = Path(args.out)
    if out.suffix != ".npz":
        raise ConfigError(f"--out must name an .npz file (got {out})")
    if args.K is not None and args.K < 1:
        raise ConfigError(f"--K must be >= 1 (got {args.K})")
    sequence = load_sequence(args.tracks)
    started = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", BMMNotConverged)
        result = bmm(sequence, args.K)
    for w in caught:
        print(f"nrsfm baseline: warning: {w.message}", file=sys.stderr)
    seconds = time.perf_counter() - started
    how = "--K" if args.K is not None else f"default: rank-3K residual <= {RANK_RESIDUAL:.1%}"
    print(f"BMM on {sequence.name} ({sequence.n_frames} frames, {sequence.n_points} points), K = {result.K} ({how}), "
          f"{seconds:.1f} s{'' if result.converged else ', NOT CONVERGED (see the warnings)'}", file=sys.stderr)
    F = sequence.n_frames
    offset = np.concatenate([result.centroid, np.zeros((F, 1))], 1)[:, None]
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic.save_npz(out, S=result.S + offset, S_world=result.S_world, W=sequence.W, mask=sequence.mask,
                    rotations=result.rotations, reprojection_error=result.reprojection_error,
                    scale=np.full(F, result.diagnostics["scale"]), centroid=result.centroid, K=np.array(result.K),
                    converged=np.array(result.converged), source=np.array(str(args.tracks)),
                    model=np.array(f"bmm K={result.K}"))
    error = result.reprojection_error
    print(f"wrote {out}: S {result.S.shape}, mean reprojection error {error.mean():.4g} (input units)")
    if sequence.S is not None:
        akhter = metrics.akhter_error(result.S, sequence.S)
        line = (f"against the ground truth: Akhter/Dai {akhter:.4f} (camera frame), "
                f"e3D {metrics.e3d(result.S, sequence.S, 'orthogonal'):.4f} (per-frame orthogonal alignment)")
        if "S_world" in sequence.extras:  # Akhter et al.'s files: also Dai et al.'s own protocol
            line += f", Akhter/Dai {metrics.akhter_error(result.S_world, sequence.extras['S_world']):.4f} (world frame)"
        print(line)
    edges = sequence_edges(sequence)
    S = result.S + offset
    if args.csv:
        export.write_csv(args.csv, S, sequence.mask)
        print(f"wrote {args.csv}")
    if args.png and export.write_png(args.png, S, edges):
        print(f"wrote {args.png}")
    if args.animation and export.write_animation(args.animation, S, edges):
        print(f"wrote {args.animation}")


def _choose_seed(args) -> None:
    from .seed_selection import choose

    picked = choose(args.runs)
    values = picked["nuclear"]
    for run, value in values.items():
        print(f"{value:.4f}  {run}{'  <- lowest nuclear term' if run == picked['chosen'] else ''}")
    # nine development seeds showed the lowest term to be no better than chance among seeds that
    # did not fail, and the failed ones ending apart above the rest: so the command shows the gap
    ordered = sorted(values.values())
    if len(ordered) > 1:
        gaps = [high - low for low, high in zip(ordered, ordered[1:])]
        widest = max(range(len(gaps)), key=gaps.__getitem__)
        above = len(ordered) - 1 - widest
        print(f"The widest gap between consecutive terms is {gaps[widest]:.4f}, with {above} run(s) above it (all "
              f"span {ordered[-1] - ordered[0]:.4f}). In the runs measured so far, seeds whose terms ended a few "
              "hundredths above the rest had failed; among the rest the lowest term was no better than chance "
              "(docs/results.md, \"The seed rule with nine seeds\").")


def _combine(args) -> None:
    import numpy as np

    from . import atomic
    from .reconstruct import load_reconstruction
    from .seed_ensemble import combined_export

    out = Path(args.out)
    if out.suffix != ".npz":
        raise ConfigError(f"--out must name an .npz file (got {out})")
    if len(args.reconstructions) < 2:
        raise ConfigError("combine needs at least two reconstructions of the same tracks")
    result = combined_export([load_reconstruction(p) for p in args.reconstructions], args.rule)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic.save_npz(out, **result, sources=np.array([str(p) for p in args.reconstructions]))
    print(f"wrote {out}: S {result['S'].shape}, the {args.rule} of {len(args.reconstructions)} reconstructions' depths")
    _print_combination(result)


def _print_combination(result: dict) -> None:
    import numpy as np

    disagreement, members, n = result["disagreement"], result["members"], len(result["member_signs"])
    mirrored = (result["member_signs"] < 0).mean(1)
    print("frames turned to the common sign, per input: " + ", ".join(f"{m:.1%}" for m in mirrored))
    defined = disagreement[~np.isnan(disagreement)]  # inf stays: runs spread about a zero combined depth
    if defined.size:
        print(f"disagreement (the inputs' depth spread over the combined depth's, per frame): median "
              f"{np.median(defined):.3f}, worst {defined.max():.3f} at frame {int(np.nanargmax(disagreement))}")
    if (members < n).any():
        print(f"warning: {int((members < n).sum())} frame(s) combine fewer inputs (some input was not finite there); "
              f"{int((members == 0).sum())} have none and stay NaN", file=sys.stderr)


def _add_training_options(p, resume: bool = True) -> None:
    p.add_argument("--config", help="a bundled config's name (e.g. akhter, paper; a wrong name lists them) or a JSON "
                                    "file of config keys (below)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override one config key, e.g. --set steps=500")
    if resume:
        p.add_argument("--resume", action="store_true", help="continue from out_dir/checkpoint.pt")
        p.add_argument("--until", type=int, help="stop (with a checkpoint) after this step")
    p.add_argument("--overwrite", action="store_true", help="replace the run folder's files (otherwise a non-empty "
                                                            "run folder is an error)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_common(p) -> None:
    p.add_argument("--threads", type=int, default=1, help="CPU threads for PyTorch (default 1: fastest for this model "
                                                          "size on a shared machine, README)")


def parser() -> argparse.ArgumentParser:
    top = argparse.ArgumentParser(prog="nrsfm", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = top.add_subparsers(dest="command", required=True)
    raw = argparse.RawDescriptionHelpFormatter
    r = sub.add_parser("reconstruct", help="2-D tracks in, a 3-D reconstruction out", formatter_class=raw,
                       description="Reconstruct 3-D from 2-D tracks (F frames, P points). With --model, a trained run "
                                   "folder's model; without it, train one on the tracks first (the TrainConfig defaults, which "
                                   "docs/results.md reports, or --config; --steps and --max-seconds set the budget).",
                       epilog=RECONSTRUCT_EPILOG)
    r.add_argument("tracks", help="the 2-D tracks (.npz, .csv, .json, .mat, .bvh; below)")
    r.add_argument("--out", required=True, help="the reconstruction .npz to write")
    r.add_argument("--model", nargs="+", help="a trained run folder (config.json + model.pt or checkpoint.pt); "
                                              "several: their reconstructions combined (as nrsfm combine)")
    r.add_argument("--seeds", type=int, nargs="+", help="without --model: train one model per seed (into "
                                                        "<run-dir>/seed<N>) and combine their reconstructions "
                                                        "(as nrsfm combine; docs/results.md, \"Combining the seeds\")")
    r.add_argument("--finalists", action="store_true",
                   help="with --seeds: train each of the protocol's finalists (protocol_stability.FINALISTS) with "
                        "every seed and keep the combination of the one whose seeds disagree least (docs/results.md, "
                        "\"The finalist whose seeds agree best\"; twice the training)")
    r.add_argument("--run-dir", help="where to train without --model (default: <out>_run beside --out)")
    r.add_argument("--steps", type=int, help="training steps (default: the config's)")
    r.add_argument("--max-seconds", type=float, help="stop training after this much time and use its checkpoint")
    r.add_argument("--csv", help="also write frame,point,X,Y,Z,observed rows")
    r.add_argument("--png", help="also write a front and side view of the middle frame")
    r.add_argument("--animation", help="also write a .gif (or .mp4) of the moving skeleton")
    _add_frame_signs(r)
    _add_training_options(r, resume=False)
    _add_common(r)
    b = sub.add_parser("baseline", help="2-D tracks in, a classical (untrained) 3-D reconstruction out",
                       formatter_class=raw, epilog=BASELINE_EPILOG,
                       description="Reconstruct 3-D from complete 2-D tracks with a classical NRSfM method: bmm = Dai, "
                                   "Li and He, 'A Simple Prior-free Method for Non-Rigid Structure-from-Motion "
                                   "Factorization', CVPR 2012 (docs/nrsfm.md).")
    b.add_argument("tracks", help="the 2-D tracks (.npz, .csv, .json, .mat, .bvh) or a bundled name (akhter_drink)")
    b.add_argument("--method", choices=("bmm",), default="bmm", help="the method (default %(default)s)")
    b.add_argument("--K", type=int, help="the number of basis shapes (default: from the data, below)")
    b.add_argument("--out", required=True, help="the reconstruction .npz to write")
    b.add_argument("--csv", help="also write frame,point,X,Y,Z,observed rows")
    b.add_argument("--png", help="also write a front and side view of the middle frame")
    b.add_argument("--animation", help="also write a .gif (or .mp4) of the moving skeleton")
    t = sub.add_parser("train", help="train one configuration", formatter_class=raw,
                       epilog="config keys (JSON in --config files, or --set KEY=VALUE), with defaults:\n" + help_text()
                       + "\n\n" + INPUT_FORMATS + "\n\nA run checkpoints every checkpoint_every steps, every "
                       "checkpoint_seconds, and on Ctrl-C / SIGTERM; --resume continues it.")
    _add_training_options(t)
    _add_common(t)
    e = sub.add_parser("eval", help="score a trained run")
    e.add_argument("run", help="a run folder (config.json + model.pt or checkpoint.pt)")
    e.add_argument("--sequence", nargs="+", help="sequences to score instead of the run's own")
    e.add_argument("--out", help="folder for eval_metrics.json and the plots (default: the run folder)")
    e.add_argument("--no-plots", action="store_true")
    _add_frame_signs(e)
    c = sub.add_parser("choose-seed", help="of runs that differ only in the seed, their final nuclear terms (no ground "
                                           "truth): a failed seed's tends to end apart above the rest",
                       description="Of finished runs of one configuration trained from different seeds, print each "
                                   "one's logged nuclear term and mark the lowest. In the runs measured so far, terms "
                                   "ending apart above the rest belonged to failed seeds, and among the rest the lowest "
                                   "was no better than chance (nine seeds on each development take: "
                                   "seed_selection.py, docs/results.md).")
    c.add_argument("runs", nargs="+", help="run folders (config.json + log.csv) that differ only in the seed")
    from .seed_ensemble import DEFAULT_RULE, ENSEMBLE_RULES

    m = sub.add_parser("combine", help="reconstructions of the same tracks (e.g. from several seeds) into one",
                       description="Combine reconstructions (nrsfm reconstruct's .npz) of the same tracks, e.g. from "
                                   "runs that differ only in their seed: each input is turned to a common depth sign "
                                   "(whole, then frame by frame), then each point's depth is combined; x, y stay the "
                                   "input's. On the development takes and the Akhter sequences the mean of three "
                                   "seeds scored below the seeds' own mean error on every sequence "
                                   "(seed_ensemble.py, docs/results.md).",
                       epilog="The .npz holds S, W, mask, scale, centroid as the inputs had them, and member_signs "
                              "(N, F) the sign each input's frame was given, members (F,) how many inputs were finite "
                              "there, disagreement (F,) the inputs' RMS depth spread about the combined depth over its "
                              "RMS (high: the inputs disagree, trust the frame less), ensemble_rule, sources.")
    m.add_argument("reconstructions", nargs="+", help="two or more reconstruction .npz files of the same tracks")
    m.add_argument("--out", required=True, help="the combined reconstruction .npz to write")
    m.add_argument("--rule", choices=ENSEMBLE_RULES, default=DEFAULT_RULE,
                   help="how each point's depth is combined (default %(default)s, chosen on the development takes)")
    d = sub.add_parser("demo", help="the main job: full model vs baselines on a real sequence")
    d.add_argument("--steps", type=int, default=experiments.DEMO_STEPS)
    d.add_argument("--sequence", default=TrainConfig.sequence, help="a file or a bundled name (default %(default)s)")
    d.add_argument("--out-dir", default="runs/demo")
    _add_common(d)
    for name, helptext, steps in (("ablate", "the paper's ablation rows on bundled sequences", experiments.ABLATION_STEPS),
                                  ("accuracy", "full model and C3DPO on the Akhter sequences vs BMM", experiments.ACCURACY_STEPS),
                                  ("unseen", "the paper's all / unseen rows (Table 2)", experiments.ACCURACY_STEPS),
                                  ("results", "the protocol and the seeded ablation into docs/results.md", None)):
        a = sub.add_parser(name, help=helptext)
        if steps is not None:
            a.add_argument("--steps", type=int, default=steps)
        a.add_argument("--out-dir", default=f"runs/{name}")
        a.add_argument("--workers", type=int, default=2, help="runs at a time, one CPU thread each")
        if name == "results":
            a.add_argument("--results", default=str(ROOT / "docs" / "results.md"), help="the file to update")
        if name == "unseen":
            a.add_argument("--seeds", type=int, nargs="+", default=[0],
                           help="train every model once per seed; the table gives mean ± std (default 0)")
            _add_depth_spread(a)
        if name in ("accuracy", "unseen"):
            windows = experiments.ACCURACY_WINDOWS if name == "accuracy" else experiments.DEFAULT_WINDOWS
            for key, value in windows.items():
                a.add_argument(f"--{key}", type=int, default=value, help=f"training {key} (default {value})")
    for p in sub.choices.values():
        p.add_argument("--debug", action="store_true", help="show the traceback of an error")
    return top


def main(argv=None) -> None:
    args = parser().parse_args(argv)
    try:
        _run(args)
    except Interrupted as exc:
        if args.debug:
            raise
        print(f"nrsfm: stopped: {exc}", file=sys.stderr)
        raise SystemExit(INTERRUPTED) from None
    except (UserError, OSError, FloatingPointError) as exc:
        # a user's mistake (a setting, a file, a folder; a diverged run): one line, no traceback
        if args.debug:
            raise
        print(f"nrsfm {args.command}: error: {exc}", file=sys.stderr)
        raise SystemExit(USER_ERROR) from None


def _run(args) -> None:
    if args.command == "reconstruct":
        _reconstruct(args)
    elif args.command == "baseline":
        _baseline(args)
    elif args.command == "train":
        _train(args)
    elif args.command == "eval":
        _eval(args)
    elif args.command == "choose-seed":
        _choose_seed(args)
    elif args.command == "combine":
        _combine(args)
    elif args.command == "demo":
        _set_threads(args)
        experiments.demo(args.steps, args.sequence, args.out_dir)
    elif args.command == "ablate":
        print(experiments.ablate(args.steps, args.out_dir, args.workers))
    elif args.command == "accuracy":
        windows = {k: getattr(args, k) for k in experiments.ACCURACY_WINDOWS}
        print(experiments.accuracy(args.steps, args.out_dir, args.workers, windows))
    elif args.command == "unseen":
        windows = {k: getattr(args, k) for k in experiments.DEFAULT_WINDOWS}
        print(experiments.unseen(args.steps, args.out_dir, args.workers, windows, tuple(args.seeds),
                                 depth_spread=args.depth_spread))
    else:
        experiments.write_results(args.out_dir, Path(args.results), args.workers)


if __name__ == "__main__":
    main(sys.argv[1:])
