"""Tools over runs and results, each a command (`python -m tools.NAME`): the results pages, figures,
replays, benchmarks, the reproduction check and the HalfCheetah behaviour policy."""
