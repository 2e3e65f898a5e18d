"""The worlds: one file per simulator with its behaviour policies (SMAX, SMAC, grid CN, MPE, MaMuJoCo),
their registry and task sets, and the offline datasets; `envs` at the top level re-exports them."""
