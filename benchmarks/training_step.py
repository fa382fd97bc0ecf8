"""What one training step of the NRSfM pipeline costs on the CPU, and what deterministic mode's
NaN fill of new tensors adds to it.

``nrsfm train`` runs under ``torch.use_deterministic_algorithms(True)``. That mode also fills
every newly allocated tensor with NaN (``torch.utils.deterministic.fill_uninitialized_memory``),
so that a read of uninitialised memory shows up; training switches the fill off
(``training.FILL_UNINITIALIZED_MEMORY``). Each variant below trains the same model from the same
seed with the TrainConfig defaults (the real draw_batch, model, loss and Adam step), and the
table gives the median time per step and the loss after the timed steps, so that a variant that
changed the trajectory would show:

* ``deterministic, NaN fill`` -- the mode as torch sets it (training before session 14);
* ``deterministic, no fill`` -- what training runs now;
* ``not deterministic`` -- for reference.

The variants are timed in turn, round after round, so that drift in the machine's load falls on
all of them alike. Run:
    python benchmarks/training_step.py [--sequence NAME] [--threads 1] [--rounds 5] [--json PATH] [--no-write]
"""
from __future__ import annotations

import argparse
import statistics
import time

import harness  # first: puts the in-tree package on sys.path
import torch

from nrsfm_models.config import TrainConfig
from nrsfm_models.data import concat_windows, make_windows
from nrsfm_models.training import build_model, draw_batch, load_sequence, optimisation_step

VARIANTS = {"deterministic, NaN fill": (True, True), "deterministic, no fill": (True, False),
            "not deterministic": (False, False)}


class Trainer:
    """A model, its optimiser and its batch generator, stepped by training.py's own step."""

    def __init__(self, cfg: TrainConfig, windows):
        torch.manual_seed(cfg.seed)
        self.cfg, self.windows = cfg, windows
        self.model = build_model(cfg, windows.W.shape[2])
        self.model.train()
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.steps, self.loss = 0, None

    def step(self) -> None:
        batch = draw_batch(self.windows, self.cfg, self.generator, 0)
        self.steps += 1
        terms = optimisation_step(self.model, self.optimizer, self.cfg, batch["W"], batch["mask"], batch["rotations"],
                                  self.steps)
        self.loss = terms["loss"].item()


def training_windows(cfg: TrainConfig):
    """The windows training draws its batches from, for ``cfg.sequence``."""
    return concat_windows([make_windows(load_sequence(cfg.sequence), cfg.window, cfg.stride)])


def in_mode(deterministic: bool, fill: bool, fn):
    before = torch.are_deterministic_algorithms_enabled(), torch.utils.deterministic.fill_uninitialized_memory
    torch.use_deterministic_algorithms(deterministic)
    torch.utils.deterministic.fill_uninitialized_memory = fill
    try:
        return fn()
    finally:
        torch.use_deterministic_algorithms(before[0])
        torch.utils.deterministic.fill_uninitialized_memory = before[1]


def measure(sequence: str, rounds: int, steps_per_round: int) -> dict:
    """Every variant steps the same number of times (one warm-up step, then ``rounds`` samples of
    ``steps_per_round`` steps each), so their final losses are comparable."""
    cfg = TrainConfig(sequence=sequence, plots=False)
    windows = training_windows(cfg)
    trainers = {name: Trainer(cfg, windows) for name in VARIANTS}
    for name, (deterministic, fill) in VARIANTS.items():
        in_mode(deterministic, fill, trainers[name].step)
    samples = {name: [] for name in VARIANTS}
    for _ in range(rounds):
        for name, (deterministic, fill) in VARIANTS.items():
            def sample(trainer=trainers[name]):
                started = time.perf_counter()
                for _ in range(steps_per_round):
                    trainer.step()
                return (time.perf_counter() - started) / steps_per_round
            samples[name].append(in_mode(deterministic, fill, sample))
    return {name: {"median_s": statistics.median(s), "samples_s": s, "spread": max(s) / min(s),
                   "steps": 1 + rounds * steps_per_round, "last_loss": trainers[name].loss}
            for name, s in samples.items()}


def markdown(sequence: str, results: dict, env: dict) -> str:
    base = results["deterministic, NaN fill"]["median_s"]
    lines = ["# One training step of the NRSfM pipeline (CPU)", "",
             f"TrainConfig defaults on `{sequence}` (batch 16 windows of 32 frames, K = 5, width 256), "
             f"{env['threads']} thread(s); median over {env['rounds']} rounds of {env['steps_per_round']} steps, "
             "the variants interleaved. Loss: after the variant's last step, each variant having taken the same "
             "steps from the same seed (equal losses: the same trajectory).",
             "", "| variant | ms per step | vs NaN fill | spread | loss after the last step |",
             "|---|---:|---:|---:|---:|"]
    for name, r in results.items():
        lines.append(f"| {name} | {r['median_s'] * 1e3:.1f} | {r['median_s'] / base:.2f} | {r['spread']:.2f} "
                     f"| {r['last_loss']!r} |")
    lines += ["", *harness.environment_lines(env)]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sequence", default="akhter_drink", help="a bundled sequence (default %(default)s)")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--steps-per-round", type=int, default=20, help="about how many steps one sample times")
    harness.add_standard_arguments(parser, threads=1)
    args = parser.parse_args()
    if args.rounds < 1 or args.steps_per_round < 1:
        parser.error(f"--rounds and --steps-per-round must be >= 1 (got {args.rounds}, {args.steps_per_round})")
    run = harness.Run()
    with harness.using_threads(args.threads):
        results = measure(args.sequence, args.rounds, args.steps_per_round)
    env = run.environment(threads=args.threads, rounds=args.rounds, steps_per_round=args.steps_per_round,
                          sequence=args.sequence)
    text = markdown(args.sequence, results, env)
    print(text.split("## Environment")[0])
    harness.write_results("training_step", markdown=text,
                          payload={"results": results, "environment": env}, json_path=args.json,
                          no_write=args.no_write)


if __name__ == "__main__":
    main()
