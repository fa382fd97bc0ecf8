"""The accuracy protocol: the default configuration is chosen on development data only, then
reported unchanged, with three seeds, on sequences that played no part in choosing it.

1. **Development data** (``DEV_TAKES``): CMU subject 131's two bundled BVH takes, each seen by
   a seeded synthetic orthographic camera that circles the subject (data/cameras.py) at 1°
   and 3° per frame, and the first take again at 5° (session 19). They are a stand-in for
   the failure the Akhter sequences do not show (a walking body, a moving camera, frames
   wrong one by one) and they are never reported as results.
2. **Candidates** (``DEV_CANDIDATES``): fixed before the development runs that chose among
   them (scratch runs had shown 64-frame windows failing on the 1° take); each is a set of
   TrainConfig overrides on top of the defaults of the previous protocol. A second round
   (frames 2 or 4 apart) came after the report had been seen, and lost on development. A
   third round (session 12, after the report too) made the nuclear term lighter: beta 0.3 won,
   and beta 0.1 in session 18, once the rule compared the finalists over three seeds.
3. **Rule**: every candidate trains with seed 0; those within ``SCREEN_BAND`` of the best
   mean Akhter/Dai error over the development takes train with the other ``SEEDS`` too, and
   the lowest mean over seeds and takes (ties go to the earlier candidate) becomes the
   ``TrainConfig`` default, so that ``nrsfm train`` and ``nrsfm reconstruct`` use it with no
   flags. ``development`` names the winner and says whether the defaults still match it.
4. **Per-frame depth signs** (``sign_rules``): every development run is re-scored with each
   rule in ``SIGN_RULES`` (the GPA-mean repair, and the factorisation's signs with each margin
   of ``SIGN_MARGINS``); the lowest mean Akhter/Dai error over all development runs (ties to
   the earlier rule) is the evaluation's default (evaluation.reconstruct_sequence,
   reference_signs.MARGIN). These rules came in session 8, after the report had been seen.
   **Missing points** (``missing_point_rules``): the defaults trained on the development takes
   with points hidden (data/occlusion.py), each run re-scored with each of ``MISSING_RULES``;
   the lowest mean mirrored fraction decides what BMM sees where points are missing
   (reference_signs.MISSING). Added in session 9; the Akhter sequences have no missing points.
5. **Report** (``report``): the defaults, with no per-sequence change, on each of the five
   Akhter sequences with seeds 0, 1, 2: mean ± std, beside Dai et al.'s published BMM, our
   BMM measured on the same tracks in the same run, and the zero-depth floor.

Every run folder is kept; a run whose folder already holds the finished run of the same
configuration is read back instead of retrained (``experiments.run``, ``reuse``), so an
interrupted ``nrsfm results`` continues where it stopped.
"""
from __future__ import annotations

import math
import statistics
from dataclasses import asdict
from pathlib import Path

import numpy as np

from .config import TrainConfig

# name: (bundled BVH take, camera degrees per frame, camera seed)
# The 5° take came in session 19, after two reports (sessions 12 and 18) had got worse on the
# Akhter sequences, whose cameras turn about 5° per frame, with the lighter nuclear term the two
# slower takes chose; issue 13 asks for harder synthetic cameras (faster motion) as a stand-in.
DEV_TAKES = {"cmu131_01_1deg": ("cmu_mocap_bvh/scaled_131_01.bvh", 1.0, 0),
             "cmu131_02_3deg": ("cmu_mocap_bvh/scaled_131_02.bvh", 3.0, 1),
             "cmu131_01_5deg": ("cmu_mocap_bvh/scaled_131_01.bvh", 5.0, 2)}
# What every candidate builds on: the defaults before the first round, which had been chosen by
# looking at the Akhter sequences' ground truth. Each candidate changes one thing that the failure
# analysis of issue 13 named, and names every key that any candidate changes, so that a later
# change of the TrainConfig defaults leaves the runs it names as they were trained
# (experiments.run builds on the defaults of the day).
ROUND_BASE = {"window": 32, "stride": 8, "batch": 16, "dilation": 1, "n_basis": 10, "beta": 1.0, "lr": 1e-3,
              "width": 256, "augment_inplane": 0.0}


def _candidate(**changes) -> dict:
    return {**ROUND_BASE, **changes}


DEV_CANDIDATES = {
    "32-frame windows, K = 10 (previous defaults)": _candidate(),
    "K = 5 basis shapes": _candidate(n_basis=5),
    "nuclear weight beta = 3": _candidate(beta=3.0),
    "learning rate 3e-4": _candidate(lr=3e-4),
    # added after the first development round (session 7): the failure analysis there found
    # too narrow a camera arc per window on the 1° take; frames 2 or 4 apart widen it
    "K = 5, frames 2 apart": _candidate(n_basis=5, dilation=2),
    "K = 5, frames 4 apart": _candidate(n_basis=5, dilation=4),
    # a third round (session 12), each a change to the chosen K = 5, fixed before any of them
    # ran: a narrower network (faster), C3DPO's in-plane augmentation, fewer basis shapes and
    # a lighter nuclear term. Beta 0.1 was added after 0.3 had been seen to beat 1, to bracket it.
    "K = 5, width 128": _candidate(n_basis=5, width=128),
    "K = 5, in-plane augmentation pi/8": _candidate(n_basis=5, augment_inplane=math.pi / 8),
    "K = 5, beta 0.3": _candidate(n_basis=5, beta=0.3),
    "K = 3 basis shapes": _candidate(n_basis=3),
    "K = 5, beta 0.1": _candidate(n_basis=5, beta=0.1),
}
# The candidate the last `nrsfm results` run chose (docs/results.md); TrainConfig holds it as its
# defaults, and a test checks that the two agree.
CHOSEN = "K = 5, beta 0.1"
DEV_STEPS = REPORT_STEPS = 3000
SEEDS = (0, 1, 2)
# Seed 0 alone cannot rank candidates that lie closer than the seeds scatter. The nine-seed
# trials (session 17, the chosen candidate on both takes) put the standard deviation of one
# seed's mean over the two takes at 0.034 with aten and 0.029 with onednn; session 18 saw
# the rule's pick flip with the backend (beta 0.3 with aten, beta 0.1 with onednn). So every
# candidate whose seed-0 mean lies within two of those deviations of the best is trained with
# the other SEEDS too, and the lowest mean over all SEEDS wins. Fixed in session 18, after the
# flip had been seen and before the finalists' other seeds were. A mean over three takes
# (session 19) should scatter less than over two (not measured), so the band errs wide.
SEED_NOISE = 0.03
SCREEN_BAND = 2 * SEED_NOISE
EVALUATION = ("drink", "pickup", "yoga", "stretch", "dance")  # the five Akhter sequences
# name: (evaluation.reconstruct_sequence's frame_signs, its margin (None: its module's MARGIN),
# what a frame within the margin gets (reference_signs.UNSURE_POLICIES; None: the module's))
SIGN_MARGINS = (0.0, 0.1, 0.2, 0.4)
SIGN_RULES = {"GPA-mean repair (frame_signs.py)": ("mean_shape", None, None),
              **{f"factorisation signs, margin {m:g}": ("factorisation", m, "keep") for m in SIGN_MARGINS},
              # added in session 11, after the report's dance runs were seen keeping 3 % of their
              # frames mirrored, all of them frames BMM's depth barely told apart from their mirror
              "factorisation signs, margin 0.2, frames within it chained to the previous frame":
                  ("factorisation", 0.2, "previous frame")}
# The rule the last `nrsfm results` run chose (docs/results.md); the evaluation's default is it,
# and a test checks that the two agree.
CHOSEN_SIGN_RULE = "factorisation signs, margin 0"
# How each frame's depth magnitude is set after its sign (depth_spread.py), chosen on the same
# development runs as the sign rule; name: evaluation.reconstruct_sequence's depth_spread.
# Added in session 11, after a report run (yoga, seed 0) had been seen 20-35 % too deep.
DEPTH_RULES = {"the model's own depth": "none",
               "BMM's depth magnitude, one factor per sequence": "sequence",
               "BMM's depth magnitude, one factor per frame (within 0.5-2)": "frame"}
# The rule the last `nrsfm results` run chose; the evaluation's default is it, and a test checks it.
CHOSEN_DEPTH_RULE = "the model's own depth"
EXACT_TOLERANCE = 0.01  # the most a depth rule may add to an exact reconstruction (depth_spread_rules)
# What BMM sees where points are missing (reference_signs.MISSING_POLICIES), chosen on the
# development takes with points hidden (data/occlusion.py); name: (frame_signs, missing policy)
MISSING_RULES = {"GPA-mean repair (frame_signs.py)": ("mean_shape", None),
                 "factorisation, points seen in every frame": ("factorisation", "common"),
                 "factorisation, missing points at the model's reprojection": ("factorisation", "fill"),
                 # added after the two above had been scored on these runs: their failures were
                 # in different takes (fill on long-hidden groups, common where none is seen throughout)
                 "factorisation, points seen in every frame, else filled": ("factorisation", "common, else fill")}
# The rule the last `nrsfm results` run chose; reference_signs.MISSING is it, and a test checks it.
CHOSEN_MISSING_RULE = "factorisation, missing points at the model's reprojection"


def dev_sequences(folder: Path) -> dict:
    """{name: .npz path} of the development takes, written into ``folder`` (W, mask, S)."""
    from .data.mocap import mocap_sequence
    from .data.npz import save_npz_if_changed
    from .resources import sequence_path

    folder.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, (take, degrees, seed) in DEV_TAKES.items():
        path = folder / f"{name}.npz"
        save_npz_if_changed(mocap_sequence(sequence_path(take), every=4, seed=seed, degrees_per_frame=degrees), path)
        paths[name] = str(path)
    return paths


def classical_scores(sequence_ref) -> dict:
    """Our BMM (K chosen without ground truth) and the zero-depth floor on one sequence, both
    on the Akhter/Dai metric in the camera frame, as the deep model's rows are scored."""
    import warnings

    from . import metrics
    from .baselines.bmm import BMMNotConverged, bmm
    from .data.tracks import load_sequence
    from .evaluation import zero_depth_error

    sequence = load_sequence(sequence_ref)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BMMNotConverged)  # reported in "bmm_converged"
        result = bmm(sequence)
    return {"bmm": metrics.akhter_error(result.S, sequence.S), "bmm_K": result.K, "bmm_converged": result.converged,
            "zero_depth": zero_depth_error(sequence)}


def mean_std(values) -> tuple:
    values = [float(v) for v in values]
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else 0.0)


def _pm(values) -> str:
    m, s = mean_std(values)
    return f"{m:.4f} ± {s:.4f}"


def defaults_overrides() -> dict:
    """The candidate keys as the TrainConfig defaults set them now."""
    defaults = asdict(TrainConfig())
    return {k: defaults[k] for k in ROUND_BASE}


def lowest(scores: dict, names) -> str:
    """Every choice of the protocol: the name with the lowest score; ties go to the earlier name.
    A NaN score (a diverged run, nothing to measure) ranks last: compared as it is, it would win
    whenever it came first."""
    order = list(names)
    return min(order, key=lambda name: (math.isnan(scores[name]), scores[name], order.index(name)))


def finalists(scores: dict, band: float = SCREEN_BAND) -> list:
    """The candidates whose seed-0 score lies within ``band`` of the lowest, in candidate order:
    the ones seed 0 cannot tell apart, which the rule then compares over every seed."""
    finite = [v for v in scores.values() if math.isfinite(v)]  # a diverged run (NaN) is never a finalist
    if not finite:
        raise ValueError("finalists: every candidate's development score is NaN or infinite")
    best = min(finite)
    return [name for name in DEV_CANDIDATES if scores[name] <= best + band]


def _default_verdict(chosen: str, default: str) -> str:
    return (f"Chosen by the rule: **{chosen}**. The evaluation's default "
            + ("matches it." if chosen == default else f"is {default!r}, which does NOT match it."))


def development_run_folder(root: Path, candidate: str, take: str, seed: int = 0) -> Path:
    """Where ``development`` keeps a candidate's run on a take with ``seed``; the seed check
    (seed_selection) reads and trains the chosen candidate's other seeds there too."""
    from .experiments import _slug

    return Path(root) / _slug(candidate) / take if seed == 0 else Path(root) / "seeds" / _slug(candidate) / take / f"seed{seed}"


def report_run_folder(root: Path, sequence: str, seed: int) -> Path:
    """Where ``report`` keeps a sequence's run for one seed (the GPA row and the seed check read it)."""
    return Path(root) / sequence / f"seed{seed}"


def development(out_dir: str, workers: int = 1, steps: int = DEV_STEPS, seeds=SEEDS) -> dict:
    """Trains every candidate on every development take with seed 0, then the finalists (within
    SCREEN_BAND of the best) with every one of ``seeds``; returns ``table`` (markdown), ``scores``
    {candidate: seed-0 mean Akhter/Dai}, ``seed_scores`` {finalist: mean over seeds and takes},
    ``chosen`` (the lowest of those), ``defaults_match`` and ``finalists``."""
    from .experiments import run_all

    root = Path(out_dir)
    takes = dev_sequences(root / "data")
    jobs = [({**overrides, "seed": 0}, path, steps, development_run_folder(root, name, take))
            for name, overrides in DEV_CANDIDATES.items() for take, path in takes.items()]
    print(f"development: {len(jobs)} runs of {steps} steps, {workers} at a time", flush=True)
    results = iter(run_all(jobs, workers, reuse=True))
    classical = {take: classical_scores(path) for take, path in takes.items()}
    rows = {name: {take: next(results) for take in takes} for name in DEV_CANDIDATES}
    scores = {name: mean_std(r["akhter_error"] for r in per.values())[0] for name, per in rows.items()}
    final = finalists(scores)
    others = [seed for seed in seeds if seed != 0]
    jobs = [({**DEV_CANDIDATES[name], "seed": seed}, path, steps, development_run_folder(root, name, take, seed))
            for name in final for take, path in takes.items() for seed in others]
    print(f"development, the {len(final)} finalists with seeds {others}: {len(jobs)} runs, {workers} at a time", flush=True)
    results = iter(run_all(jobs, workers, reuse=True))
    per_seed = {name: {take: [rows[name][take]["akhter_error"]] + [next(results)["akhter_error"] for _ in others]
                       for take in takes} for name in final}
    seed_scores = {name: float(np.mean([e for errors in per.values() for e in errors])) for name, per in per_seed.items()}
    chosen = lowest(seed_scores, final)
    match = DEV_CANDIDATES[chosen] == defaults_overrides()
    header = " | ".join(f"{t}: Akhter/Dai | {t}: e3D (orth.) | {t}: mirrored" for t in takes)
    seeds_text = ", ".join(map(str, seeds))
    lines = ["Development takes (never reported as results): " + "; ".join(
                 f"{t} = {Path(take).stem}, every 4th frame, camera circling at {deg:g}°/frame (seed {seed})"
                 for t, (take, deg, seed) in DEV_TAKES.items()) + f". {steps} steps, one CPU thread per run. "
             f"Every candidate with seed 0; those within {SCREEN_BAND:g} of the best seed-0 mean (two seed "
             f"deviations, protocol.SEED_NOISE) also with seeds {', '.join(map(str, others))}, and the lowest mean over "
             f"seeds {seeds_text} wins.", "",
             f"| candidate | {header} | seed 0: mean Akhter/Dai | seeds {seeds_text}: per take | seeds {seeds_text}: mean |",
             "|---|" + "---:|---:|---:|" * len(takes) + "---:|---|---:|"]
    for name, per in rows.items():
        cells = []
        for r in per.values():
            cells += [f"{r['akhter_error']:.4f}", f"{r['e3d_orthogonal']:.4f}", f"{r['mirrored_fraction']:.3f}"]
        mark = "**" if name == chosen else ""
        seeded = ["", ""] if name not in per_seed else [
            " ; ".join(" / ".join(f"{e:.4f}" for e in errors) for errors in per_seed[name].values()),
            f"{mark}{seed_scores[name]:.4f}{mark}"]
        lines.append(f"| {mark}{name}{mark} | " + " | ".join(cells) + f" | {scores[name]:.4f} | " + " | ".join(seeded) + " |")
    for label, key in (("BMM (ours, measured)", "bmm"), ("zero depth", "zero_depth")):
        cells = []
        for c in classical.values():
            cells += [f"{c[key]:.4f}", "", ""]
        lines.append(f"| {label} | " + " | ".join(cells) + " | | | |")
    lines += ["", f"Chosen by the rule: **{chosen}**. The TrainConfig defaults "
              + ("match it." if match else "do NOT match it: update config.TrainConfig.")]
    return {"table": "\n".join(lines), "scores": scores, "seed_scores": seed_scores, "chosen": chosen,
            "defaults_match": match, "finalists": final}


def default_sign_rule() -> str:
    """The SIGN_RULES entry that the evaluation uses by default now."""
    from . import reference_signs
    from .evaluation import DEFAULT_FRAME_SIGNS as rule

    if rule == "factorisation":
        value = (rule, reference_signs.MARGIN, reference_signs.UNSURE)
    else:
        value = (rule, None, None)
    return next(name for name, v in SIGN_RULES.items() if v == value)


def _development_runs(out_dir: str):
    """(config, model, sequence) of every finished development run in ``out_dir``
    (``development``'s folder), candidate by candidate and take by take: what the rules that
    re-score those runs (sign_rules, depth_spread_rules) read."""
    from .training import load_run, load_sequence

    root = Path(out_dir)
    takes = dev_sequences(root / "data")
    for candidate in DEV_CANDIDATES:
        for take, path in takes.items():
            cfg, model = load_run(development_run_folder(root, candidate, take))
            yield cfg, model, load_sequence(path)


def sign_rules(out_dir: str) -> dict:
    """Every finished development run (``development``'s folder) re-scored with each of
    SIGN_RULES; returns ``table``, ``scores`` {rule: mean Akhter/Dai over the runs}, ``chosen``
    and ``default_matches``."""
    from .evaluation import reconstruct_sequence, score, with_frame_signs

    errors = {name: [] for name in SIGN_RULES}
    for cfg, model, seq in _development_runs(out_dir):
        unsigned = reconstruct_sequence(model, seq, cfg.window, frame_signs="none", dilation=cfg.dilation)
        for name, (rule, margin, unsure) in SIGN_RULES.items():
            errors[name].append(score(with_frame_signs(unsigned, seq, rule, margin, unsure=unsure), seq)
                                ["akhter_error"])
    scores = {name: float(np.mean(e)) for name, e in errors.items()}
    chosen = lowest(scores, SIGN_RULES)
    default = default_sign_rule()
    lines = [f"Every development run above ({len(DEV_CANDIDATES)} candidates x {len(DEV_TAKES)} takes) re-scored with "
             "each rule for the per-frame depth sign; Akhter/Dai, mean and worst over the runs. None uses ground "
             "truth.", "", "| rule | mean | worst |", "|---|---:|---:|"]
    for name, e in errors.items():
        mark = "**" if name == chosen else ""
        lines.append(f"| {mark}{name}{mark} | {mark}{scores[name]:.4f}{mark} | {max(e):.4f} |")
    lines += ["", _default_verdict(chosen, default)]
    return {"table": "\n".join(lines), "scores": scores, "chosen": chosen, "default_matches": chosen == default}


def default_depth_rule() -> str:
    """The DEPTH_RULES entry that the evaluation uses by default now."""
    from .evaluation import DEFAULT_DEPTH_SPREAD

    return next(name for name, value in DEPTH_RULES.items() if value == DEFAULT_DEPTH_SPREAD)


def depth_spread_rules(out_dir: str) -> dict:
    """Every finished development run (``development``'s folder), with the evaluation's
    per-frame signs, re-scored with each of DEPTH_RULES; and each take's truth put through each
    rule as if it were a reconstruction. A rule is eligible only where it keeps that exact
    reconstruction within ``EXACT_TOLERANCE`` Akhter/Dai on every take: the metric rewards any
    flattening wherever the depth is wrong, so a rule that flattens would otherwise win on mean
    error alone while making correct reconstructions worse. The eligible rule with the lowest
    mean error over the runs is chosen (ties to the earlier rule). Returns ``table``,
    ``scores`` {rule: mean}, ``exact`` {rule: worst error on the truth}, ``chosen`` and
    ``default_matches``."""
    from .evaluation import reconstruct_sequence

    errors = {name: [] for name in DEPTH_RULES}
    exact = {name: 0.0 for name in DEPTH_RULES}
    for cfg, model, seq in _development_runs(out_dir):
        signed = reconstruct_sequence(model, seq, cfg.window, dilation=cfg.dilation, depth_spread="none")
        on_runs, on_truth = _errors_by_depth_rule(signed, seq), _errors_by_depth_rule(dict(signed, pred=signed["gt"]), seq)
        for name in DEPTH_RULES:
            errors[name].append(on_runs[name])
            exact[name] = max(exact[name], on_truth[name])
    scores = {name: float(np.mean(e)) for name, e in errors.items()}
    eligible = [name for name in DEPTH_RULES if exact[name] <= EXACT_TOLERANCE]
    chosen = lowest(scores, eligible)
    default = default_depth_rule()
    lines = [f"Every development run above ({len(DEV_CANDIDATES)} candidates x {len(DEV_TAKES)} takes), with the "
             "per-frame signs just chosen, re-scored with each rule for the depth's magnitude (depth_spread.py); "
             "Akhter/Dai, mean and worst over the runs. 'On the truth': the worst error over the takes when the "
             "take's own ground truth is put through the rule as if it were the reconstruction; a rule is eligible "
             f"only if that stays within {EXACT_TOLERANCE:g}. None uses ground truth.", "",
             "| rule | mean | worst | on the truth | eligible |", "|---|---:|---:|---:|:---:|"]
    for name, e in errors.items():
        mark = "**" if name == chosen else ""
        lines.append(f"| {mark}{name}{mark} | {mark}{scores[name]:.4f}{mark} | {max(e):.4f} | {exact[name]:.4f} "
                     f"| {'yes' if name in eligible else 'no'} |")
    lines += ["", _default_verdict(chosen, default)]
    return {"table": "\n".join(lines), "scores": scores, "exact": exact, "chosen": chosen,
            "default_matches": chosen == default}


def occluded_dev_sequences(folder: Path) -> dict:
    """{(take, pattern): .npz path}: each development take with the points of each occlusion
    pattern (data/occlusion.py, seed 0) hidden, written into ``folder``."""
    from .data.npz import save_npz_if_changed
    from .data.occlusion import OCCLUSIONS, occluded
    from .data.tracks import load_sequence

    paths = {}
    for take, path in dev_sequences(folder).items():
        for pattern in OCCLUSIONS:
            target = folder / f"{take}_{pattern}.npz"
            save_npz_if_changed(occluded(load_sequence(path), pattern), target)
            paths[(take, pattern)] = str(target)
    return paths


def default_missing_rule() -> str:
    """The MISSING_RULES entry that the evaluation uses by default now."""
    from . import reference_signs
    from .evaluation import DEFAULT_FRAME_SIGNS as rule

    policy = reference_signs.MISSING if rule == "factorisation" else None
    return next(name for name, value in MISSING_RULES.items() if value == (rule, policy))


def missing_point_rules(out_dir: str, workers: int = 1, steps: int = DEV_STEPS) -> dict:
    """The TrainConfig defaults trained (seed 0) on every development take with points hidden
    (``occluded_dev_sequences``), each run re-scored with each of MISSING_RULES; returns
    ``table``, ``scores`` {rule: mean mirrored fraction over the runs}, ``chosen`` and
    ``default_matches``. The mirrored fraction decides: the Akhter/Dai metric has no notion of
    missing points, and the per-frame e3D does not see a frame's sign."""
    from .evaluation import reconstruct_sequence, score, with_frame_signs
    from .experiments import run_all
    from .training import load_run, load_sequence

    root = Path(out_dir)
    takes = occluded_dev_sequences(root / "data")
    folders = {key: root / "occluded" / f"{key[0]}_{key[1]}" for key in takes}
    jobs = [({"seed": 0}, path, steps, folders[key]) for key, path in takes.items()]
    print(f"missing points: {len(jobs)} runs of {steps} steps, {workers} at a time", flush=True)
    run_all(jobs, workers, reuse=True)
    mirrored = {name: {} for name in MISSING_RULES}
    for key, path in takes.items():
        cfg, model = load_run(folders[key])
        seq = load_sequence(path)
        unsigned = reconstruct_sequence(model, seq, cfg.window, frame_signs="none", dilation=cfg.dilation)
        for name, (rule, policy) in MISSING_RULES.items():
            mirrored[name][key] = score(with_frame_signs(unsigned, seq, rule, missing=policy), seq)["mirrored_fraction"]
    scores = {name: float(np.mean(list(m.values()))) for name, m in mirrored.items()}
    chosen = lowest(scores, MISSING_RULES)
    default = default_missing_rule()
    header = " | ".join(f"{take}, {pattern}" for take, pattern in takes)
    lines = [f"The TrainConfig defaults trained ({steps} steps, seed 0) on each development take with points hidden "
             "(`data/occlusion.py`: random10, each point of each frame hidden with probability 0.1; block, a quarter "
             "of the points hidden over the middle half of the frames and another quarter over the first half), "
             "each run re-scored with each rule for the per-frame depth sign. Mirrored fraction (the Akhter/Dai "
             "metric has no notion of missing points); none uses ground truth.", "",
             f"| rule | {header} | mean |", "|---|" + "---:|" * (len(takes) + 1)]
    for name, per in mirrored.items():
        mark = "**" if name == chosen else ""
        lines.append(f"| {mark}{name}{mark} | " + " | ".join(f"{v:.3f}" for v in per.values())
                     + f" | {mark}{scores[name]:.3f}{mark} |")
    lines += ["", _default_verdict(chosen, default)]
    return {"table": "\n".join(lines), "scores": scores, "chosen": chosen, "default_matches": chosen == default}


def report(out_dir: str, workers: int = 1, steps: int = REPORT_STEPS, seeds=SEEDS) -> dict:
    """The TrainConfig defaults on the five Akhter sequences, ``seeds``; returns ``table`` and
    ``rows`` {sequence: {"runs": [...], "bmm": ..., "zero_depth": ...}}."""
    from .experiments import BMM, run_all, windows_text

    root = Path(out_dir)
    jobs = [({"seed": seed}, f"akhter_{name}", steps, report_run_folder(root, name, seed))
            for name in EVALUATION for seed in seeds]
    print(f"report: {len(jobs)} runs of {steps} steps, {workers} at a time", flush=True)
    results = iter(run_all(jobs, workers, reuse=True))
    rows = {name: {"runs": [next(results) for _ in seeds], **classical_scores(f"akhter_{name}")} for name in EVALUATION}
    for name, row in rows.items():
        folders = [report_run_folder(root, name, seed) for seed in seeds]
        row["unrepaired"] = [without_sign_repair(folder, f"akhter_{name}") for folder in folders]
        per_seed = [depth_rule_errors(folder, f"akhter_{name}") for folder in folders]
        row["depth_rules"] = {rule: [errors[rule] for errors in per_seed] for rule in DEPTH_RULES}
    cfg = TrainConfig()
    lines = [f"The TrainConfig defaults, unchanged for every sequence: {steps} steps, batch {windows_text()}, K = {cfg.n_basis}, lr {cfg.lr}, beta {cfg.beta}, "
             f"linear layers' products in {cfg.linear_backend}; seeds "
             f"{', '.join(map(str, seeds))}, mean ± std; one CPU thread per run, {workers} at a time. Akhter/Dai metric, "
             "camera frame. BMM measured: `nrsfm_models.baselines.bmm` on the same tracks, K without ground truth. "
             "Zero depth: observed x, y with depth 0. Mirrored: fraction of frames whose depth sign disagrees with the "
             "sequence's majority, after the per-frame signs and depth magnitude (the evaluation's default rules, chosen "
             "on the development runs below the first table; mean over seeds, max in brackets), and as the model gave "
             "them (the window chain's signs, the model's own depth magnitude), with its Akhter/Dai error.", "",
             "| sequence | ours, Akhter/Dai | per seed | e3D (orth.) | mirrored | BMM published | BMM measured "
             "| zero depth | ≤ BMM published | ≤ BMM measured | < zero depth | as the model gave them: Akhter/Dai, mirrored |",
             "|---|---:|---|---:|---:|---:|---:|---:|:---:|:---:|:---:|---:|"]
    for name, row in rows.items():
        errors = [r["akhter_error"] for r in row["runs"]]
        mean = mean_std(errors)[0]
        mirrored = [r["mirrored_fraction"] for r in row["runs"]]
        verdict = lambda ok: "yes" if ok else "no"  # noqa: E731
        lines.append(f"| {name} | {_pm(errors)} | {' / '.join(f'{e:.4f}' for e in errors)} | "
                     f"{_pm(r['e3d_orthogonal'] for r in row['runs'])} | {np.mean(mirrored):.3f} ({max(mirrored):.3f}) | "
                     f"{BMM[name]:.4f} | {row['bmm']:.4f} | {row['zero_depth']:.4f} | {verdict(mean <= BMM[name])} | "
                     f"{verdict(mean <= row['bmm'])} | {verdict(mean < row['zero_depth'])} | "
                     f"{_pm(u['akhter_error'] for u in row['unrepaired'])}, "
                     f"{np.mean([u['mirrored_fraction'] for u in row['unrepaired']]):.3f} |")
    depth = ["The same runs with each rule for the depth's magnitude (depth_spread.py). The default is the one the "
             "development runs chose; the others are opt-in (`--depth-spread`). Akhter/Dai, mean ± std over the seeds.",
             "", "| sequence | " + " | ".join(DEPTH_RULES) + " |", "|---|" + "---:|" * len(DEPTH_RULES)]
    depth += [f"| {name} | " + " | ".join(_pm(row["depth_rules"][rule]) for rule in DEPTH_RULES) + " |"
              for name, row in rows.items()]
    return {"table": "\n".join(lines), "depth_table": "\n".join(depth), "rows": rows}


def without_sign_repair(run_dir: Path, sequence: str) -> dict:
    """A finished run's metrics on ``sequence`` as the model gave it: the window chain's signs,
    the model's own depth magnitude."""
    from .evaluation import evaluate

    cfg, model, seq = _run_and_sequence(run_dir, sequence)
    return evaluate(model, [seq], cfg.window, frame_signs="none", dilation=cfg.dilation, depth_spread="none")[seq.name]


def depth_rule_errors(run_dir: Path, sequence: str) -> dict:
    """{DEPTH_RULES name: Akhter/Dai error} of a finished run on ``sequence``, from one
    reconstruction with the evaluation's per-frame signs."""
    from .evaluation import reconstruct_sequence

    cfg, model, seq = _run_and_sequence(run_dir, sequence)
    return _errors_by_depth_rule(reconstruct_sequence(model, seq, cfg.window, dilation=cfg.dilation,
                                                      depth_spread="none"), seq)


def _errors_by_depth_rule(signed: dict, seq) -> dict:
    """{DEPTH_RULES name: Akhter/Dai error} of a reconstruction with its signs set and the model's depth."""
    from .evaluation import score, with_depth_spread

    return {name: score(with_depth_spread(signed, seq, rule), seq)["akhter_error"] for name, rule in DEPTH_RULES.items()}


def _run_and_sequence(run_dir: Path, sequence: str) -> tuple:
    from .training import load_run, load_sequence

    cfg, model = load_run(run_dir)
    return cfg, model, load_sequence(sequence)


# The ablation with seeds: the paper's two layers, each removed, at 1000 steps, a budget chosen
# to keep `nrsfm results` near two hours on 2 cores (the C3DPO baseline is the demo's third row).
SEEDED_ABLATION = {"Ours (full)": {}, "w/o GPA layer": {"use_gpa": False}, "w/o context layer": {"use_context": False}}
SEEDED_ABLATION_SEQUENCES = ("drink", "pickup", "stretch")
SEEDED_ABLATION_STEPS = 1000


# The GPA layer's row again at the report's budget: the full model's runs are the report's own.
GPA_AT_REPORT_BUDGET = {"Ours (full)": {}, "w/o GPA layer": {"use_gpa": False}}


def seeded_ablation(out_dir: str, workers: int = 1, steps: int = SEEDED_ABLATION_STEPS, seeds=SEEDS,
                    rows: dict = None, full_runs: str = None) -> dict:
    """``rows`` (default SEEDED_ABLATION; the first is the full model) on
    SEEDED_ABLATION_SEQUENCES with ``seeds``: mean ± std of the Akhter/Dai error, and for each
    row whether its difference from the full model exceeds the seed spread (the two mean ± std
    intervals do not overlap). ``full_runs``: a report folder whose ``<sequence>/seed<k>`` runs
    are the full model's at this budget, reused instead of trained again."""
    from .experiments import _slug, run_all, windows_text

    rows = SEEDED_ABLATION if rows is None else rows
    full = next(iter(rows))
    root = Path(out_dir)

    def folder(seq: str, name: str, seed: int) -> Path:
        if name == full and full_runs is not None:
            return report_run_folder(full_runs, seq, seed)
        return root / seq / _slug(name) / f"seed{seed}"

    jobs = [({**overrides, "seed": seed}, f"akhter_{seq}", steps, folder(seq, name, seed))
            for seq in SEEDED_ABLATION_SEQUENCES for name, overrides in rows.items() for seed in seeds]
    print(f"seeded ablation: {len(jobs)} runs of {steps} steps, {workers} at a time", flush=True)
    results = iter(run_all(jobs, workers, reuse=True))
    errors = {seq: {name: [next(results)["akhter_error"] for _ in seeds] for name in rows}
              for seq in SEEDED_ABLATION_SEQUENCES}
    cfg = TrainConfig()
    lines = [f"{steps} steps per run, otherwise the TrainConfig defaults (batch {windows_text()}, K = {cfg.n_basis}); "
             f"seeds {', '.join(map(str, seeds))}. Akhter/Dai metric, mean ± std over the "
             "seeds. 'vs full': the difference of the means, marked * where it exceeds the seed spread (the two "
             "mean ± std intervals do not overlap).", "",
             "| row | " + " | ".join(f"{s} | {s} vs full" for s in SEEDED_ABLATION_SEQUENCES) + " |",
             "|---|" + "---:|---:|" * len(SEEDED_ABLATION_SEQUENCES)]
    for name in rows:
        cells = []
        for seq in SEEDED_ABLATION_SEQUENCES:
            (m, s), (fm, fs) = mean_std(errors[seq][name]), mean_std(errors[seq][full])
            cells.append(f"{m:.4f} ± {s:.4f}")
            separated = abs(m - fm) > s + fs
            cells.append("" if name == full else f"{m - fm:+.4f}{'*' if separated else ''}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return {"table": "\n".join(lines), "errors": errors}


def chosen_on_development_takes(dev_dir: str, seeds, workers: int = 1, steps: int = DEV_STEPS,
                                changes: dict = None) -> dict:
    """{take: {"errors": Akhter/Dai per seed, "folders": run folders}}: the chosen candidate
    trained on every development take with each of ``seeds``, where ``development`` keeps them
    (seed 0 is its own run); finished runs are read back. ``changes``: TrainConfig keys set on
    top of the candidate, for a trial: its runs go under ``dev_dir/changed/<the changes>``."""
    from .experiments import _slug, run_all

    takes = dev_sequences(Path(dev_dir) / "data")
    root = Path(dev_dir)
    if changes:  # never into the protocol's own folders: run() would replace its runs with these
        root = root / "changed" / _slug(", ".join(f"{k}={v}" for k, v in sorted(changes.items())))
    folders = {take: [development_run_folder(root, CHOSEN, take, seed) for seed in seeds] for take in takes}
    jobs = [({**DEV_CANDIDATES[CHOSEN], **(changes or {}), "seed": seed}, path, steps, folder)
            for take, path in takes.items() for seed, folder in zip(seeds, folders[take])]
    print(f"seed selection: {len(jobs)} development runs of {steps} steps (finished ones reused), {workers} at a time",
          flush=True)
    results = iter(run_all(jobs, workers, reuse=True))
    return {take: {"errors": [next(results)["akhter_error"] for _ in seeds], "folders": folders[take]} for take in takes}


def seed_selection(dev_dir: str, report: dict, report_dir: str, workers: int = 1, steps: int = DEV_STEPS,
                   seeds=SEEDS) -> dict:
    """Whether the lowest final nuclear term (seed_selection.py) picks a better than average seed,
    checked first on the development takes (the chosen candidate with every one of ``seeds``; seed 0
    is ``development``'s run) and then shown on the report's runs. The rule is adopted as the way to
    use several seeds only where, on every take, the chosen seed's error is at most the mean over
    the seeds. Returns ``table``, ``adopted`` and ``rows``."""
    from .seed_selection import choose

    rows = {take: {**row, "development": True}
            for take, row in chosen_on_development_takes(dev_dir, seeds, workers, steps).items()}
    for name, row in report["rows"].items():
        rows[name] = {"errors": [r["akhter_error"] for r in row["runs"]], "bmm": row["bmm"],
                      "folders": [report_run_folder(report_dir, name, seed) for seed in seeds], "development": False}
    for row in rows.values():
        picked = choose(row["folders"])
        row["nuclear"] = [picked["nuclear"][str(f)] for f in row["folders"]]
        row["chosen"] = row["errors"][[str(f) for f in row["folders"]].index(picked["chosen"])]
    adopted = all(row["chosen"] <= mean_std(row["errors"])[0] for row in rows.values() if row["development"])
    lines = [f"The chosen configuration ({CHOSEN}) with seeds {', '.join(map(str, seeds))}: on each development take "
             "(seed 0 is the run in the table above), then on the report's runs. Nuclear: the training log's nuclear "
             f"term, mean over the last steps (seed_selection.py); 'lowest nuclear' is the error of the seed where it "
             "is lowest, chosen without ground truth. Akhter/Dai.", "",
             "| sequence | per seed | nuclear per seed | mean ± std | lowest nuclear | best seed | BMM measured |",
             "|---|---|---|---:|---:|---:|---:|"]
    for name, row in rows.items():
        label = f"{name} (development)" if row["development"] else name
        bmm = "" if row["development"] else f"{row['bmm']:.4f}"
        lines.append(f"| {label} | {' / '.join(f'{e:.4f}' for e in row['errors'])} | "
                     f"{' / '.join(f'{v:.4f}' for v in row['nuclear'])} | {_pm(row['errors'])} | "
                     f"{row['chosen']:.4f} | {min(row['errors']):.4f} | {bmm} |")
    lines += ["", "The rule, on the development takes: " + (
        "**adopted** (on every take the seed with the lowest nuclear term is at or below the mean over the seeds)."
        if adopted else
        "**not adopted** (on some take the seed with the lowest nuclear term is above the mean over the seeds).")
        + " Three seeds are a weak test: with nine per take (scripts/seed_rule_trials.py) the lowest term was no "
        "better than chance among seeds that did not fail (docs/results.md, \"The seed rule with nine seeds\"). "
        "The report's mean ± std stays the measure of one seed."]
    return {"table": "\n".join(lines), "adopted": adopted, "rows": rows}


def runs_reconstructed(folders) -> tuple:
    """(sequence, [reconstruct_sequence result per run]) of finished runs of one sequence, with
    the evaluation's default rules: what the steps that combine seeds (6 and 7) start from."""
    from .evaluation import reconstruct_sequence
    from .training import load_run, load_sequence

    recs, sequence = [], None
    for folder in folders:
        cfg, model = load_run(folder)
        sequence = sequence or load_sequence(cfg.sequence)
        recs.append(reconstruct_sequence(model, sequence, cfg.window, dilation=cfg.dilation))
    return sequence, recs


# How several seeds' runs of one sequence become one reconstruction (seed_ensemble.py). "one
# seed" is no combination: its score is the mean of the seeds' own errors, what one run is
# worth on average. Added in session 20, after the report's runs had been combined too
# (the tenth disclosure, docs/results.md).
ENSEMBLE_RULES = {"one seed": None, "mean of the seeds' depths": "mean", "median of the seeds' depths": "median"}
# The rule the last `nrsfm results` run chose; `nrsfm combine` defaults to it (a test checks).
CHOSEN_ENSEMBLE_RULE = "mean of the seeds' depths"


def seed_ensembles(rows: dict) -> dict:
    """The seeds of ``rows`` (seed_selection's: each with the seeds' ``folders`` and
    ``errors``) combined by each of ENSEMBLE_RULES. The rule with the lowest mean Akhter/Dai
    error over the development takes (ties to the earlier rule) is chosen; the report's rows
    show it beside BMM. Returns ``table``, ``chosen``, ``default_matches`` and ``rows``
    ({sequence: {rule: error}, plus "disagreement", "mirrored")."""
    from .evaluation import score
    from .seed_ensemble import DEFAULT_RULE, combined_evaluation

    out = {}
    for name, row in rows.items():
        sequence, recs = runs_reconstructed(row["folders"])
        scores = {"one seed": mean_std(row["errors"])[0]}
        for rule, how in ENSEMBLE_RULES.items():
            if how is not None:
                combined = combined_evaluation(recs, how)
                scores[rule] = score(combined, sequence)["akhter_error"]
                if how == DEFAULT_RULE:
                    scores["disagreement"] = float(np.nanmean(combined["ensemble"].disagreement))
                    scores["mirrored"] = score(combined, sequence)["mirrored_fraction"]
        out[name] = scores
    development = [name for name, row in rows.items() if row["development"]]
    means = {rule: float(np.mean([out[name][rule] for name in development])) for rule in ENSEMBLE_RULES}
    chosen = lowest(means, ENSEMBLE_RULES)
    default = next(rule for rule, how in ENSEMBLE_RULES.items() if how == DEFAULT_RULE)
    from .experiments import BMM

    lines = [f"The seeds of the table above ({', '.join(map(str, SEEDS))}) made into one reconstruction by each rule "
             "(seed_ensemble.py: each run turned to a common depth sign, frame by frame, then each point's depth "
             "combined; `nrsfm combine`). 'One seed' is the mean of the seeds' own errors. Disagreement: the seeds' "
             f"RMS spread about the {DEFAULT_RULE} over its RMS, mean over the frames; mirrored: the {DEFAULT_RULE}'s "
             "fraction of frames. Akhter/Dai. The rule is chosen on the development takes (lowest mean). None uses "
             "ground truth.", "",
             "| sequence | " + " | ".join(ENSEMBLE_RULES) + " | disagreement | mirrored | BMM published | BMM measured "
             "| chosen ≤ BMM published | chosen ≤ BMM measured |",
             "|---|" + "---:|" * (len(ENSEMBLE_RULES) + 4) + ":---:|:---:|"]
    verdict = lambda ok: "yes" if ok else "no"  # noqa: E731
    for name, scores in out.items():
        cells = [f"{scores[rule]:.4f}" for rule in ENSEMBLE_RULES]
        if rows[name]["development"]:
            tail = "| | | | |"
            name = f"{name} (development)"
        else:
            bmm, ours = rows[name]["bmm"], scores[chosen]
            tail = f"| {BMM[name]:.4f} | {bmm:.4f} | {verdict(ours <= BMM[name])} | {verdict(ours <= bmm)} |"
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {scores['disagreement']:.3f} | "
                     f"{scores['mirrored']:.3f} " + tail)
    lines.append("| **mean over the development takes** | "
                 + " | ".join(f"{'**' if r == chosen else ''}{means[r]:.4f}{'**' if r == chosen else ''}"
                              for r in ENSEMBLE_RULES) + " | | | | | | |")
    lines += ["", _default_verdict(chosen, default).replace("The evaluation's default", "`nrsfm combine`'s default")]
    return {"table": "\n".join(lines), "chosen": chosen, "default_matches": chosen == default, "rows": out}
