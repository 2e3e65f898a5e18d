"""The paper's variants and the baselines, each built on `stairs` (the paper): the authors' public-code
options, STAIRS with TD3+BC for continuous actions, ODIS, HiSSD and behaviour cloning."""
