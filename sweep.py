"""The paper's tables as one command: every task set x quality x algorithm (x public-code option) x
seed as a Ray task.

    python sweep.py --task-set cn --quality expert medium --algo stairs updet-m --seed 0 1 2 --steps 500
    python sweep.py --task-set marine_easy --algo stairs updet-m --address auto      # join a running cluster
    python sweep.py --task-set marine_easy --quality medium --algo stairs --public-option none a b c d e f double_q

A trial (one algorithm, quality, task set and seed) is train.py's own `run_seed` on train.py's
`load_task_data`, so a trial directory is exactly a train.py seed directory; every other train.py
flag passes through. Local Ray by default (`--num-cpus` of this machine, no dashboard);
`--address auto`, `HOST:PORT` or `ray://HOST:PORT` joins an existing cluster, which then needs
`--out` and `--data-dir` on a file system every node sees at the same path (the code is shipped
with the job). Each trial asks Ray for `--cpus-per-trial` CPUs (torch threads = that share, or
`--threads`) and, with `--device cuda` (or `auto` on a cluster with GPUs), `--gpus-per-trial`
GPUs; each runs in a fresh worker process. The datasets of every (task set, quality) are generated
by the driver, one after the other, before any trial starts, as is the behaviour policy's
reference win rate of the table.

Resume and faults: a trial whose summary.json exists (for the same configuration and --steps) is
skipped; one that left a ckpt.pt resumes from it (train.py's exact resume, from the last periodic
checkpoint, `--save-interval`); a larger --steps extends finished trials from their final
checkpoint. A trial that fails is retried once, then reported with its error (also in its
error.txt) while the rest of the sweep goes on; the sweep then exits 1. Ctrl-C cancels the
running trials (train.py checkpoints on KeyboardInterrupt); rerunning the command resumes.
Progress: one bar over trials (done, running, queued, failed, ETA); a trial's own output goes to
its trial.log. "running" is min(unfinished trials, trial slots of the cluster): Ray without its
dashboard does not say which queued task has started.

Layout of --out DIR (deterministic, so a second invocation finds everything):
    DIR/<task_set>-<quality>-<algo>/seed<k>/     a trial: train.py's seed directory, trial.log
                                                 (<algo>+public_x with --public-option x)
    DIR/<task_set>-<quality>-<algo>/results.*    that configuration over its seeds (train.py's table)
    DIR/<task_set>/results.{md,csv,json}         the paper's layout: rows = source tasks, unseen
                                                 tasks, averages; columns = quality x algorithm
                                                 (mean +- sample std over seeds), the behaviour policy and
                                                 the paper's number where it has one; a Table-4
                                                 layout when ablations ran; the averages over
                                                 the last 3 evaluations; training speed
    DIR/<task_set>/learning_curve.png            source / unseen average vs update, mean and its 95%
                                                 t interval over seeds, the behaviour level dashed
    DIR/<task_set>/aggregates.png                each configuration's IQM over (seed x task) scores
                                                 with its stratified-bootstrap 95% interval
    DIR/<task_set>/behaviour-<quality>.json      train.py's behaviour_reference, computed once
    DIR/sweep.json                               the last invocation: ran, skipped, resumed, failed
"""
from __future__ import annotations

import argparse
import itertools
import json
import logging
import os
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import envs
import train
from models import stairs_public
from training import report
from training.checkpoint import git_commit, load_checkpoint
from worlds.files import RunError, Stopped, atomic_write, command_line, descriptors_to

ROOT = Path(__file__).resolve().parent
SHIPPED_EXCLUDES = ["data", "runs", "sweeps", "**/__pycache__", ".pytest_cache", ".hypothesis"]


@dataclass
class Trial:
    args: train.Args     # one task set, quality, algo; seed = [seed]
    seed: int
    dir: Path

    @property
    def name(self) -> str:
        return f"{self.dir.parent.name}/{self.dir.name}"


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    train.add_args(p, several=("task_set", "quality", "algo"), skip=("resume", "eval_only", "out"))
    p.add_argument("--out", default="", help="the sweep's folder (default sweeps/<task sets>); rerun with the same "
                                             "--out to resume")
    p.add_argument("--address", default="", help="join a Ray cluster: auto, HOST:PORT or ray://HOST:PORT "
                                                 "(default: a local Ray on this machine)")
    p.add_argument("--num-cpus", type=int, default=os.cpu_count(), help="CPUs of the local Ray")
    p.add_argument("--cpus-per-trial", type=int, default=1, help="CPUs Ray reserves per trial (= its torch threads)")
    p.add_argument("--gpus-per-trial", type=float, default=1.0,
                   help="GPUs per trial when it runs on cuda (0.5: two per GPU)")
    p.add_argument("--public-option", nargs="+", default=["none"], choices=["none", *stairs_public.PUBLIC_CODE],
                   help="an axis of the grid: the public code's options (stairs_public.PUBLIC_CODE, (a)-(f) "
                        "and double_q) switched on one at a time, 'none' = the paper (default); a trial with "
                        "option x runs in <task_set>-<quality>-<algo>+public_x")
    p.set_defaults(threads=0)                                  # 0: a trial's torch threads = its CPU share
    return p.parse_args(argv)


def check_sweep_args(ns):
    """The sweep's own numeric flags (RunError naming the flag and its range); train.check_args checks
    the trainer's, trial by trial, in make_trials."""
    train.check_value("--num-cpus", ns.num_cpus, train.at_least(1))
    train.check_value("--cpus-per-trial", ns.cpus_per_trial, train.at_least(1))
    if not ns.address and ns.cpus_per_trial > ns.num_cpus:                      # a cluster's CPUs are its own
        train.fail(f"--cpus-per-trial {ns.cpus_per_trial}: must be between 1 and --num-cpus ({ns.num_cpus})")
    train.check_value("--gpus-per-trial", ns.gpus_per_trial,
                      ((lambda v: v > 0), "a number > 0 (0.5: two trials per GPU)"))
    if ns.threads > ns.cpus_per_trial:
        train.fail(f"--threads {ns.threads} exceeds --cpus-per-trial {ns.cpus_per_trial}: "
                   "trials would oversubscribe cores")


def make_trials(ns) -> list[Trial]:
    """The grid in command-line order; paths absolute (workers on other nodes or folders see the same)."""
    out = Path(ns.out or Path("sweeps") / "+".join(ns.task_set)).resolve()
    base = {k: v for k, v in vars(ns).items() if k in train.Args.__dataclass_fields__}
    base.update(data_dir=str(Path(ns.data_dir).resolve()), out=str(out), threads=ns.threads or ns.cpus_per_trial)
    trials = []
    for ts, q, algo, option in itertools.product(ns.task_set, ns.quality, ns.algo, ns.public_option):
        extra = [f"{k}={v}" for k, v in stairs_public.PUBLIC_CODE.get(option, {}).items()]
        args = train.Args(**{**base, "task_set": ts, "quality": q, "algo": algo, "cfg": [*ns.cfg, *extra]})
        train.check_args(args)
        label = algo if option == "none" else f"{algo}+public_{option}"
        trials += [Trial(replace(args, seed=[s]), s, out / f"{ts}-{q}-{label}" / f"seed{s}") for s in ns.seed]
    return trials


def trial_state(t: Trial) -> str:
    """'done' (results for this configuration and --steps exist), 'resume' (a checkpoint) or 'new';
    a trial directory made with another configuration is an error, not overwritten."""
    cfg = t.dir / "config.json"
    if cfg.exists():
        saved = json.loads(cfg.read_text())["args"]
        diff = train.differing(train.comparable(saved), train.comparable(asdict(t.args) | {"seed": t.seed}))
        if diff:
            train.fail(f"{t.dir} was made with another configuration (differs in: {', '.join(diff)}); "
                       f"use another --out")
        if saved["steps"] > t.args.steps:
            train.fail(f"{t.dir} ran {saved['steps']} steps, more than --steps {t.args.steps}; use another --out")
        if (t.dir / "summary.json").exists() and saved["steps"] == t.args.steps:
            return "done"
    return "resume" if (t.dir / "ckpt.pt").exists() else "new"


# ----------------------------------------------------------------------------------------------
# one trial (the Ray task)


def run_trial(args: train.Args, seed: int, run_dir: str, commit: str) -> dict:
    """Train and evaluate one seed into run_dir with train.py's functions, resuming from the run
    directory's ckpt.pt if an earlier attempt left one; output goes to run_dir/trial.log, the
    attempt's commit (the driver's checkout, whose files Ray ships) and wall time to
    run_dir/attempts.jsonl. A failure
    is the exception itself (Ray re-raises it in the driver: `describe`)."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    for stale in ("summary.json", "error.txt"):
        (run_dir / stale).unlink(missing_ok=True)
    ckpt = run_dir / "ckpt.pt"
    with descriptors_to(run_dir / "trial.log"):
        print(f"--- {time.strftime('%Y-%m-%d %H:%M:%S')} attempt in pid {os.getpid()} at commit {commit}", flush=True)
        torch.set_num_threads(args.threads)
        device = train.pick_device(args.device)
        task_set = envs.TASK_SETS[args.task_set]
        env = args.env or task_set.env
        try:
            resume = load_checkpoint(ckpt, train.CHECKPOINT_KEYS) if ckpt.exists() else None
        except RunError as e:
            raise RuntimeError(f"cannot resume from {ckpt} ({e}); delete it to restart the trial") from None
        start = resume["update"] if resume else 0
        attempt = {"started": time.strftime("%Y-%m-%d %H:%M:%S"), "commit": commit, "from_update": start,
                   "threads": torch.get_num_threads()}
        log_attempt(run_dir, attempt)
        print(f"resuming from {ckpt} at update {start}" if resume else "starting", flush=True)
        args = replace(args, resume=str(ckpt) if resume else "")
        stores, props = train.load_task_data(args, env, task_set, device)
        t0 = time.perf_counter()
        summary = train.run_seed(args, seed, run_dir, env, task_set, stores, props, resume, device)
        log_attempt(run_dir, {**attempt, "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
                              "wall_s": time.perf_counter() - t0})
    return {"summary": summary, "resumed_from": start if resume else None}


def log_attempt(run_dir: Path, record: dict):
    """One line of run_dir/attempts.jsonl when an attempt starts and one more when it finishes: which
    commit trained which stretch of updates with how many torch threads, and the wall time of the
    attempt that finished."""
    with open(run_dir / "attempts.jsonl", "a") as f:
        f.write(json.dumps(record) + "\n")


# ----------------------------------------------------------------------------------------------
# the driver


def prepare(trials: list[Trial]):
    """Datasets and behaviour reference of every (task set, quality), serially, in the driver."""
    for args in {(t.args.task_set, t.args.quality): t.args for t in trials}.values():
        task_set = envs.TASK_SETS[args.task_set]
        env = args.env or task_set.env
        path = Path(args.out) / task_set.name / f"behaviour-{args.quality}.json"
        print(f"datasets of {task_set.name} ({args.quality}, {env}) in {args.data_dir}", flush=True)
        stores, props = train.load_task_data(args, env, task_set, torch.device("cpu"))
        del stores
        if not path.exists():
            ref = train.behaviour_reference(args, env, task_set, props)
            atomic_write(path, json.dumps({"reference": ref, "datasets": props}, indent=2))


def start_ray(ns, out: Path):
    import ray
    if ns.address:
        excludes = SHIPPED_EXCLUDES + [str(p.relative_to(ROOT)) for p in (out, Path(ns.data_dir).resolve())
                                       if p.is_relative_to(ROOT)]
        try:
            ray.init(address=ns.address, runtime_env={"working_dir": str(ROOT), "excludes": excludes},
                     log_to_driver=False, logging_level=logging.WARNING)
        except ConnectionError as e:
            train.fail(f"--address {ns.address}: {e}: "
                       f"{str(e.__cause__).strip().splitlines()[-1] if e.__cause__ else ''}")
    else:
        ray.init(address="local", num_cpus=ns.num_cpus, include_dashboard=False, log_to_driver=False,
                 logging_level=logging.WARNING, object_store_memory=200 * 2**20)
    return ray


def execute(pending: list[Trial], ns, out: Path) -> tuple[dict, dict]:
    """Prepare the data, then run the trials on Ray, each retried once; returns
    {name: resumed-from update}, {name: error}."""
    ray = start_ray(ns, out)
    resources = ray.cluster_resources()
    cuda = ns.device == "cuda" or (ns.device == "auto" and resources.get("GPU", 0) > 0)
    gpus = ns.gpus_per_trial if cuda else 0
    pending = [replace(t, args=replace(t.args, device="cuda" if cuda else "cpu")) for t in pending]
    slots = int(resources.get("CPU", 0) // ns.cpus_per_trial)
    if gpus:
        slots = min(slots, int(resources.get("GPU", 0) // gpus))
    if slots == 0:                                                                 # Ray would wait forever
        train.fail(f"the Ray cluster ({resources.get('CPU', 0):g} CPUs, {resources.get('GPU', 0):g} GPUs) cannot fit "
                   f"one trial of {ns.cpus_per_trial} CPUs and {gpus:g} GPUs")
    prepare(pending)
    task = ray.remote(num_cpus=ns.cpus_per_trial, num_gpus=gpus, max_calls=1, max_retries=0)(run_trial)
    commit = git_commit()
    submit = lambda t: task.remote(t.args, t.seed, str(t.dir), commit)
    refs = {submit(t): (t, 1) for t in pending}
    resumed, failed = {}, {}
    bar = tqdm(total=len(pending), desc="sweep", unit="trial", dynamic_ncols=True)
    try:
        while refs:
            bar.set_postfix(running=min(len(refs), slots), queued=max(len(refs) - slots, 0), failed=len(failed))
            (ref,), _ = ray.wait(list(refs), num_returns=1)
            t, attempt = refs.pop(ref)
            try:
                res = ray.get(ref)
            except Exception as e:                                   # the task's error, or a lost worker/node
                err = describe(e)
                if attempt == 1:
                    bar.write(f"{t.name}: failed ({err}); retrying once")
                    refs[submit(t)] = (t, 2)
                    continue
                failed[t.name] = err
                atomic_write(t.dir / "error.txt", err + "\n")
                bar.write(f"{t.name}: failed twice, giving up: {err}")
            else:
                if res["resumed_from"] is not None:
                    resumed[t.name] = res["resumed_from"]
                r, ts = res["summary"]["results"], envs.TASK_SETS[t.args.task_set]
                key, label, scale = report.metric(ts)
                bar.write(f"{t.name}: done, source {label} {scale * np.mean([r[n][key] for n in ts.train]):.1f}")
            bar.update(1)
    except KeyboardInterrupt:
        bar.write("interrupted: cancelling the running trials (each checkpoints); rerun the same command to resume")
        for ref in refs:
            ray.cancel(ref)
        ray.wait(list(refs), num_returns=len(refs), timeout=60)
        raise Stopped(130) from None
    finally:
        bar.close()
    ray.shutdown()
    return resumed, failed


def describe(e: Exception) -> str:
    cause = getattr(e, "cause", None) or e                           # RayTaskError wraps the task's exception
    return f"{type(cause).__name__}: {str(cause).strip().splitlines()[-1] if str(cause).strip() else ''}"


# ----------------------------------------------------------------------------------------------
# the command line


def main(argv=None):
    ns = parse_args(argv)
    with command_line():
        run(ns)


def run(ns):
    """The command line's work: run the grid's pending trials, then print the sweep folder's tables."""
    t0 = time.perf_counter()
    check_sweep_args(ns)
    trials = make_trials(ns)
    out = Path(trials[0].args.out)
    states = {t.name: trial_state(t) for t in trials}
    pending = [t for t in trials if states[t.name] != "done"]
    skipped = [t.name for t in trials if states[t.name] == "done"]
    print(f"{len(trials)} trials in {out}: {len(skipped)} finished (skipped), "
          f"{sum(s == 'resume' for s in states.values())} to resume, {sum(s == 'new' for s in states.values())} new")
    resumed, failed = {}, {}
    if pending:
        resumed, failed = execute(pending, ns, out)
    atomic_write(out / "sweep.json", json.dumps({
        "trials": len(trials), "ran": [t.name for t in pending], "skipped": skipped, "resumed": resumed,
        "failed": failed, "wall_s": time.perf_counter() - t0}, indent=2))
    tables = report.report(out) if any(out.glob("*/seed*/summary.json")) else "no finished trials yet"
    print("\n" + tables + f"\n\nsweep folder: {out}  ({len(pending)} ran, {len(skipped)} skipped, "
          f"{len(resumed)} resumed, {len(failed)} failed; {time.perf_counter() - t0:.0f} s)")
    for name, err in failed.items():
        print(f"failed: {name}: {err}", file=sys.stderr)
    if failed:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
