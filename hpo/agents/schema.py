"""The hyperparameter table as one typed schema (docs/hyperparameters.md lists it with the paper's
values): validation, the paper's configuration and `RunSpec`, what one training run is.

Every row of the paper's table is a `Field`: its type, range, search scale, default (the
paper's best), the methods it exists for and the algorithms that use it. Validation, the Optuna
search space (hpo.agents.search), the CLI help and the report tables all read `FIELDS`; nothing
else repeats a range or a default.

A config is a flat mapping `{field name: value}`. `validate(config, method, algo)` fills the
defaults and raises `InputError` naming the field and its allowed range; it returns a `Config`,
which remembers what it was validated for, so passing it on (a `RunSpec`, a sweep cell, a run
record) never validates it again. Step-valued parameters (decay starts and ends, the buffer
size) are fractions of the training budget N, so a config transfers across budgets; episode
length, train frequency and learning starts are env steps. Run files: hpo.agents.runfile.
"""
from __future__ import annotations

import math
import numbers
import re
from dataclasses import dataclass, field
from typing import Any, Literal

from envs.errors import InputError
from envs.registry import benchmark_names

METHODS = ("sec-ddpg", "ddpg")
ALGOS = ("ddpg", "td3", "sac")
# sb3: one stable-baselines3 agent per process; batched: the seeds of one configuration as one
# computation (hpo.agents.batched, no checkpoints or periodic evaluation), for these benchmarks
# and algorithms only
ENGINES = ("sb3", "batched")
# studies and sweeps also train on the population engine (members of different configurations)
POPULATION_ENGINES = (*ENGINES, "population")
BATCHED_BENCHMARKS = ("grid", "drive")   # those whose Benchmark has a vector_env
BATCHED_ALGOS = ("ddpg", "td3")
BOTH = frozenset(METHODS)
SEC_ONLY = frozenset({"sec-ddpg"})
ALL_ALGOS = frozenset(ALGOS)
# SAC explores with its stochastic policy; OU action noise belongs to the deterministic ones
NOISE_ALGOS = frozenset({"ddpg", "td3"})

PAPER_STEPS = 5_000_000      # the paper's N
MAX_STEPS = 1_000_000_000    # training steps of one run at most (200 x the paper's)
MAX_THREADS = 1024           # torch threads of one run at most
MAX_BATCH = 4096             # seeds (or cells) trained as one batch at most
MIN_BUFFER_SAMPLES = 20_000  # the table's lower bound of the replay buffer


@dataclass(frozen=True)
class Field:
    """One hyperparameter. `low`/`high` are inclusive; `log` is the search scale."""

    name: str
    kind: Literal["float", "int", "categorical"]
    default: Any
    help: str
    symbol: str                       # the paper's notation, for report tables
    low: float | None = None
    high: float | None = None
    log: bool = False
    choices: tuple[str, ...] = ()
    unit: str = ""                    # "fraction of N", "env steps", ...
    methods: frozenset[str] = BOTH
    algos: frozenset[str] = ALL_ALGOS
    in_paper: bool = True             # a row of the paper's table (False: an SB3 setting we expose)

    def range_text(self) -> str:
        if self.kind == "categorical":
            return "{" + ", ".join(self.choices) + "}"
        scale = " log" if self.log else ""
        kind = "int " if self.kind == "int" else ""
        return f"{kind}[{self.low:g}, {self.high:g}]{scale}"

    def check(self, value: Any) -> Any:
        """The value converted to the field's type; InputError if it is not allowed."""
        if self.kind == "categorical":
            if value not in self.choices:
                raise InputError(f"{self.name} = {value!r} is not allowed; choose one of {self.range_text()}")
            return value
        number = parse_number(self.name, value)
        if self.kind == "int":
            if number != math.floor(number):
                raise InputError(f"{self.name} = {value!r} must be an integer in {self.range_text()}")
            number = int(number)
        if not self.low <= number <= self.high:
            raise InputError(f"{self.name} = {value!r} is out of range {self.range_text()}")
        return number


_NUMBER_TEXT = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?", re.ASCII)


def parse_number(name: str, value: Any) -> float:
    """A finite number from YAML or the CLI; InputError naming `name` otherwise."""
    # YAML 1.1 reads 1e-4 (no dot) as a string; accept any numeric string, reject bools
    if isinstance(value, bool):
        raise InputError(f"{name} = {value!r} must be a number")
    if isinstance(value, str) and not _NUMBER_TEXT.fullmatch(value.strip()):
        # float() also reads '３２', '1_0', 'nan' and 'infinity': ASCII decimal notation only
        raise InputError(f"{name} = {value!r} must be a number (ASCII digits, e.g. 32, 3e-4)")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} = {value!r} must be a number") from None
    if not math.isfinite(number):
        raise InputError(f"{name} = {value!r} must be finite")
    return number


# Search scales: log where docs/hyperparameters.md says so, and for the final learning rate (its range
# spans 12 decades); linear otherwise, as the table gives them.
_FIELDS = [
    Field("episode_steps", "int", 2811, "episode length K", "K", 1, 5000, unit="env steps"),
    Field("actor_slope", "float", 0.208, "LeakyReLU slope of the actor's hidden layers", "beta_mu",
          1e-3, 0.5, log=True),
    Field("critic_slope", "float", 6.79e-3, "LeakyReLU slope of the critic's hidden layers", "beta_q",
          1e-3, 0.5, log=True),
    Field("actor_layers", "int", 2, "hidden layers of the actor", "l_mu", 1, 4),
    Field("actor_neurons", "int", 25, "neurons per hidden layer of the actor", "n_mu", 10, 200),
    Field("critic_layers", "int", 4, "hidden layers of the critic", "l_q", 1, 4),
    Field("critic_neurons", "int", 295, "neurons per hidden layer of the critic", "n_q", 10, 300),
    Field("learning_rate", "float", 3.75e-4, "learning rate alpha of actor and critic", "alpha",
          1e-6, 5e-2, log=True),
    Field("lr_decay_start", "float", 0.275, "step where the linear learning-rate decay starts",
          "k_alpha0", 0.0, 1.0, unit="fraction of N"),
    # the paper's 0.324 = 1.62e6 / 5e6; the authors' code ended at start + 0.324 (studies/runs/authors_*)
    Field("lr_decay_end", "float", 0.324, "step where the decay reaches the final rate (>= start)",
          "k_alpha1", 0.0, 1.0, unit="fraction of N"),
    Field("final_learning_rate", "float", 3.13e-4, "learning rate after the decay (<= alpha)",
          "alpha_final", 1e-12, 5e-2, log=True),
    Field("optimizer", "categorical", "Adam", "optimizer of actor and critic", "optimizer",
          choices=("Adam", "SGD", "RMSprop")),
    Field("gamma", "float", 0.946, "discount factor (also the reward normalisation 1 - gamma)", "gamma",
          0.5, 0.999),
    Field("buffer_size", "float", 0.774,
          f"replay buffer size; the buffer holds max({MIN_BUFFER_SAMPLES}, fraction N) samples, at most N",
          "M", 0.0, 1.0, unit="fraction of N"),
    Field("batch_size", "int", 261, "mini-batch size", "B", 16, 1024),
    Field("tau", "float", 2.61e-3, "target network update (Polyak) factor", "tau", 1e-4, 0.3, log=True),
    Field("actor_weight_scale", "float", 8.5e-4, "factor on the actor's initial weights", "chi_w",
          5e-5, 0.2, log=True),
    Field("actor_bias_scale", "float", 2e-2, "factor on the actor's initial biases", "chi_b",
          5e-4, 0.2, log=True),
    Field("penalty_p_decay_start", "float", 0.23, "step where kappa_P starts to fall to 0", "k_kappaP0",
          0.0, 1.0, unit="fraction of N", methods=SEC_ONLY),
    Field("penalty_i_decay_start", "float", 0.55, "step where kappa_I starts to fall to 0", "k_kappaI0",
          0.0, 1.0, unit="fraction of N", methods=SEC_ONLY),
    Field("noise_stiffness", "float", 31.58, "OU exploration noise stiffness lambda (dt = ts)", "lambda",
          1.0, 50.0, unit="1/s", algos=NOISE_ALGOS),
    Field("noise_diffusion", "float", 2.6e-2, "OU exploration noise diffusion sigma", "sigma",
          1e-2, 1.0, log=True, algos=NOISE_ALGOS),
    Field("train_freq", "int", 2, "env steps between updates (then one gradient step per env step)",
          "f_train", 1, 15000, unit="env steps"),
    Field("penalty_p", "float", 1.48, "SEC penalty scale kappa_P on |u_P|", "kappa_P", 0.0, 2.0,
          methods=SEC_ONLY),
    Field("penalty_i", "float", 1.13, "SEC penalty scale kappa_I on |u_I|", "kappa_I", 0.0, 2.0,
          methods=SEC_ONLY),
    Field("integrator_gain", "float", 0.31, "SEC integrator scale T_I", "T_I", 5e-3, 2.0, methods=SEC_ONLY),
    # paper semantics: independent of T_I (the authors' code ran T_I * 0.661; studies/authors_*)
    Field("anti_windup_gain", "float", 0.66, "SEC anti-windup scale T_AW", "T_AW", 1e-5, 1.0,
          methods=SEC_ONLY),
    Field("past_measurements", "int", 5, "past measurements xi in the observation", "xi", 0, 50),
    Field("learning_starts", "int", 100, "random-action warm-up before the first update (SB3's default)",
          "k_start", 0, 100_000, unit="env steps", in_paper=False),
]
FIELDS: dict[str, Field] = {f.name: f for f in _FIELDS}


MAX_SEED = 2**32 - 1          # numpy's seeds are 32-bit


def check_seed(seed: Any, name: str = "seed") -> int:
    """A seed in [0, 2**32 - 1] (what numpy and SB3 accept); InputError otherwise."""
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or not 0 <= seed <= MAX_SEED:
        raise InputError(f"{name} = {seed!r} must be an integer in [0, {MAX_SEED}]")
    return int(seed)


def check_choice(name: str, value: Any, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise InputError(f"{name} = {value!r} is not allowed; choose one of {', '.join(choices)}")
    return value


def fields_for(method: str, algo: str = "ddpg") -> list[Field]:
    """The fields that exist for `method` trained with `algo`, in table order."""
    check_choice("method", method, METHODS)
    check_choice("algo", algo, ALGOS)
    return [f for f in _FIELDS if method in f.methods and algo in f.algos]


def field_for(name: str, method: str, algo: str = "ddpg") -> Field:
    """The field `name`; InputError if it is unknown or does not exist for `method`/`algo`."""
    if name not in FIELDS:
        raise InputError(f"unknown hyperparameter {name!r}; known: {', '.join(FIELDS)}")
    f = FIELDS[name]
    if method not in f.methods:
        raise InputError(f"{name} is a SEC hyperparameter; it does not exist for method {method}")
    if algo not in f.algos:
        raise InputError(f"{name} is not used by algo {algo} (only by {', '.join(sorted(f.algos))})")
    return f


class Config(dict):
    """A config `validate` checked for `method`/`algo` (a plain dict to everything else: JSON,
    YAML, equality). A copy made by other means (dataclasses.asdict) has no method and is
    validated again when it is used."""

    def __init__(self, *values: Any, method: str | None = None, algo: str | None = None):
        super().__init__(*values)
        self.method, self.algo = method, algo

    def __reduce__(self):
        return _config, (dict(self), self.method, self.algo)


def _config(values: dict[str, Any], method: str | None, algo: str | None) -> Config:
    return Config(values, method=method, algo=algo)


def validate(config: dict[str, Any], method: str, algo: str = "ddpg") -> Config:
    """The complete config for `method`/`algo`: values checked and converted, defaults filled in.
    A `Config` already validated for the same method and algorithm is returned as it is."""
    if isinstance(config, Config) and (config.method, config.algo) == (method, algo):
        return config
    if not isinstance(config, dict):
        raise InputError(f"a config must be a mapping of hyperparameters, got {type(config).__name__}")
    fields = fields_for(method, algo)
    for name in config:
        field_for(name, method, algo)
    out = {f.name: f.check(config[f.name]) if f.name in config else f.default for f in fields}
    if out["lr_decay_end"] < out["lr_decay_start"]:
        raise InputError(f"lr_decay_end = {out['lr_decay_end']:g} must be in [lr_decay_start = "
                         f"{out['lr_decay_start']:g}, 1]")
    if out["final_learning_rate"] > out["learning_rate"]:
        raise InputError(f"final_learning_rate = {out['final_learning_rate']:g} must be in [1e-12, "
                         f"learning_rate = {out['learning_rate']:g}]")
    return Config(out, method=method, algo=algo)


def paper_config(benchmark: str, method: str, algo: str = "ddpg") -> Config:
    """The paper's best configuration. It was tuned on the grid and used unchanged on the drive."""
    check_choice("benchmark", benchmark, benchmark_names())
    return validate({}, method, algo)


def buffer_samples(buffer_fraction: float, total_steps: int) -> int:
    """Replay buffer capacity: the fraction of N, at least the table's 2e4, never more than N."""
    return int(min(total_steps, max(MIN_BUFFER_SAMPLES, round(buffer_fraction * total_steps))))


MAX_SEEDS = 1_000_000     # seeds in one list (a sweep, a batch)


def parse_seeds(text: str) -> list[int]:
    """'100-131', '0,1,5-7' -> the seeds, in order, without repeats; InputError for anything else.

    ASCII digits only (int() would take '１２' and '1_0'); repeats are found with a set, so the
    longest list allowed (MAX_SEEDS) takes well under a second."""
    seeds: list[int] = []
    seen: set[int] = set()
    for part in str(text).replace(" ", ",").split(","):
        if not part:
            continue
        match = _SEED_PART.fullmatch(part)
        if match is None:
            raise InputError(f"--seeds {text!r}: expected seeds like 100-131 or 0,1,5-7 (ASCII digits)")
        first = int(match.group(1))
        last = int(match.group(2)) if match.group(2) is not None else first
        if first > last:
            raise InputError(f"--seeds {part}: the range is empty (from {first} down to {last}); write {last}-{first}")
        if last > MAX_SEED:
            raise InputError(f"--seeds {part}: seeds must be in [0, {MAX_SEED}]")
        if last - first >= MAX_SEEDS:
            raise InputError(f"--seeds {part}: at most {MAX_SEEDS} seeds")
        new = [seed for seed in range(first, last + 1) if seed not in seen]
        if len(seeds) + len(new) > MAX_SEEDS:
            raise InputError(f"--seeds: at most {MAX_SEEDS} seeds in all")
        seeds.extend(new)
        seen.update(new)
    if not seeds:
        raise InputError(f"--seeds {text!r}: no seeds")
    return seeds


_SEED_PART = re.compile(r"([0-9]{1,12})(?:-([0-9]{1,12}))?", re.ASCII)


def check_threads(threads: int, name: str = "--threads") -> int:
    if isinstance(threads, bool) or not isinstance(threads, int) or not 1 <= threads <= MAX_THREADS:
        raise InputError(f"{name} = {threads!r} must be an integer in [1, {MAX_THREADS}]")
    return threads


def check_batched_supported(benchmark: str, algo: str) -> None:
    """InputError for a benchmark or algorithm the batched engine does not train."""
    if benchmark not in BATCHED_BENCHMARKS:
        raise InputError(f"the batched engine trains benchmark {', '.join(BATCHED_BENCHMARKS)} only, got "
                         f"{benchmark!r} (its plant steps one env at a time; use the sb3 engine)")
    if algo not in BATCHED_ALGOS:
        raise InputError(f"the batched engine trains algo {', '.join(BATCHED_ALGOS)} only, got {algo!r}")


@dataclass
class RunSpec:
    """What to train: benchmark, method, algorithm, budget and the validated hyperparameters."""

    benchmark: str = "grid"
    method: str = "sec-ddpg"
    algo: str = "ddpg"
    steps: int = PAPER_STEPS
    config: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        check_choice("benchmark", self.benchmark, benchmark_names())
        check_choice("method", self.method, METHODS)
        check_choice("algo", self.algo, ALGOS)
        steps = parse_number("steps", self.steps)
        if steps != math.floor(steps) or not 1 <= steps <= MAX_STEPS:
            raise InputError(f"steps = {self.steps!r} must be an integer in [1, {MAX_STEPS:.0e}]")
        self.steps = int(steps)
        self.config = validate(self.config, self.method, self.algo)



def help_table(method: str | None = None) -> str:
    """One line per field (name, range, default, unit): the CLI help and a quick reference."""
    rows = []
    for f in _FIELDS:
        if method is not None and method not in f.methods:
            continue
        tags = []
        if f.methods == SEC_ONLY:
            tags.append("SEC only")
        if f.algos != ALL_ALGOS:
            tags.append("/".join(sorted(f.algos)))
        if f.unit:
            tags.append(f.unit)
        note = f" ({'; '.join(tags)})" if tags else ""
        rows.append(f"  {f.name:<22} {f.range_text():<24} default {f.default!s:<8} {f.help}{note}")
    return "\n".join(rows)
