"""Optuna studies behind `sec-hpo study`, split by job:

- `definition`: the study definition file (format in its docstring), fingerprint, provenance,
  samplers and pruners;
- `problems`: the kinds of study problem (`agent_problem`, `pi_problem`), which parse their part
  of the definition, sign it, run trials, give the paper's parameters and write the best run file;
- `objectives`: what a trial does with its seeds (per-seed metrics, aggregates, failures, pruning
  across seeds, the env steps spent), for every kind of problem;
- `engine`: launch, resume and serve (worker processes, leases, the budget);
- `results`: status, the list of studies, the best trials, the trials table (export) and the
  best trial's run file.
"""
from hpo.studies.definition import (StudyDefinition, describe_changes, fingerprint, fingerprint_parts,
                                    load_definition, parse_definition)
from hpo.studies.engine import launch, open_study, resume, serve
from hpo.studies.problems import diverged
from hpo.studies.results import (StudyStatus, StudySummary, best, export, list_studies, status, top_trials,
                                 trials_frame, trials_text)


def paper_params(definition: StudyDefinition) -> dict:
    """The paper's best configuration (the authors' PI gains) as the study's trial params."""
    return definition.problem.paper_params(definition)


__all__ = ["StudyDefinition", "StudyStatus", "StudySummary", "best", "describe_changes", "diverged", "export",
           "fingerprint", "fingerprint_parts", "launch", "list_studies", "load_definition", "open_study",
           "paper_params", "parse_definition", "resume", "serve", "status", "top_trials", "trials_frame",
           "trials_text"]
