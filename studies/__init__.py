"""Experiments as data (YAML), shipped in the wheel: run files (runs/), study definitions
(search/) and the scales of the paper pipeline (paper/); see studies/README.md. Code reads them
through hpo.common.experiments, never by a path relative to the source tree."""
