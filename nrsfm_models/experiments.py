"""The project's fixed experiments: the demo (the main job), the ablation table, the accuracy
table against BMM, and docs/results.md built from the last two. Each experiment is a list of
TrainConfig variants trained with one budget; every table names its metrics and budget."""
from __future__ import annotations

import json
import os
import platform
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from .config import TrainConfig

DEMO_STEPS, ABLATION_STEPS, ACCURACY_STEPS = 1000, 1500, 3000

# What every experiment shares unless it says otherwise: the TrainConfig defaults (the
# protocol's choice), logged less often. Tables run before session 12 used beta = 1 and say so
# in their budget lines; the paper's |S^|_* / F with beta = 0.1 flattens depth and lets its
# sign drift between windows (docs/results.md; its row is in the ablation table).
BASE = replace(TrainConfig(), log_every=100)
DEFAULT_WINDOWS = {"window": BASE.window, "stride": BASE.stride, "batch": BASE.batch, "dilation": BASE.dilation}

C3DPO_BASELINE = {"use_gpa": False, "use_context": False, "use_nuclear": False, "use_canonicalization": True}
DEMO_RUNS = {
    "full model (context + GPA + nuclear)": {},
    "C3DPO baseline (predictor + canonicalisation loss)": C3DPO_BASELINE,
    "without GPA layer": {"use_gpa": False},
}
ABLATIONS = {
    "Ours (full)": {},
    "all-one series vector": {"all_one_series": True},
    "w/o GPA layer": {"use_gpa": False},
    "w/o context layer": {"use_context": False},
    "w/o nuclear norm": {"use_nuclear": False},
    "Ours Canonical (C3DPO canonicalisation loss, no GPA)": {"use_gpa": False, "use_canonicalization": True},
    "Ours Mean (mean-shape loss, no GPA)": {"use_gpa": False, "mean_loss_weight": 1.0},
    "Ours PRN (PRN gradient, VJP form)": {"gpa_backward": "prn_vjp"},
    "Ours with the paper's nuclear term (`‖Ŝ‖_* / F`, beta 0.1)": {"nuclear_scale_free": False, "beta": 0.1},
    "C3DPO baseline (no context, no GPA)": C3DPO_BASELINE,
}
# Bundled sequence names (resources.py). The CMU one is the BVH itself (every 4th frame, seeded
# trajectory cameras: training.load_sequence), not its npz copy with one fixed camera.
ABLATION_SEQUENCES = ("akhter_drink", "akhter_pickup", "cmu_mocap_bvh/scaled_131_01.bvh")
AKHTER = ("drink", "pickup", "yoga", "stretch", "dance")
# The accuracy runs use 64-frame windows (stride 16, 8 windows a step: the same 512 frames a
# step as the ablation's 16 x 32). With 32 frames the depth sign of yoga and stretch drifts
# between segments of about 35 frames, which one global alignment cannot undo (docs/results.md).
ACCURACY_WINDOWS = {"window": 64, "stride": 16, "batch": 8}
BMM = {"drink": 0.0266, "pickup": 0.1731, "yoga": 0.1150, "stretch": 0.1034, "dance": 0.1864}  # Dai et al. 2012
# the K (basis shapes) Dai et al. hand-picked per sequence for those numbers (their code's NRSFM_example.m), and
# the sequence whose score they take in the camera frame (rotStruct = 1: dance has one fixed camera)
BMM_K = {"drink": 12, "pickup": 12, "yoga": 10, "stretch": 11, "dance": 10}
BMM_ROTATION = {"drink": 0.0071, "pickup": 0.1210, "yoga": 0.0883, "stretch": 0.0676}  # their rotation errors, same K
BMM_CAMERA_FRAME = ("dance",)
# The paper's "unseen" setting (its Table 2): the model is amortised, so a model trained on some
# sequences of a skeleton reconstructs another one without retraining. That needs the same
# points in the same order. Of the Akhter sequences with 41 points, pickup and yoga share one
# order and stretch has the same markers in another (data/correspondence.py: it is reordered
# into pickup's, MARKER_ORDERS); drink matches none consistently. CMU subject 131's two BVH
# takes share one skeleton by construction. Members of MARKER_ORDERS are trained and scored
# from a reordered copy (unseen_member).
UNSEEN_GROUPS = (("akhter_pickup", "akhter_yoga", "akhter_stretch"),
                 ("cmu_mocap_bvh/scaled_131_01.bvh", "cmu_mocap_bvh/scaled_131_02.bvh"))


def measured_bmm(name: str, K: int = None, **options) -> dict:
    """Our BMM (nrsfm_models.baselines.bmm) on the bundled Akhter sequence ``name`` (one of
    AKHTER), scored two ways with the Akhter/Dai metric: ``akhter_error`` as the deep model's
    rows are (camera-frame reconstruction against camera-frame ground truth) and
    ``akhter_error_dai`` as Dai et al. scored BMM (their world frame against the world-frame
    ground truth; camera frame for dance). ``K``: default_rank's choice when None (no ground
    truth used). A column of measured BMM numbers beside the published ``BMM``."""
    import warnings

    from . import metrics
    from .baselines.bmm import BMMNotConverged, bmm
    from .data.tracks import load_sequence

    sequence = load_sequence(f"akhter2008/{name}.mat")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BMMNotConverged)  # reported in the returned "converged"
        result = bmm(sequence, K, **options)
    world = sequence.extras["S_world"]
    dai_pred = result.S if name in BMM_CAMERA_FRAME else result.S_world
    return {"K": result.K, "akhter_error": metrics.akhter_error(result.S, sequence.S),
            "akhter_error_dai": metrics.akhter_error(dai_pred, world),
            "e3d_orthogonal": metrics.e3d(result.S, sequence.S, "orthogonal"),
            "camera_row_error": camera_row_error(result.rotations, sequence.cameras),
            "converged": result.converged, "seconds": result.diagnostics["seconds"], "diagnostics": result.diagnostics}


def camera_row_error(rotations, cameras) -> float:
    """Mean over frames of |R_i[:2] - C_i O|_F, the recovered camera rows (F, 3, 3) against the
    true ones (F, 2, 3) after the one O in O(3) that fits them best (a reflection allowed: the
    global depth ambiguity). Our diagnostic; Dai et al.'s "rotation error" comes from Akhter et
    al.'s compareRotations, whose definition we have not checked against this one."""
    rows = np.asarray(rotations)[:, :2]
    cameras = np.asarray(cameras)
    U, _, Vt = np.linalg.svd(np.einsum("fji,fjk->ik", cameras, rows))
    return float(np.linalg.norm(rows - cameras @ (U @ Vt), axis=(1, 2)).mean())


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in text.split(" (")[0]).strip("_").lower()


def run(overrides: dict, sequence: str, steps: int, out_dir: Path, progress: bool = True, reuse: bool = False) -> dict:
    """Trains one fixed-experiment run into ``out_dir`` (replacing what is there). With
    ``reuse``, a folder that already holds the finished run of exactly this configuration is
    read back instead (its metrics.json): an interrupted experiment continues where it stopped."""
    from .training import train

    cfg = replace(BASE, sequence=sequence, steps=steps, out_dir=str(out_dir), **overrides)
    if reuse:
        finished = finished_run(cfg)
        if finished is not None:
            return {**finished, "reused": True}
    return {**train(cfg, progress=progress, overwrite=True), "reused": False}  # rerunning replaces its runs


def finished_run(cfg: TrainConfig):
    """The metrics of the finished run of ``cfg`` in ``cfg.out_dir``, or None when the folder
    holds no finished run, one of another configuration (output-only keys aside), or one
    trained on other tracks than its sequence files hold now (a regenerated file, a changed
    loader; a run too old to record them counts as other tracks)."""
    from dataclasses import asdict

    from .config import saved_run_values
    from .models.onednn_linear import backend_here
    from .training import RESUME_FREE, load_sequence

    folder = Path(cfg.out_dir)
    try:
        saved = saved_run_values(json.loads((folder / "config.json").read_text()))
        metrics = json.loads((folder / "metrics.json").read_text())
    except (OSError, ValueError):
        return None
    # where torch lacks oneDNN an "onednn" run trains, and records itself, as "aten"
    wanted = {**asdict(cfg), "linear_backend": backend_here(cfg.linear_backend)}
    # out_dir names the folder being read, and sequence where its tracks lay: a results folder
    # moved or copied (its development takes inside it) is still the same run, and whether its
    # tracks are the ones the paths hold now is the fingerprints' question below
    same = all(saved.get(k) == v for k, v in wanted.items() if k not in RESUME_FREE | {"out_dir", "sequence"})
    if not (same and metrics.get("steps") == cfg.steps and (folder / "model.pt").is_file()):
        return None
    sequences = [load_sequence(p) for p in cfg.sequence_paths()]
    if metrics.get("tracks_fingerprints") != [s.tracks_fingerprint() for s in sequences]:
        return None
    return rescore(folder, metrics, sequences)


def rescore(folder: Path, metrics: dict, sequences: list) -> dict:
    """A finished run's metrics recomputed with the evaluation code of now (it may have changed
    since the run trained: a stitching or sign rule, a new metric); the training facts
    (train_seconds, steps) are kept. ``sequences``: the run's, as loaded now."""
    from .evaluation import report
    from .training import _summary, load_run

    cfg, model = load_run(folder)
    scores = report(model, sequences, cfg.window, dilation=cfg.dilation)
    return {**_summary(scores["per_sequence"]), "train_seconds": metrics.get("train_seconds"), "steps": cfg.steps,
            "tracks_fingerprints": metrics.get("tracks_fingerprints"), **scores}


BLAS_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _run_job(job: tuple) -> dict:
    torch.set_num_threads(1)  # one core per worker: the workers share the machine
    return run(*job[:4], progress=False, reuse=job[4])


# {run folder: (its training seconds, trained by this invocation rather than read back)} of
# every run_all job since the last reset: what `nrsfm results` reports as its cost from nothing
RUNS_SEEN: dict = {}


def _tally(jobs: list, results: list) -> list:
    for job, result in zip(jobs, results):
        folder = str(Path(job[3]).resolve())
        trained_before = RUNS_SEEN.get(folder, (0.0, False))[1]
        seconds = result.get("train_seconds")  # None: a run saved before the field existed
        RUNS_SEEN[folder] = (None if seconds is None else float(seconds), trained_before or not result.get("reused"))
    return results


def runs_cost(runs: dict, workers: int) -> str:
    """One sentence on the runs a block used: how many this invocation trained, and what all
    of them cost to train, summed and at ``workers`` at a time."""
    trained = sum(1 for _, now in runs.values() if now)
    minutes = sum(seconds for seconds, _ in runs.values() if seconds is not None) / 60
    untimed = sum(1 for seconds, _ in runs.values() if seconds is None)
    return (f"It used {len(runs)} runs, {trained} of them trained by this invocation and {len(runs) - trained} "
            f"read back; their own training times add up to {minutes:.0f} min, about {minutes / max(workers, 1):.0f} "
            f"min at {workers} at a time, which is what a run from nothing costs before evaluation (each time as "
            "measured when its run trained, beside whatever else ran then)"
            + (f"; {untimed} of the runs recorded no training time and are not in that sum, so it is too low."
               if untimed else "."))


def run_all(jobs: list, workers: int, reuse: bool = False) -> list:
    """Runs (overrides, sequence, steps, out_dir) jobs, ``workers`` at a time, each on one thread
    (deterministic per job whatever the pool size: CPU training here is thread-count
    sensitive only through float rounding). ``reuse``: see ``run``. Every job lands in RUNS_SEEN."""
    if workers <= 1:
        return _tally(jobs, [run(*job, progress=False, reuse=reuse) for job in jobs])
    import multiprocessing

    # NumPy's BLAS (BMM, the sign reference) reads its thread count when a worker imports it:
    # one thread each, or the workers' spinning BLAS threads outnumber the cores
    saved = {k: os.environ.get(k) for k in BLAS_THREAD_VARIABLES}
    os.environ.update({k: "1" for k in BLAS_THREAD_VARIABLES})
    try:
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            return _tally(jobs, pool.map(_run_job, [(*job, reuse) for job in jobs], chunksize=1))
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def metrics_table(per_sequence: dict) -> str:
    keys = ("mpjpe_best_flip", "stress", "e3d_flip", "e3d_rotation", "akhter_error", "reprojection")
    lines = ["| sequence | MPJPE (best flip) | Stress | e3D (flip) | e3D (rotation) | Akhter/Dai | reprojection |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for name, r in per_sequence.items():
        lines.append(f"| {name} | " + " | ".join(f"{r[k]:.4f}" if k in r else "n/a" for k in keys) + " |")
    return "\n".join(lines)


def demo(steps: int, sequence: str, out_dir: str) -> dict:
    print(f"NRSfM demo: {sequence}, {steps} training steps per model on {_threads(torch.get_num_threads())}; "
          "MPJPE and Stress in normalised units (per-window RMS 1), e3D and Akhter/Dai scale-free")
    rows = {}
    for name, overrides in DEMO_RUNS.items():
        print(f"- {name}", flush=True)
        rows[name] = run(overrides, sequence, steps, Path(out_dir) / _slug(name))
    lines = ["| model | MPJPE (best flip) | Stress | e3D (flip) | Akhter/Dai | train s |", "|---|---:|---:|---:|---:|---:|"]
    lines += [f"| {n} | {r['mpjpe_best_flip']:.4f} | {r['stress']:.4f} | {r['e3d_flip']:.4f} | {r['akhter_error']:.4f} "
              f"| {r['train_seconds']:.0f} |" for n, r in rows.items()]
    table = "\n".join(lines)
    print("\n" + table)
    print(f"\nplots: {Path(out_dir) / _slug(next(iter(DEMO_RUNS)))}/loss.png, reconstruction.png")
    (Path(out_dir) / "demo_metrics.md").write_text(table + "\n")
    return rows


def windows_text(windows: dict = None) -> str:
    """'16 windows of 32 frames (stride 8)', with the frames' spacing where it is not 1, for
    ``windows`` (keys batch, window, stride, dilation; BASE's where absent)."""
    w = {"batch": BASE.batch, "window": BASE.window, "stride": BASE.stride, "dilation": BASE.dilation, **(windows or {})}
    spacing = f" {w['dilation']} apart" if w["dilation"] != 1 else ""
    return f"{w['batch']} windows of {w['window']} frames{spacing} (stride {w['stride']})"


def _threads(n: int) -> str:
    return "1 CPU thread" if n == 1 else f"{n} CPU threads"


def _budget(steps: int, workers: int, windows: dict = None, seeds=None) -> str:
    """The runs' budget line; ``windows`` are the overrides the runs trained with (any config key,
    so that a caption never states a default the runs did not use)."""
    cfg = replace(BASE, **(windows or {}))
    seeds = (cfg.seed,) if seeds is None else tuple(seeds)
    seed_text = f"seed {seeds[0]}" if len(seeds) == 1 else f"seeds {', '.join(map(str, seeds))} (mean ± std)"
    return (f"{steps} steps, batch {windows_text(windows)}, Adam lr "
            f"{cfg.lr} x{cfg.lr_gamma} at {cfg.lr_milestones[0]:.0%} of the run, width {cfg.width}, K = {cfg.n_basis}, "
            f"alpha {cfg.alpha}, beta {cfg.beta} on the scale-free nuclear term, {seed_text}; "
            + (f"one CPU thread per run, {workers} runs at a time" if workers > 1 else _threads(torch.get_num_threads()))
            + f" on {os.cpu_count()} cores ({platform.machine()})")


def ablate(steps: int, out_dir: str, workers: int = 1) -> str:
    jobs = [(overrides, seq, steps, Path(out_dir) / Path(seq).stem / _slug(name))
            for seq in ABLATION_SEQUENCES for name, overrides in ABLATIONS.items()]
    print(f"ablate: {len(jobs)} runs of {steps} steps, {workers} at a time", flush=True)
    return ablation_table(run_all(jobs, workers), steps, workers)


def ablation_table(results: list, steps: int, workers: int) -> str:
    """The markdown tables of ``ablate``'s runs, in ABLATION_SEQUENCES x ABLATIONS order."""
    sections = [f"Budget per row: {_budget(steps, workers)}. MPJPE (best flip) and Stress in normalised units (per-window "
                "RMS of the 2-D points 1); Akhter/Dai metric scale-free. Every row is scored on its training sequence "
                "(NRSfM is unsupervised; the classical protocol). Bold: the best row of each column.", ""]
    results = iter(results)
    for seq in ABLATION_SEQUENCES:
        rows = {name: next(results) for name in ABLATIONS}
        best = {k: min(r[k] for r in rows.values()) for k in ("mpjpe_best_flip", "stress", "akhter_error")}
        cell = lambda r, k: f"**{r[k]:.4f}**" if r[k] == best[k] else f"{r[k]:.4f}"  # noqa: E731
        lines = [f"### {Path(seq).stem}", "", "| row | MPJPE (best flip) | Stress | Akhter/Dai | train s |",
                 "|---|---:|---:|---:|---:|"]
        lines += [f"| {name} | {cell(r, 'mpjpe_best_flip')} | {cell(r, 'stress')} | {cell(r, 'akhter_error')} | "
                  f"{r['train_seconds']:.0f} |" for name, r in rows.items()]
        sections += lines + [""]
    return "\n".join(sections)


def unseen(steps: int, out_dir: str, workers: int = 1, windows: dict = None, seeds=(0,), depth_spread: str = None) -> str:
    """The "all" and "unseen" rows of the paper's Table 2, with the accuracy runs' settings, for
    each group of UNSEEN_GROUPS: "all" is one model trained on the whole group and scored on each
    member; "unseen" is a model trained on the group without that member, scored on it. With
    several ``seeds`` every model is trained once per seed and the table gives mean ± std.
    ``depth_spread``: the evaluation's rule for the depth's magnitude (None: its default)."""
    from .evaluation import DEFAULT_DEPTH_SPREAD

    depth_spread = depth_spread or DEFAULT_DEPTH_SPREAD
    windows = DEFAULT_WINDOWS if windows is None else windows
    root = Path(out_dir)
    jobs, rows = [], []
    members = {name: unseen_member(name, root / "data") for group in UNSEEN_GROUPS for name in group}
    for seed in seeds:
        overrides = {**windows, "seed": seed}
        for group in UNSEEN_GROUPS:
            folder = _unseen_folder(root, group, seed)
            jobs.append((overrides, [members[s] for s in group], steps, folder / "all"))
            for held in group:
                rest = [members[s] for s in group if s != held]
                jobs.append((overrides, rest if len(rest) > 1 else rest[0], steps, folder / _without(held)))
    print(f"unseen: {len(jobs)} runs of {steps} steps, {workers} at a time", flush=True)
    run_all(jobs, workers, reuse=True)
    for group in UNSEEN_GROUPS:
        for held in group:
            folders = [_unseen_folder(root, group, seed) for seed in seeds]
            rows.append((members[held], [score_run(f / "all", members[held], depth_spread) for f in folders],
                         [score_run(f / _without(held), members[held], depth_spread) for f in folders]))
    table = unseen_table(rows, steps, workers, windows, seeds, depth_spread)
    if len(seeds) < 2:
        return table
    combined = []
    for group in UNSEEN_GROUPS:
        folders = [_unseen_folder(root, group, seed) for seed in seeds]
        for held in group:
            combined.append((members[held], score_combined([f / "all" for f in folders], members[held], depth_spread),
                             score_combined([f / _without(held) for f in folders], members[held], depth_spread)))
    return table + "\n\n" + combined_unseen_table(combined, seeds)


def score_combined(run_dirs, sequence: str, depth_spread: str = None) -> dict:
    """The metrics on one sequence of the runs in ``run_dirs`` (seeds of one configuration)
    combined into one reconstruction (seed_ensemble.py, its default rule)."""
    from .evaluation import DEFAULT_DEPTH_SPREAD, reconstruct_sequence, score
    from .seed_ensemble import combined_evaluation
    from .training import load_run, load_sequence

    seq, recs = load_sequence(sequence), []
    for run_dir in run_dirs:
        cfg, model = load_run(run_dir)
        recs.append(reconstruct_sequence(model, seq, cfg.window, dilation=cfg.dilation,
                                         depth_spread=depth_spread or DEFAULT_DEPTH_SPREAD))
    return score(combined_evaluation(recs), seq)


def combined_unseen_table(rows: list, seeds) -> str:
    """``rows``: (sequence, "all" metrics, "unseen" metrics) of the seeds combined."""
    from .seed_ensemble import DEFAULT_RULE

    lines = [f"The same models, the seeds ({', '.join(map(str, seeds))}) combined into one reconstruction per row "
             f"(`nrsfm combine`, the {DEFAULT_RULE} of their depths; seed_ensemble.py). Akhter/Dai; ratio = unseen / all.",
             "", "| sequence | all, combined | unseen, combined | ratio |", "|---|---:|---:|---:|"]
    for name, seen, held in rows:
        a, u = seen.get("akhter_error"), held.get("akhter_error")
        ratio = f"{u / a:.2f}" if a and u is not None else "n/a"
        lines.append(f"| {Path(name).stem} | {_cell([a] if a is not None else [])} | "
                     f"{_cell([u] if u is not None else [])} | {ratio} |")
    return "\n".join(lines)


def _unseen_folder(root: Path, group, seed: int) -> Path:
    """A group's run folders: seed 0 at the top (where single-seed runs have always been)."""
    folder = root / _slug(Path(group[0]).stem)
    return folder if seed == 0 else folder / f"seed{seed}"


def _without(held: str) -> str:
    return f"without_{_slug(Path(held).stem)}"


def unseen_member(name: str, folder: Path) -> str:
    """What an unseen group trains on and scores for the sequence ``name``: the name itself,
    or, for a sequence in another marker order (correspondence.MARKER_ORDERS), the path of a
    copy in its group's order written into ``folder`` (W, mask, S)."""
    from .data.correspondence import MARKER_ORDERS, reordered
    from .data.npz import save_npz_if_changed
    from .training import load_sequence

    if name not in MARKER_ORDERS:
        return name
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}_reordered.npz"
    save_npz_if_changed(reordered(load_sequence(name), MARKER_ORDERS[name]), path)
    return str(path)


def score_run(run_dir: Path, sequence: str, depth_spread: str = None) -> dict:
    """The metrics of a trained run's model on one sequence (trained on or not); ``depth_spread``
    the evaluation's rule for the depth's magnitude (None: its default)."""
    from .evaluation import DEFAULT_DEPTH_SPREAD, evaluate
    from .training import load_run, load_sequence

    cfg, model = load_run(run_dir)
    seq = load_sequence(sequence)
    return evaluate(model, [seq], cfg.window, dilation=cfg.dilation,
                    depth_spread=depth_spread or DEFAULT_DEPTH_SPREAD)[seq.name]


def unseen_table(rows: list, steps: int, workers: int, windows: dict, seeds=(0,), depth_spread: str = None) -> str:
    """``rows``: (sequence, "all" metrics, "unseen" metrics), each metrics one dict or a list
    of them (one per seed): then each cell is mean ± std and the ratio that of the means.
    ``depth_spread``: the rule the rows were scored with, named where it is not the default."""
    from .evaluation import DEFAULT_DEPTH_SPREAD

    depth = ("" if depth_spread in (None, DEFAULT_DEPTH_SPREAD) else
             f" Depth magnitude: `--depth-spread {depth_spread}` (BMM's, depth_spread.py; not the default).")
    keys = (("mpjpe_best_flip", "MPJPE (best flip)"), ("akhter_error", "Akhter/Dai"), ("e3d_flip", "e3D (flip)"))
    header = " | ".join(f"{label} all | {label} unseen | ratio" for _, label in keys)
    groups = "; ".join(" + ".join(Path(s).stem for s in g) for g in UNSEEN_GROUPS)
    lines = [f"Budget per model: {_budget(steps, workers, windows, seeds)}. \"all\": one model trained on every sequence of "
             f"its group, scored on this one; \"unseen\": trained on the group without this sequence. Groups: {groups}. "
             f"ratio = unseen / all.{depth}", "",
             f"| sequence | {header} |", "|---|" + "---:|---:|---:|" * len(keys)]
    for name, seen, held in rows:
        seen, held = (x if isinstance(x, list) else [x] for x in (seen, held))
        cells = []
        for k, _ in keys:
            a, u = _seed_values(seen, k), _seed_values(held, k)
            cells += [_cell(a), _cell(u), f"{np.mean(u) / np.mean(a):.2f}" if a and u and np.mean(a) else "n/a"]
        lines.append(f"| {Path(name).stem} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _seed_values(per_seed: list, key: str) -> list:
    """The values of ``key`` over the seeds; empty where any seed lacks it (reported as n/a)."""
    values = [m.get(key) for m in per_seed]
    return [] if any(v is None for v in values) else values


def _cell(values: list) -> str:
    if not values:
        return "n/a"
    if len(values) == 1:
        return f"{values[0]:.4f}"
    return f"{np.mean(values):.4f} ± {np.std(values, ddof=1):.4f}"


def accuracy(steps: int, out_dir: str, workers: int = 1, windows: dict = None) -> str:
    windows = windows or ACCURACY_WINDOWS
    jobs = []
    for name in AKHTER:
        seq = f"akhter_{name}"
        jobs += [(windows, seq, steps, Path(out_dir) / name / "full"),
                 ({**C3DPO_BASELINE, **windows}, seq, steps, Path(out_dir) / name / "c3dpo")]
    print(f"accuracy: {len(jobs)} runs of {steps} steps, {workers} at a time", flush=True)
    results = run_all(jobs, workers)
    bmm = {name: measured_bmm(name) for name in AKHTER}  # seconds each; the same data, in the same run
    return accuracy_table(results, steps, workers, windows, bmm)


def accuracy_table(results: list, steps: int, workers: int, windows: dict, bmm: dict) -> str:
    """The markdown table of ``accuracy``'s runs: (full, C3DPO) result pairs in AKHTER order, and
    ``bmm`` = {name: measured_bmm(name)}, our BMM on the same data."""
    lines = [f"Budget per model and sequence: {_budget(steps, workers, windows)}. Akhter/Dai metric (GT std normalisation, "
             "one global orthonormal alignment per sequence), our reconstructions in the camera frame against the "
             "camera-frame ground truth. BMM published: Dai et al.'s numbers; BMM measured: "
             "`nrsfm_models.baselines.bmm` on the same tracks in the same run, K chosen without ground truth, "
             "scored like ours. e3D (orthogonal): per-frame normalised Frobenius error after the best "
             "per-frame orthogonal matrix (reflection allowed); Akhter et al.'s `Shat` is scored against the "
             "world-frame ground truth it lives in.", "",
             "| sequence | ours, Akhter/Dai | C3DPO, Akhter/Dai | BMM published, Akhter/Dai | BMM measured, Akhter/Dai "
             "| Akhter `Shat`, Akhter/Dai | ours, e3D (orthogonal) | C3DPO, e3D (orthogonal) | `Shat`, e3D (orthogonal) "
             "| ours beat BMM (published / measured) | train s (ours) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|:---:|---:|"]
    results = iter(results)
    for name in AKHTER:
        ours, base = next(results), next(results)
        ref = next(iter(ours["reference"].values()))
        measured = bmm[name]["akhter_error"]
        beat = "/".join("yes" if ours["akhter_error"] < b else "no" for b in (BMM[name], measured))
        lines.append(f"| {name} | {ours['akhter_error']:.4f} | {base['akhter_error']:.4f} | {BMM[name]:.4f} | "
                     f"{measured:.4f} | {ref['akhter_recon_akhter_error']:.4f} | {ours['e3d_orthogonal']:.4f} | "
                     f"{base['e3d_orthogonal']:.4f} | {ref['akhter_recon_e3d_orthogonal']:.4f} | {beat} | "
                     f"{ours['train_seconds']:.0f} |")
    return "\n".join(lines)


START, END = "<!-- generated by `python -m nrsfm_models results`: start -->", "<!-- generated: end -->"


def replace_generated_block(text: str, block: str) -> str:
    """``text`` with what lies between the START and END markers replaced by ``block`` (the
    markers are appended when missing); the hand-written analysis around them stays."""
    if START not in text or END not in text:
        text = text.rstrip() + f"\n\n{START}\n{END}\n"
    head, rest = text.split(START, 1)
    return head + START + "\n" + block + "\n" + END + rest.split(END, 1)[1]


def results_block(development: dict, signs: dict, depth: dict, missing: dict, report: dict, seeds: dict,
                  ensembles: dict, stability: dict, ablation: dict, gpa: dict, minutes: float, workers: int,
                  runs: dict) -> str:
    return "\n".join([
        "## How the default configuration was chosen (development data only)", "", development["table"], "",
        "### The per-frame depth sign, chosen on the same runs", "", signs["table"], "",
        "### The depth's magnitude, chosen on the same runs", "", depth["table"], "",
        "### The depth sign where points are missing", "", missing["table"], "",
        "## Accuracy on the Akhter sequences: the default configuration, three seeds", "", report["table"], "",
        "### The depth's magnitude on the same runs", "", report["depth_table"], "",
        "### Choosing among seeds without ground truth", "", seeds["table"], "",
        "### Combining the seeds without ground truth", "", ensembles["table"], "",
        "### On each sequence, the finalist whose seeds agree best", "", stability["table"], "",
        "## Ablation with seeds (paper Table 3 rows)", "", ablation["table"], "",
        "### The GPA layer at the report's budget", "", gpa["table"], "",
        f"This block took {minutes:.0f} min: `python -m nrsfm_models results --workers {workers}` on "
        f"{os.cpu_count()} cores ({platform.machine()}), one thread per run (finished runs in the output "
        "folder reused and re-scored). " + runs_cost(runs, workers)])


def write_results(out_dir: str, results_md: Path, workers: int = 1) -> None:
    """Runs the protocol (protocol.py: development, the per-frame sign rule and the rule for the
    depth's magnitude chosen on its runs, the rule for missing points chosen on occluded development takes, the seeded report,
    the choice among seeds checked on the development takes, the seeds combined, the finalist
    whose seeds agree best on each sequence), the
    seeded ablation and the GPA row at the report's budget (its full-model runs are the
    report's), and replaces the generated block of ``results_md``; the analysis
    around it is kept. Finished runs in ``out_dir`` are reused (experiments.run). The unseen
    setting is its own command (``nrsfm unseen``, about 19 minutes more)."""
    from . import protocol, protocol_stability

    started = time.perf_counter()
    RUNS_SEEN.clear()
    out = Path(out_dir)
    development = protocol.development(str(out / "development"), workers)
    if not development["defaults_match"]:
        print(f"warning: the development rule chose {development['chosen']!r}, which the TrainConfig defaults do not "
              "match: the report below trains the defaults", flush=True)
    signs = protocol.sign_rules(str(out / "development"))
    if not signs["default_matches"]:
        print(f"warning: the development rule chose the sign rule {signs['chosen']!r}, which the evaluation's default "
              "does not match: the report below uses the default", flush=True)
    depth = protocol.depth_spread_rules(str(out / "development"))
    if not depth["default_matches"]:
        print(f"warning: the development rule chose {depth['chosen']!r} for the depth's magnitude, which the "
              "evaluation's default does not match: the report below uses the default", flush=True)
    missing = protocol.missing_point_rules(str(out / "development"), workers)
    if not missing["default_matches"]:
        print(f"warning: the development rule chose {missing['chosen']!r} for missing points, which the evaluation's "
              "default does not match: the evaluation keeps its default", flush=True)
    report = protocol.report(str(out / "report"), workers)
    seeds = protocol.seed_selection(str(out / "development"), report, str(out / "report"), workers)
    ensembles = protocol.seed_ensembles(seeds["rows"])
    stability = protocol_stability.stability_selection(str(out / "development"), development["finalists"], report,
                                                       str(out / "report"), str(out / "report_finalists"), workers)
    if not ensembles["default_matches"]:
        print(f"warning: the development rule chose {ensembles['chosen']!r} to combine seeds, which `nrsfm combine`'s "
              "default does not match", flush=True)
    ablation = protocol.seeded_ablation(str(out / "ablation"), workers)
    gpa = protocol.seeded_ablation(str(out / "gpa_3000"), workers, steps=protocol.REPORT_STEPS,
                                   rows=protocol.GPA_AT_REPORT_BUDGET, full_runs=str(out / "report"))
    minutes = (time.perf_counter() - started) / 60
    text = results_md.read_text() if results_md.is_file() else "# Results\n"
    results_md.write_text(replace_generated_block(text, results_block(development, signs, depth, missing, report,
                                                                      seeds, ensembles, stability, ablation, gpa,
                                                                      minutes, workers,
                                                                      dict(RUNS_SEEN))))
    print(json.dumps({"written": str(results_md), "minutes": minutes}))
