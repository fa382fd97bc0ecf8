"""Command line: ``python -m nrsfm_models {train,demo}``.

``train --config FILE.json [--set key=value ...]`` trains one configuration (TrainConfig fields)
and writes config.json, log.csv, model.pt and metrics.json to its out_dir.
``ablate`` trains the paper's ablation rows on bundled sequences and writes docs/results.md.
``demo`` is the main job: it trains the full model, the model without the GPA layer and the bare
predictor on a bundled real sequence and prints their metrics side by side.
"""
from __future__ import annotations

import argparse
import json
from dataclasses import asdict, fields, replace
from pathlib import Path

from .training import TrainConfig, train

ROOT = Path(__file__).resolve().parents[1]


def _parse_value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def config_from_args(args) -> TrainConfig:
    cfg = TrainConfig()
    if args.config:
        cfg = replace(cfg, **json.loads(Path(args.config).read_text()))
    names = {f.name for f in fields(TrainConfig)}
    for item in args.set or []:
        key, _, value = item.partition("=")
        if key not in names:
            raise SystemExit(f"unknown config key {key!r}; known: {sorted(names)}")
        cfg = replace(cfg, **{key: _parse_value(value)})
    return cfg


DEMO_RUNS = {
    "full model (context + GPA + nuclear)": {},
    "without GPA layer": {"use_gpa": False},
    "C3DPO baseline (predictor + canonicalisation loss)": {"use_gpa": False, "use_context": False,
                                                           "use_nuclear": False, "use_canonicalization": True},
    "predictor only (no context, no GPA)": {"use_gpa": False, "use_context": False, "use_nuclear": False},
}


def demo(steps: int, sequence: str, out_dir: str) -> None:
    print(f"NRSfM demo: {sequence}, {steps} training steps per model (CPU); metrics in normalised units")
    rows = {}
    for name, overrides in DEMO_RUNS.items():
        print(f"- {name}")
        slug = name.split(" (")[0].replace(" ", "_")
        cfg = replace(TrainConfig(sequence=str(ROOT / sequence), steps=steps, out_dir=str(Path(out_dir) / slug)), **overrides)
        rows[name] = train(cfg)
    header = "| model | MPJPE (best flip) | Stress | e3D (flip) | train s |"
    lines = [header, "|---|---:|---:|---:|---:|"] + [
        f"| {n} | {r['mpjpe_best_flip']:.4f} | {r['stress']:.4f} | {r['e3d_flip']:.4f} | {r['train_seconds']:.0f} |"
        for n, r in rows.items()]
    table = "\n".join(lines)
    print("\n" + table)
    (Path(out_dir) / "demo_metrics.md").write_text(table + "\n")


ABLATIONS = {
    "Ours (full)": {},
    "all-one series vector": {"all_one_series": True},
    "w/o GPA layer": {"use_gpa": False},
    "w/o context layer": {"use_context": False},
    "w/o nuclear norm": {"use_nuclear": False},
    "Ours Mean (mean-shape loss, no GPA)": {"use_gpa": False, "mean_loss_weight": 1.0},
    "Ours Canonical (C3DPO canonicalisation loss, no GPA)": {"use_gpa": False, "use_canonicalization": True},
    "Ours PRN (PRN gradient, VJP form)": {"gpa_backward": "prn_vjp"},
}
ABLATION_SEQUENCES = ("data/npz/akhter_drink.npz", "data/npz/akhter_pickup.npz", "data/cmu_mocap_bvh/scaled_131_01.bvh")


def ablate(steps: int, sequences, out_dir: str, results_md: Path) -> None:
    """Trains every ablation row on every sequence with one budget; writes a markdown table."""
    rows = {}
    for seq in sequences:
        for name, overrides in ABLATIONS.items():
            slug = f"{Path(seq).stem}_{len(rows)}"
            cfg = replace(TrainConfig(sequence=seq, steps=steps, out_dir=str(Path(out_dir) / slug)), **overrides)
            print(f"- {Path(seq).stem}: {name}", flush=True)
            rows[(Path(seq).stem, name)] = train(cfg, progress=False)
    lines = ["# Ablations (paper Table 3 rows), measured", "",
             f"`python -m nrsfm_models ablate --steps {steps}`: every row trained for {steps} steps (batch 16 windows of "
             "32 frames, stride 8, Adam 1e-3, width 256, seed 0) on one sequence, on 2 CPU cores. Metrics on the "
             "training sequence (NRSfM is unsupervised: the sequence is both train and test set, as in the "
             "classical protocol). MPJPE (best flip) and Stress in normalised units (per-window RMS 1); "
             "Akhter/Dai metric on the whole sequence in original units. Lower is better.", ""]
    for seq in sequences:
        stem = Path(seq).stem
        lines += [f"## {stem}", "", "| row | MPJPE (best flip) | Stress | Akhter/Dai | train s |", "|---|---:|---:|---:|---:|"]
        for name in ABLATIONS:
            r = rows[(stem, name)]
            lines.append(f"| {name} | {r['mpjpe_best_flip']:.4f} | {r['stress']:.4f} | {r['akhter_error']:.4f} | "
                         f"{r['train_seconds']:.0f} |")
        lines.append("")
    results_md.write_text("\n".join(lines))
    print("\n".join(lines))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="nrsfm", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train one configuration")
    t.add_argument("--config", help="JSON file of TrainConfig fields")
    t.add_argument("--set", action="append", help="override one field, e.g. --set steps=500")
    d = sub.add_parser("demo", help="the main job: full model vs ablations on a real sequence")
    d.add_argument("--steps", type=int, default=600)
    d.add_argument("--sequence", default="data/npz/akhter_drink.npz")
    d.add_argument("--out-dir", default="runs/demo")
    a = sub.add_parser("ablate", help="the paper's ablation rows on bundled sequences")
    a.add_argument("--steps", type=int, default=400)
    a.add_argument("--sequences", nargs="+", default=list(ABLATION_SEQUENCES))
    a.add_argument("--out-dir", default="runs/ablate")
    a.add_argument("--results", default=str(ROOT / "docs" / "results.md"))
    args = parser.parse_args(argv)
    if args.command == "ablate":
        ablate(args.steps, args.sequences, args.out_dir, Path(args.results))
    elif args.command == "train":
        cfg = config_from_args(args)
        print(json.dumps(asdict(cfg), indent=2))
        print(json.dumps(train(cfg), indent=2))
    else:
        demo(args.steps, args.sequence, args.out_dir)


if __name__ == "__main__":
    main()
