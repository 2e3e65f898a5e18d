"""Bad input and damaged files fed to the command lines as a new user would: each probe runs train.py or
envs.py in a fresh process on the cn grid world (tiny datasets) and records its exit status and last
line; none may end in a traceback. Prints one line per probe and the count.

    python results/faults/probe.py > results/faults/probes.txt        # from the repository's root
"""
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parents[2]


def main():
    work = Path(tempfile.mkdtemp(prefix="stairs-probe-"))
    data = work / "data"
    tiny = ["--task-set", "cn", "--quality", "expert", "--steps", "2", "--eval-interval", "2", "--eval-episodes", "3",
            "--episodes", "12", "--batch-size", "4", "--no-tensorboard"]
    results = []

    def probe(name, args, cmd="train.py"):
        r = subprocess.run([sys.executable, cmd, *args], cwd=ROOT, capture_output=True, text=True, timeout=900)
        last = (r.stderr.strip().replace("\r", "\n").splitlines() or [""])[-1]
        results.append("Traceback" in r.stderr)
        print(f"{'TRACEBACK' if results[-1] else 'no traceback':12} exit {r.returncode:3}  {name}: {last[:150]}",
              flush=True)

    run = lambda *extra, data_dir=data: [*tiny, "--data-dir", str(data_dir), "--out", str(work / "runs"), *extra]
    probe("a good run (makes the data and a checkpoint)", run())
    ckpt = next((work / "runs").glob("*/seed0/ckpt.pt"))
    a_file = work / "a-file"
    a_file.write_text("x")
    for name, extra in [("--out at a file", ["--out", str(a_file)]), ("--threads 99999", ["--threads", "99999"]),
                        ("--window 10**8", ["--window", "100000000"]), ("--seed 0 0", ["--seed", "0", "0"]),
                        ("--seed -1", ["--seed", "-1"]), ("--grad-clip inf", ["--grad-clip", "inf"]),
                        ("--cfg lam=nan", ["--cfg", "lam=nan"]), ("--cfg gamma=inf", ["--cfg", "gamma=inf"]),
                        ("--cfg mixer_dim=0", ["--cfg", "mixer_dim=0"]),
                        ("--cfg mixer_heads=0", ["--cfg", "mixer_heads=0"]),
                        ("--cfg hypernet_dim=0", ["--cfg", "hypernet_dim=0"]), ("--cfg lr=-1", ["--cfg", "lr=-1"]),
                        ("--cfg T_H=0", ["--cfg", "T_H=0"]), ("--cfg d_own=3", ["--cfg", "d_own=3"]),
                        ("--cfg colour=red", ["--cfg", "colour=red"]),
                        ("--episodes 100 beside a 12-episode cache", ["--episodes", "100"]),
                        ("--attention-task zz", ["--attention-task", "zz"]),
                        ("--resume a folder", ["--resume", str(work)]),
                        ("--resume with a smaller --steps", ["--steps", "1", "--resume", str(ckpt)]),
                        ("--resume with another --algo", ["--algo", "updet-m", "--resume", str(ckpt)]),
                        ("--eval-only a missing file", ["--eval-only", str(work / "none.pt")]),
                        ("--algo bc-t --public-code", ["--algo", "bc-t", "--public-code"]),
                        ("--algo odis --overlap", ["--algo", "odis", "--overlap"])]:
        probe(name, run(*extra))
    probe("--data-dir at a file", run(data_dir=a_file))
    probe("--resume with the default flags", ["--resume", str(ckpt), "--data-dir", str(work / "fresh")])
    empty = work / "empty.pt"
    empty.write_bytes(b"")
    probe("--resume an empty checkpoint", run("--resume", str(empty)))
    probe("--eval-only an empty checkpoint", ["--eval-only", str(empty)])
    for damage in ("cut short", "empty", "without 'state'", "an inf in 'state'", "action -2", "a folder at its path"):
        d = work / f"data-{damage.replace(' ', '-')}"
        shutil.copytree(data, d)
        f = d / "grid" / "cn-2" / "expert" / "part_0.h5"
        if damage == "cut short":
            f.write_bytes(f.read_bytes()[:3000])
        elif damage == "empty":
            f.write_bytes(b"")
        elif damage == "a folder at its path":
            f.unlink()
            f.mkdir()
        else:
            with h5py.File(f, "r+") as h:
                if damage == "without 'state'":
                    del h["state"]
                elif damage == "action -2":
                    a = h["actions"][()]
                    a[0, 0, 0, 0] = -2
                    h["actions"][...] = a
                else:
                    s = h["state"][()]
                    s[0, 0, 0] = np.inf
                    h["state"][...] = s
        probe(f"a dataset {damage}", run(data_dir=d))
    for name, args in [("envs.py --episodes 0", ["--episodes", "0"]), ("envs.py --env smax for cn", ["--env", "smax"]),
                       ("envs.py --seed 2**33", ["--seed", str(2**33)]),
                       ("envs.py --data-dir at a file", ["--data-dir", str(a_file)]),
                       ("envs.py --quality medium-replay for cn", ["--quality", "medium-replay"])]:
        probe(name, ["--task-set", "cn", "--data-dir", str(work / "envs-data"), *args], "envs.py")
    print(f"{sum(results)} of {len(results)} probes ended in a traceback")
    shutil.rmtree(work, ignore_errors=True)
    return 1 if any(results) else 0


if __name__ == "__main__":
    sys.exit(main())
