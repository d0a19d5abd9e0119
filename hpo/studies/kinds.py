"""The one list of study problem kinds, by method. Entries are "module:attribute" paths imported on
first use (as the benchmarks of envs.registry), so parsing a definition imports only its own kind
and no module here imports the kinds: a kind may live in a higher room (sweeps) than the studies."""
from __future__ import annotations

from envs.benchmark import resolve
from hpo.agents import schema
from hpo.studies.problem import Problem

_KINDS: dict[str, str | type[Problem]] = {
    **{method: "hpo.studies.agent_problem:AgentProblem" for method in schema.METHODS},
    "pi": "hpo.studies.pi_problem:PIProblem",
    "sweep": "hpo.sweeps.problem:SweepProblem",
}
METHODS = tuple(_KINDS)


def kind_of(method: str) -> type[Problem]:
    """The problem kind of `method` (InputError naming the methods for an unknown one)."""
    kind = _KINDS[schema.check_choice("method", method, METHODS)]
    if isinstance(kind, str):
        kind = _KINDS[method] = resolve(kind)
    return kind
