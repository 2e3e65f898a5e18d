"""Training: the learners of every algorithm, checkpoints and their files, evaluation's attention
statistics, the run and sweep reports and the statistics behind the claims; `train` is its command line."""
