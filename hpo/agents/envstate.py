"""The plain-data state of a training env stack, saved as JSON and numpy arrays (no pickle).

A checkpoint must not be able to run code when it is loaded, so the env is not pickled: its
state is read attribute by attribute from the wrappers and the plant (numbers, strings,
arrays, numpy Generators, lists, tuples and str-keyed dicts of those) and written onto a freshly built env of
the same configuration. What the fresh env rebuilds from the configuration is skipped:
gymnasium spaces, frozen dataclasses (parameters), callables. Anything else (an object of a
foreign package, e.g. gym-electric-motor's ODE solver) raises `NotCapturable`: the trainer
then resumes with a fresh episode at the global step.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import numpy as np

from envs.errors import InputError

# packages whose objects are walked into; the rest of the world is opaque
_WALKED = ("envs.", "hpo.", "gymnasium.", "stable_baselines3.common.monitor")
_SCALARS = (type(None), bool, int, float, str)


class NotCapturable(TypeError):
    """The env holds state that is not plain data."""


def _static(value: Any) -> bool:
    """Rebuilt identically from the run's configuration, so not part of the state."""
    frozen = dataclasses.is_dataclass(value) and value.__dataclass_params__.frozen
    return isinstance(value, gym.spaces.Space) or frozen or callable(value)


def capture(env: gym.Env) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(JSON-able tree, arrays by key) of `env`'s state; NotCapturable if it is not plain data."""
    arrays: dict[str, np.ndarray] = {}
    seen: dict[int, str] = {}             # shared arrays and generators stay shared

    def node(value: Any, path: str) -> dict[str, Any]:
        if isinstance(value, _SCALARS):
            return {"value": value}
        if isinstance(value, (np.ndarray, np.random.Generator)) and id(value) in seen:
            return {"ref": seen[id(value)]}
        if isinstance(value, (np.ndarray, np.generic)):
            if value.dtype.hasobject:
                raise NotCapturable(f"{path}: an object array")
            seen[id(value)] = path
            arrays[path] = np.asarray(value)
            return {"array": path, "scalar": isinstance(value, np.generic)}
        if isinstance(value, np.random.Generator):
            seen[id(value)] = path
            return {"generator": value.bit_generator.state}
        if isinstance(value, (list, tuple)):
            items = [node(item, f"{path}.{i}") for i, item in enumerate(value)]
            return {"tuple" if isinstance(value, tuple) else "list": items}
        if isinstance(value, dict) and all(isinstance(key, str) for key in value):
            return {"dict": {key: node(item, f"{path}.{key}") for key, item in value.items()}}
        if type(value).__module__.startswith(_WALKED) and hasattr(value, "__dict__"):
            return {"object": type(value).__qualname__,
                    "attrs": {k: node(v, f"{path}.{k}") for k, v in vars(value).items() if not _static(v)}}
        raise NotCapturable(f"{path}: a {type(value).__module__}.{type(value).__qualname__}")

    return node(env, "env"), arrays


def restore(env: gym.Env, tree: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    """Write the state `capture` read onto `env`, a fresh env of the same configuration.

    InputError if the state does not fit `env` (a damaged checkpoint).
    """
    made: dict[str, Any] = {}

    def value_of(node: dict[str, Any], path: str, current: Any) -> Any:
        if "value" in node:
            return node["value"]
        if "ref" in node:
            return made[node["ref"]]
        if "array" in node:
            array = np.array(arrays[node["array"]])
            made[path] = array[()] if node["scalar"] else array
            return made[path]
        if "generator" in node:
            state = node["generator"]
            generator = np.random.Generator(getattr(np.random, state["bit_generator"])())
            generator.bit_generator.state = state
            made[path] = generator
            return generator
        if "list" in node or "tuple" in node:
            items = [value_of(item, f"{path}.{i}", None) for i, item in enumerate(node.get("list", node.get("tuple")))]
            return items if "list" in node else tuple(items)
        if "dict" in node:
            return {key: value_of(item, f"{path}.{key}", None) for key, item in node["dict"].items()}
        if current is None or type(current).__qualname__ != node["object"]:
            raise KeyError(path)
        for name, child in node["attrs"].items():
            setattr(current, name, value_of(child, f"{path}.{name}", getattr(current, name, None)))
        return current

    try:
        value_of(tree, "env", env)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise InputError(f"the checkpoint's env state does not fit this run's env ({exc.__class__.__name__}: "
                         f"{exc})") from None
