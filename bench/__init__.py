"""The benchmark harness (`flowmp bench`): the service benchmark through HTTP, the paper
tables against the baselines, and the figures. Results are written beside this package
(RESULTS.md, tables.md, CSV, PNG); study checkpoints live in `bench/checkpoints` of the
source checkout and are not part of the wheel."""
