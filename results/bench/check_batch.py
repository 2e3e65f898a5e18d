"""What `stairs.check_batch` (the shape, dtype and action-range check every loss call runs) costs per
training update: marine_easy medium data, 32-episode batches of 3m / 5m / 10m in turn, the paper's
STAIRS learner, one torch thread; each check and each update timed in CPU seconds, interleaved, the
first three of each left out (warm-up).

    python results/bench/check_batch.py --data-dir data > results/bench/check_batch.txt
"""
import argparse
import os
import sys
import time

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..")
sys.path.insert(0, ROOT)
import numpy as np  # noqa: E402
import torch  # noqa: E402

import envs  # noqa: E402
import stairs  # noqa: E402
import train  # noqa: E402
from training import algorithms, learners  # noqa: E402

p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
p.add_argument("--data-dir", default="data")
p.add_argument("--updates", type=int, default=24)
a = p.parse_args()
torch.set_num_threads(1)
args = train.Args(task_set="marine_easy", quality="medium", data_dir=a.data_dir, threads=1)
ts = envs.TASK_SETS["marine_easy"]
stores, _ = train.load_task_data(args, ts.env, ts, torch.device("cpu"))
first = envs.get_task(ts.train[0], ts.env)
learner = algorithms.learner_type(first, "stairs")(algorithms.model_config(args, first),
                                                   learners.TrainingConfig.of(args), torch.device("cpu"))
rng, gen = np.random.default_rng(0), torch.Generator().manual_seed(0)
update_s, check_s = [], []
for u in range(a.updates):
    store = stores[ts.train[u % len(ts.train)]]
    batch = store.batch(rng.choice(len(store), 32, replace=False))
    t = time.process_time()
    stairs.check_batch(batch, learner.cfg)
    check_s.append(time.process_time() - t)
    t = time.process_time()
    learner.update(batch, gen, u)                          # its loss runs check_batch once more
    update_s.append(time.process_time() - t)
update, check = np.mean(update_s[3:]), np.mean(check_s[3:])
print(f"torch {torch.__version__}, {a.updates - 3} timed updates, CPU seconds per call")
print(f"update (with its one check_batch): {update * 1e3:.1f} ms; check_batch alone: {check * 1e3:.3f} ms; "
      f"check_batch's share of an update: {100 * check / update:.3f}%")
