"""The paper's tables as one command: every task set x quality x algorithm (x public-code option) x
seed as a Ray task.

    python sweep.py --task-set cn --quality expert medium --algo stairs updet-m --seed 0 1 2 --steps 500
    python sweep.py --task-set marine_easy --algo stairs updet-m --address auto      # join a running cluster
    python sweep.py --report sweeps/cn                 # rebuild the tables from finished trials, run nothing
    python sweep.py --task-set marine_easy --quality medium --algo stairs --public-option none a b c d e f double_q
    python sweep.py --readme README.md                 # rebuild README's result tables from results/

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
                                                 (mean +- std over seeds), the behaviour policy and
                                                 the paper's number where it has one; a Table-4
                                                 layout when ablations ran; the averages over
                                                 the last 3 evaluations; training speed
    DIR/<task_set>/learning_curve.png            source / unseen average vs update, mean +- std over
                                                 seeds, the behaviour policy's level dashed
    DIR/<task_set>/behaviour-<quality>.json      train.py's behaviour_reference, computed once
    DIR/sweep.json                               the last invocation: ran, skipped, resumed, failed
"""
from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import logging
import os
import re
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import envs
import stairs
import stairs_public
import stairs_td3bc
import train
from checkpoint import RunError, Stopped, atomic_write, command_line, load_checkpoint

ROOT = Path(__file__).resolve().parent
PAPER = ROOT / "results" / "paper.json"      # the paper's result tables, transcribed (checked against the .tex)
PAPER_ALGOS = ("stairs", "updet-m", "updet-bc")  # its methods that this project also runs
README_BLOCK = re.compile(r"(<!-- report: (\S+) -->\n)(.*?)(<!-- /report -->)", re.S)   # a block may be empty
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
    p.add_argument("--gpus-per-trial", type=float, default=1.0, help="GPUs per trial when it runs on cuda (0.5: two per GPU)")
    p.add_argument("--public-option", nargs="+", default=["none"], choices=["none", *stairs_public.PUBLIC_CODE],
                   help="an axis of the grid: the public code's options (stairs_public.PUBLIC_CODE, (a)-(f) "
                        "and double_q) switched on one at a time, 'none' = the paper (default); a trial with "
                        "option x runs in <task_set>-<quality>-<algo>+public_x")
    p.add_argument("--report", metavar="DIR", default="", help="only rebuild DIR's tables from its finished trials")
    p.add_argument("--readme", metavar="FILE", default="", help="only rebuild the '<!-- report: DIR -->' blocks "
                                                                "of FILE (README.md) from the DIRs' trials")
    p.set_defaults(threads=0)                                  # 0: a trial's torch threads = its CPU share
    return p.parse_args(argv)


def check_sweep_args(ns):
    """The sweep's own numeric flags (RunError naming the flag and its range); train.check_args checks
    the trainer's, trial by trial, in make_trials."""
    train.check_value("--num-cpus", ns.num_cpus, train.at_least(1))
    train.check_value("--cpus-per-trial", ns.cpus_per_trial, train.at_least(1))
    if not ns.address and ns.cpus_per_trial > ns.num_cpus:                      # a cluster's CPUs are its own
        train.fail(f"--cpus-per-trial {ns.cpus_per_trial}: must be between 1 and --num-cpus ({ns.num_cpus})")
    train.check_value("--gpus-per-trial", ns.gpus_per_trial, ((lambda v: v > 0), "a number > 0 (0.5: two trials per GPU)"))
    if ns.threads > ns.cpus_per_trial:
        train.fail(f"--threads {ns.threads} exceeds --cpus-per-trial {ns.cpus_per_trial}: trials would oversubscribe cores")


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
        want, had = train.comparable(asdict(t.args) | {"seed": t.seed}), train.comparable(saved)
        diff = sorted(k for k in set(want) | set(had) if had.get(k) != want.get(k))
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


def run_trial(args: train.Args, seed: int, run_dir: str) -> dict:
    """Train and evaluate one seed into run_dir with train.py's functions, resuming from the run
    directory's ckpt.pt if an earlier attempt left one; output goes to run_dir/trial.log. A failure
    is the exception itself (Ray re-raises it in the driver: `describe`)."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    for stale in ("summary.json", "error.txt"):
        (run_dir / stale).unlink(missing_ok=True)
    ckpt = run_dir / "ckpt.pt"
    with output_to(run_dir / "trial.log"):
        print(f"--- {time.strftime('%Y-%m-%d %H:%M:%S')} attempt in pid {os.getpid()}", flush=True)
        torch.set_num_threads(args.threads)
        device = train.pick_device(args.device)
        task_set = envs.TASK_SETS[args.task_set]
        env = args.env or task_set.env
        try:
            resume = load_checkpoint(ckpt, train.CHECKPOINT_KEYS) if ckpt.exists() else None
        except RunError as e:
            raise RuntimeError(f"cannot resume from {ckpt} ({e}); delete it to restart the trial") from None
        start = resume["update"] if resume else 0
        trim_metrics(run_dir / "metrics.jsonl", start)
        print(f"resuming from {ckpt} at update {start}" if resume else "starting", flush=True)
        args = replace(args, resume=str(ckpt) if resume else "")
        stores, props = train.load_task_data(args, env, task_set, device)
        summary = train.run_seed(args, seed, run_dir, env, task_set, stores, props, resume, device)
    return {"summary": summary, "resumed_from": start if resume else None}


@contextlib.contextmanager
def output_to(path: Path):
    """Append this process's stdout and stderr to path at the file-descriptor level: jaxmarl resets
    sys.stdout when imported (see env_smax._quiet_stdout), and C libraries write to the descriptors."""
    sys.stdout.flush(), sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    with open(path, "a") as f:
        os.dup2(f.fileno(), 1), os.dup2(f.fileno(), 2)
    try:
        yield
    finally:
        sys.stdout.flush(), sys.stderr.flush()
        for fd, old in zip((1, 2), saved):
            os.dup2(old, fd)
            os.close(old)


def trim_metrics(path: Path, upto: int):
    """Keep metrics.jsonl's records up to the checkpoint being resumed (those after it come again);
    a line cut short when a process was killed is dropped."""
    if not path.exists():
        return
    keep = []
    for line in path.read_text().splitlines(keepends=True):
        try:
            if json.loads(line)["update"] <= upto:
                keep.append(line)
        except ValueError:
            pass
    atomic_write(path, "".join(keep))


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
            train.fail(f"--address {ns.address}: {e}: {str(e.__cause__).strip().splitlines()[-1] if e.__cause__ else ''}")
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
    submit = lambda t: task.remote(t.args, t.seed, str(t.dir))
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
            except Exception as e:                                                 # the task's error, or a lost worker/node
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
                key, label, scale = metric(ts)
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
    cause = getattr(e, "cause", None) or e                                         # RayTaskError wraps the task's exception
    return f"{type(cause).__name__}: {str(cause).strip().splitlines()[-1] if str(cause).strip() else ''}"


# ----------------------------------------------------------------------------------------------
# tables and figures


def finished(out: Path) -> dict:
    """{(task set, quality, label): [{seed, steps, summary, evals, updates_per_s}]} of every finished
    trial under out, label being the algorithm or algorithm+public_x (the folder's name after
    `<task set>-<quality>-`): evals are the metrics.jsonl evaluation records, updates_per_s its training-speed
    readings (one per logged window)."""
    groups = {}
    for summary in sorted(out.glob("*/seed*/summary.json")):
        d = summary.parent
        args = json.loads((d / "config.json").read_text())["args"]
        records = [json.loads(line) for line in (d / "metrics.jsonl").read_text().splitlines()]
        label = d.parent.name.removeprefix(f"{args['task_set']}-{args['quality']}-")
        groups.setdefault((args["task_set"], args["quality"], label), []).append(
            {"seed": args["seed"], "steps": args["steps"], "summary": json.loads(summary.read_text()),
             "evals": [r for r in records if "eval" in r],
             "updates_per_s": [r["updates_per_s"] for r in records if "updates_per_s" in r]})
    for runs in groups.values():
        runs.sort(key=lambda r: r["seed"])
    return groups


def metric(ts: envs.TaskSet) -> tuple[str, str, float]:
    """What a task set's tables show (train.metric): win rate % (StarCraft, CN) or return (MaMuJoCo)."""
    return train.metric(envs.get_task(ts.train[0], ts.env))


def cell(row: dict, what=train.WIN_RATE) -> str:
    key, _, scale = what
    m, s = scale * row[f"{key}_mean"], scale * row[f"{key}_std"]
    return f"{m:.1f} ± {s:.1f}" if row["seeds"] > 1 else f"{m:.1f}"


def average_tasks(rows: list[dict]) -> dict[str, list[str]]:
    """The tasks each average row of `rows` (train.results_table's) is taken over."""
    names = {f"{g}_avg": [r["task"] for r in rows if r["group"] == g] for g in ("source", "unseen")}
    return {**names, "overall_avg": names["source_avg"] + names["unseen_avg"]}


def behaviour_column(ref: dict, rows: list[dict], scale: float = 100.0) -> list[str]:
    """The behaviour policy's win rate (x `scale`: %) or return per task (n/a where it was not
    measured) and its averages over the same tasks as our average rows (blank unless every task has one)."""
    names = average_tasks(rows)
    def avg(task):
        vals = [ref.get(n) for n in names[task]]
        return "" if not vals or None in vals else f"*{scale * np.mean(vals):.1f}*"
    return [avg(r["task"]) if r["group"] == "avg" else "n/a" if ref.get(r["task"]) is None
            else f"{scale * ref[r['task']]:.1f}" for r in rows]


def paper_column(per_task: dict, rows: list[dict]) -> list[str]:
    """The paper's numbers for one (task set, quality, method), aligned with our `rows`: per-task
    means, source / unseen averages of those, and the paper's own Avg row as the overall average."""
    avg = {k: np.mean([per_task[n][0] for n in names]) for k, names in average_tasks(rows).items()}
    avg["overall_avg"] = per_task["avg"][0]
    return [f"{per_task[r['task']][0]:.1f}" if r["group"] != "avg" else f"*{avg[r['task']]:.1f}*" for r in rows]


def averages_table(title: str, q: str, table: dict, labels: list[str], table4: dict | None = None,
                   what=train.WIN_RATE) -> str:
    """Table 4's layout for one quality: each configuration's number of seeds and averages; with
    `table4` (the paper's ablation numbers of this task set) those beside."""
    head = ["configuration", "seeds", "source avg", "unseen avg", "overall avg"]
    head += ["paper Table 4: seen", "paper Table 4: unseen"] if table4 is not None else []
    lines = [f"### {title}, average {what[1]} (mean ± std over seeds)", "",
             "| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for label in labels:
        avg = {r["task"]: r for r in table[(q, label)] if r["group"] == "avg"}
        cells = [label, str(avg["overall_avg"]["seeds"]),
                 *(cell(avg[k], what) for k in ("source_avg", "unseen_avg", "overall_avg"))]
        if table4 is not None:
            cells += [str(table4.get(label, {}).get(k, "")) for k in ("source_avg", "unseen_avg")]
        lines.append("| " + " | ".join(cells) + " |")
    if table4 is not None:
        lines += ["", "Table 4's numbers are means over the paper's four dataset qualities (expert, medium, "
                      "medium-expert, medium-replay) at 30,000 steps; this table has one quality."]
    return "\n".join(lines)


LATE = 3   # evaluations in the late average: the final one alone is one noisy point of a curve


def curve(runs: list[dict], names: list[str], key: str) -> tuple[list[int], np.ndarray]:
    """The updates that every seed evaluated and, at each, every seed's average over the tasks
    `names` of metric `key`: ([evals], [seeds, evals])."""
    updates = sorted(set.intersection(*[{e["update"] for e in r["evals"]} for r in runs]))
    per = [[np.mean([e["eval"][n][key] for n in names]) for e in r["evals"] if e["update"] in updates] for r in runs]
    return updates, np.array(per)


def late_average(runs: list[dict], names: list[str], key: str, k: int = LATE) -> tuple[np.ndarray, list[int]]:
    """Per seed, the mean over the last `k` evaluations of its `curve`; returns that [seeds] array
    and the updates it covers."""
    updates, per = curve(runs, names, key)
    return per[:, -k:].mean(1), updates[-k:]


def late_table(ts, configs: dict, what=train.WIN_RATE) -> str:
    """The number of seeds and the source / unseen / overall averages of each configuration over the
    last LATE evaluations (late_average), mean ± std over seeds: a level less sensitive to where a
    noisy curve ends."""
    key, label, _ = what
    groups = {"source avg": list(ts.train), "unseen avg": [n for n in ts.eval if n not in ts.train],
              "overall avg": list(ts.eval)}
    lines = []
    for (q, algo), runs in configs.items():
        cells = []
        for names in groups.values():
            per, updates = late_average(runs, names, key)
            cells.append(cell({f"{key}_mean": per.mean(), f"{key}_std": per.std(), "seeds": len(per)}, what))
        lines.append(f"| {algo} ({q}) | {len(runs)} | {', '.join(map(str, updates))} | " + " | ".join(cells) + " |")
    return "\n".join([f"### {ts.name}: average {label} over the last {LATE} evaluations (mean ± std over seeds)", "",
                      "| configuration | seeds | updates | " + " | ".join(groups) + " |", "|---" * (len(groups) + 3) + "|",
                      *lines])


def report(out: Path) -> str:
    """Write every table and learning curve of `out` from its finished trials; returns the Markdown.

    Beside our columns: the behaviour policy's win rate (computed by the sweep's driver) and, where
    the paper reports the same task set, quality and method, the paper's number (results/paper.json);
    with two or more of STAIRS and its ablations on one quality, a Table-4 layout, and with public-code
    options, their averages beside STAIRS's; then every configuration's averages over its last
    evaluations (late_table) and its training speed."""
    groups = finished(out)
    if not groups:
        train.fail(f"--report {out}: no finished trials there (looked for */seed*/summary.json)")
    paper = json.loads(PAPER.read_text())
    mds = []
    for ts_name in sorted({k[0] for k in groups}, key=list(envs.TASK_SETS).index):
        ts, ts_dir = envs.TASK_SETS[ts_name], out / ts_name
        what = metric(ts)
        columns = sorted(((k[1], k[2]) for k in groups if k[0] == ts_name),
                         key=lambda c: (envs.QUALITIES.index(c[0]), *column_order(c[1])))
        qualities = list(dict.fromkeys(q for q, _ in columns))
        algos = {q: [a for qq, a in columns if qq == q] for q in qualities}
        refs = {}
        for q in qualities:
            path = ts_dir / f"behaviour-{q}.json"
            refs[q] = json.loads(path.read_text())["reference"] if path.exists() else {}
        table, long_rows = {}, []
        for q, algo in columns:
            runs = groups[(ts_name, q, algo)]
            steps = sorted({r["steps"] for r in runs})
            title = f"{algo} on {ts_name}, {q} data, {'/'.join(map(str, steps))} steps, seeds {[r['seed'] for r in runs]}"
            md, rows = train.results_table([r["summary"] for r in runs], ts, refs[q], title, what)
            train.write_results(out / f"{ts_name}-{q}-{algo}", md, rows, {"seeds": [r["seed"] for r in runs]})
            table[(q, algo)] = rows
            long_rows += [{"quality": q, "algo": algo, **row} for row in rows]
        first = table[columns[0]]
        header, cols = [], []                                # cols: one list of cells (aligned with `first`) each
        for q in qualities:
            n_seeds = max(r["seeds"] for a in algos[q] for r in table[(q, a)])
            for algo in algos[q]:
                header.append(f"{q}: {algo}")
                cols.append([cell(r, what) + ("" if r["seeds"] == n_seeds else f" (n={r['seeds']})") for r in table[(q, algo)]])
            header.append(f"{q}: behaviour")
            cols.append(behaviour_column(refs[q], first, what[2]))
            for algo in PAPER_ALGOS:
                per_task = paper["per_task"].get(ts_name, {}).get(q, {}).get(algo)
                if algo in algos[q] and per_task:
                    header.append(f"{q}: {algo} (paper)")
                    cols.append(paper_column(per_task, first))
        lines = [f"### {ts_name}: {what[1]}, mean ± std over seeds", "",
                 "| task | " + " | ".join(header) + " |", "|---" * (len(header) + 1) + "|"]
        for i, row in enumerate(first):
            if i == 0 or (row["group"] != first[i - 1]["group"] and row["group"] != "avg"):
                lines.append(f"| **{row['group'].capitalize()} tasks** |" + " |" * len(header))
            label = row["task"] if row["group"] != "avg" else f"*{row['task'].replace('_avg', '').capitalize()} avg*"
            lines.append(f"| {label} | " + " | ".join(c[i] for c in cols) + " |")
        for q in qualities:
            ablations = [a for a in algos[q] if a in stairs.ALGOS[:7]]
            if len(ablations) > 1:
                lines += ["", averages_table(f"{ts_name}: ablations on {q} data", q, table, ablations,
                                             paper["ablation"].get(ts_name, {}), what)]
            options = [a for a in algos[q] if a.startswith("stairs+public_")]
            if options and "stairs" in algos[q]:
                lines += ["", averages_table(f"{ts_name}: the public code's options one at a time, {q} data", q,
                                             table, ["stairs", *options], what=what)]
        configs = {c: groups[(ts_name, *c)] for c in columns}
        lines += ["", late_table(ts, configs, what)]
        lines += ["", "Training speed per trial (mean over its logged windows, updates/s): " + "; ".join(
            f"{a} ({q}) {np.mean([np.mean(r['updates_per_s']) for r in groups[(ts_name, q, a)]]):.2f}"
            for q, a in columns) + "."]
        unfinished = sorted(str(d.relative_to(out)) for d in out.glob(f"{ts_name}-*/seed*")
                            if not (d / "summary.json").exists())
        if unfinished:
            lines += ["", "Trials without results: " + ", ".join(
                d + (f" ({(out / d / 'error.txt').read_text().strip()})" if (out / d / "error.txt").exists() else "")
                for d in unfinished)]
        md = "\n".join(lines)
        train.write_results(ts_dir, md, long_rows, {"task_set": ts_name, "columns": [list(c) for c in columns],
                                                    "unfinished": unfinished})
        plot_curves(configs, ts, refs, ts_dir / "learning_curve.png", what)
        mds.append(md)
    return "\n\n".join(mds)


def column_order(label: str) -> tuple[int, int]:
    """Sort key of a report column: the algorithm's place in stairs_td3bc.ALL_ALGOS, then its public-code
    option ("stairs" before "stairs+public_a" ... "stairs+public_double_q", in stairs_public.PUBLIC_CODE's order)."""
    algo, _, option = label.partition("+public_")
    return stairs_td3bc.ALL_ALGOS.index(algo), (list(stairs_public.PUBLIC_CODE).index(option) + 1 if option else 0)


def plot_curves(configs: dict, ts, refs: dict, path: Path, what=train.WIN_RATE):
    """Source and unseen average win rate (or return: `what`, train.metric) vs update, mean (line) and
    std (band) over seeds; the behaviour policy's average of each quality as a dashed line."""
    key, label, scale = what
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    unseen = [n for n in ts.eval if n not in ts.train]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    for (q, algo), runs in configs.items():
        for ax, names in zip(axes, (ts.train, unseen)):
            updates, per = curve(runs, names, key)
            per = per * scale                                                          # [seeds, evals]
            ax.plot(updates, per.mean(0), "o-", ms=3, label=f"{algo} ({q})")
            ax.fill_between(updates, per.mean(0) - per.std(0), per.mean(0) + per.std(0), alpha=0.2)
    for q, ref in refs.items():
        for ax, names in zip(axes, (ts.train, unseen)):
            if ref and all(n in ref for n in names):
                ax.axhline(scale * np.mean([ref[n] for n in names]), ls="--", lw=1, color="gray")
                ax.annotate(f"behaviour ({q})", (0, scale * np.mean([ref[n] for n in names])), xycoords=("axes fraction", "data"),
                            fontsize=7, color="gray", va="bottom")
    axes[0].set(title=f"{ts.name}: source tasks (avg)", xlabel="update", ylabel=label,
                **({"ylim": (-2, 102)} if key == "win_rate" else {}))
    axes[1].set(title=f"{ts.name}: unseen tasks (avg)", xlabel="update")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def readme(path: Path) -> int:
    """Rebuild every `<!-- report: DIR -->` ... `<!-- /report -->` block of `path` from DIR's
    finished trials (DIR relative to the file); returns the number of blocks."""
    text = path.read_text()
    blocks = README_BLOCK.findall(text)
    if not blocks:
        train.fail(f"--readme {path}: no '<!-- report: DIR -->' ... '<!-- /report -->' blocks in it")
    new = README_BLOCK.sub(lambda m: m[1] + report(path.parent / m[2]) + "\n" + m[4], text)
    atomic_write(path, new)
    return len(blocks)


# ----------------------------------------------------------------------------------------------


def main(argv=None):
    ns = parse_args(argv)
    with command_line():
        run(ns)


def run(ns):
    """The command line's work: --report, --readme, or run the grid's pending trials."""
    if ns.report:
        print(report(Path(ns.report)))
        return
    if ns.readme:
        print(f"{ns.readme}: {readme(Path(ns.readme))} result blocks rebuilt")
        return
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
    tables = report(out) if any(out.glob("*/seed*/summary.json")) else "no finished trials yet"
    print("\n" + tables + f"\n\nsweep folder: {out}  ({len(pending)} ran, {len(skipped)} skipped, "
          f"{len(resumed)} resumed, {len(failed)} failed; {time.perf_counter() - t0:.0f} s)")
    for name, err in failed.items():
        print(f"failed: {name}: {err}", file=sys.stderr)
    if failed:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
