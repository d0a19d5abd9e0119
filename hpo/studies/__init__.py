"""Optuna studies behind `sec-hpo study`, one module per job (import the one you need; this
package imports nothing):

- `specs`: the value objects of a definition (sampler, pruner, seed pool, objective, ...), a leaf;
- `definition`: the study definition file and its parser (format: README, "Study definition files");
- `problem`, `kinds`: what a kind of study problem offers the engine, and the kinds by method
  (`agent_problem` with `agent_objective`, `pi_problem`, and the sweeps' `hpo.sweeps.problem`);
- `objectives`: what a trial does with its seeds (per-seed metrics, aggregates, failures, pruning
  across seeds, the env steps spent), for every kind of problem;
- `fingerprint`, `samplers`, `store`: a definition's fingerprint, its sampler and pruner, and a
  study as stored (opened with its definition);
- `engine`: launch, resume and serve (worker processes, leases, the budget);
- `results`: status, the list of studies, the best trials, the trials table (export) and the
  best trial's run file.
"""
