"""Does this checkout reproduce a trial? Re-train a trial's first updates from its config.json (its
arguments and the properties of the datasets it trained on) with today's code and the datasets in
--data-dir (generated there on first use), and compare them with its metrics.jsonl, record by record.

    python -m tools.verify results/marine-easy-medium-curves/marine_easy-medium-stairs/seed0 --updates 40

Prints the commits the trial trained at (its attempts.jsonl, written by sweep.py) and this checkout's,
whether today's datasets have the properties the trial recorded and, for every training record
up to --updates (metrics.jsonl logs every 20th update), whether its task and every logged term (loss
terms, diagnostics, gradient norm) are bit-identical, or which differ. The replay stops before the
trial's first evaluation. Where values differ, each record's line and a last line give the largest
relative difference |replayed - recorded| / max(|replayed|, |recorded|), to tell the last digits of
another CPU's kernels (small at the first record, growing with the updates) from other code or other
data (large from the first record on; docs/reproducing.md). Exit status 0 when everything is
identical, 1 when something differs.
A trial that passes ran on code that trains the same, on the same data: its results can stand beside
new trials'. One that fails ran on other code or other data, and a comparison with it is not like
for like.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import tempfile
from pathlib import Path

import torch

import train
from training.checkpoint import git_commit, short_commit
from worlds.files import RunError, command_line

SPEED_KEYS = ("updates_per_s",)           # a record's measurements of time, not of training


def trial_args(trial: Path, data_dir: str) -> tuple[train.Args, dict, list[dict]]:
    """(the trial's arguments with today's --data-dir, its datasets' properties, its training records)."""
    for name in ("config.json", "metrics.jsonl"):
        if not (trial / name).is_file():
            raise RunError(f"{trial}: no {name}; a trial folder holds config.json and metrics.jsonl "
                           "(e.g. results/*/*/seed0)")
    saved = json.loads((trial / "config.json").read_text())
    known = {f.name for f in dataclasses.fields(train.Args)}
    unknown = sorted(set(saved["args"]) - known)
    if unknown:
        raise RunError(f"{trial}: its arguments {', '.join(unknown)} are not options of this checkout's train.py, "
                       "so it cannot be replayed here")
    args = train.Args(**{**saved["args"], "seed": [saved["args"]["seed"]], "data_dir": data_dir, "resume": "",
                         "eval_only": ""})
    records = [r for r in map(json.loads, (trial / "metrics.jsonl").read_text().splitlines()) if "loss" in r]
    return args, saved["datasets"], records


def provenance(trial: Path) -> str:
    """The commits the trial's attempts ran at (its attempts.jsonl, written by sweep.py), and this checkout's."""
    path = trial / "attempts.jsonl"
    commits = list(dict.fromkeys(short_commit(json.loads(line)["commit"]) for line in path.read_text().splitlines())) \
        if path.is_file() else []
    then = f"commit {', '.join(commits)}" if commits else "no recorded commit (no attempts.jsonl)"
    return f"trained at {then}; replayed at {short_commit(git_commit())}"


def differences(got: dict, want: dict) -> dict:
    """{key: (replayed, recorded)} for every logged key whose values are not identical (NaN, a term an
    update does not compute, is identical to NaN)."""
    keys = [k for k in want if k not in ("update", *SPEED_KEYS)]
    both_nan = lambda a, b: isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b)
    return {k: (got.get(k), want[k]) for k in keys if got.get(k) != want[k] and not both_nan(got.get(k), want[k])}


def relative_difference(a, b) -> float:
    """|a - b| / max(|a|, |b|) of two logged values (0 if equal; inf if either is not a number, e.g. a task)."""
    if a == b:
        return 0.0
    if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in (a, b)):
        return math.inf
    return abs(a - b) / max(abs(a), abs(b))


def largest(diff: dict) -> tuple[float, str]:
    """(the largest relative difference, its key) of `differences`' {key: (replayed, recorded)}; (0, "") if none."""
    return max(((relative_difference(a, b), k) for k, (a, b) in diff.items()), default=(0.0, ""))


def replay(trial: Path, n_updates: int, data_dir: str) -> bool:
    """Print the comparison (module docstring); True when everything is identical."""
    args, props_then, records = trial_args(trial, data_dir)
    task_set, env = train.check_args(args)
    if args.threads:
        torch.set_num_threads(args.threads)                    # as the trial ran: sums may depend on it
    device = train.pick_device("cpu" if args.device == "auto" else args.device)
    stores, props = train.load_task_data(args, env, task_set, device)
    print(provenance(trial))
    same_data = props == props_then
    print(f"datasets ({data_dir}): {'the properties the trial recorded' if same_data else 'DIFFERENT properties'}")
    for name in props_then:
        if props.get(name) != props_then[name]:
            print(f"  {name}: recorded {props_then[name]}\n  {' ' * len(name)}  today    {props.get(name)}")
    with tempfile.TemporaryDirectory() as out:
        run = train.start_run(args, args.seed[0], Path(out) / "seed", env, task_set, stores, props, None, device)
        first_eval = (run.learner.pretrain_updates + args.eval_interval * len(run.names) if args.eval_interval
                      else run.total)
        last = min(n_updates, first_eval, run.total)
        if last < n_updates:
            print(f"replaying {last} updates, not {n_updates}: the trial evaluated after update {last}")
        wanted = {r["update"]: r for r in records if r["update"] <= last}
        same, worst = True, (0.0, "", 0)                        # (relative difference, key, update)
        while run.update < last:
            name, info, gnorm = train.train_step(run)
            if run.update in wanted:
                stage = "pretrain" if run.update <= run.learner.pretrain_updates else "train"
                diff = differences(train.training_record(run.update, stage, name, info, gnorm), wanted[run.update])
                same &= not diff
                rel, key = largest(diff)
                worst = max(worst, (rel, key, run.update))
                print(f"update {run.update:>5} ({name}): "
                      + ("identical" if not diff else "differs in "
                         + ", ".join(f"{k} (replayed {a}, recorded {b})" for k, (a, b) in diff.items())
                         + f"; largest relative difference {rel:.1e}"))
    if not wanted:
        first = f"its first is at update {records[0]['update']}" if records else "it has none"
        print(f"metrics.jsonl has no training record up to update {last} ({first})")
        same = False
    if worst[0] > 0:
        print(f"largest relative difference: {worst[0]:.1e} ({worst[1]} at update {worst[2]})")
    print("reproduced: yes" if same and same_data else "reproduced: no")
    return same and same_data


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("trial", type=Path, help="a trial folder (config.json, metrics.jsonl), e.g. results/*/*/seed0")
    p.add_argument("--updates", type=int, default=40, help="replay this many updates (default 40: two records)")
    p.add_argument("--data-dir", default="data", help="where today's datasets are (generated there on first use)")
    a = p.parse_args(argv)
    with command_line():
        train.check_value("--updates", a.updates, train.at_least(1))
        return 0 if replay(a.trial, a.updates, a.data_dir) else 1


if __name__ == "__main__":
    sys.exit(main())
