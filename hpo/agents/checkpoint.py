"""A training run's checkpoint: everything `train --resume` needs to continue exactly, written
without pickle (JSON, npz and torch tensors read with `weights_only`), so a crafted checkpoint
cannot run code when it is loaded.

    <run>/checkpoint/   weights.pt (torch state dicts and RNG), replay_buffer.npz, arrays.npz
                        (last observation, noise, env arrays) and state.json (counters, RNG, env
                        and curve state)

It is written aside (`checkpoint.tmp`) and swapped in, so a kill leaves the old or the new one;
the run directory deletes it when the run finishes (hpo.agents.rundir.CHECKPOINT_DIRS).
"""
from __future__ import annotations

import json
import pickle
import random
import shutil
import warnings
import zipfile
from pathlib import Path
from typing import Any, Callable

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.save_util import recursive_getattr

from envs.errors import InputError
from hpo.agents import build, envstate, schema
from hpo.common import files

# the replay buffer's arrays (SB3 ReplayBuffer), saved as npz instead of SB3's pickle
BUFFER_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


class Checkpoint:
    """The checkpoint of the run directory `run` (a path)."""

    def __init__(self, run: str | Path):
        self.run = Path(run)

    def directory(self) -> Path | None:
        # "checkpoint.old" is the only one left if a run died between the renames in save_checkpoint
        for name in ("checkpoint", "checkpoint.old"):
            if (self.run / name / "state.pkl").is_file():
                raise InputError(f"{self.run / name}: a pickled checkpoint of an earlier version is not "
                                 f"loaded (unpickling can run code); delete {name}/ to restart the run")
            if (self.run / name / "state.json").is_file():
                return self.run / name
        return None

    def save(self, model: OffPolicyAlgorithm, curve_state: dict[str, Any], wall_s: float) -> None:
        """Weights, replay buffer and the rest of the state (JSON, npz, torch tensors: nothing
        pickled), written aside and then swapped in."""
        try:
            self._write(model, curve_state, wall_s)
        except OSError as exc:
            raise InputError(f"--out {self.run}: cannot write the checkpoint ({exc.strerror or exc})") from None

    def _write(self, model: OffPolicyAlgorithm, curve_state: dict[str, Any], wall_s: float) -> None:
        tmp, final, old = (self.run / name for name in ("checkpoint.tmp", "checkpoint", "checkpoint.old"))
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        _, variables = model._get_torch_save_params()
        torch.save({"parameters": model.get_parameters(), "torch_rng": torch.get_rng_state(),
                    "variables": {name: recursive_getattr(model, name).detach() for name in variables}},
                   tmp / "weights.pt")
        buffer = model.replay_buffer
        np.savez(tmp / "replay_buffer.npz", pos=buffer.pos, full=buffer.full,
                 **{name: getattr(buffer, name) for name in BUFFER_ARRAYS})
        try:
            env_tree, env_arrays = envstate.capture(model.get_env().envs[0])
        except envstate.NotCapturable as exc:  # such a plant resumes with a fresh episode
            warnings.warn(f"checkpoint without the env state ({exc})")
            env_tree, env_arrays = None, {}
        noise = model.action_noise
        arrays = {"last_obs": model._last_obs, "last_episode_starts": model._last_episode_starts,
                  **{f"env:{key}": value for key, value in env_arrays.items()}}
        if noise is not None:
            arrays["noise_prev"] = noise.noise_prev
        np.savez(tmp / "arrays.npz", **arrays)
        name, keys, pos, has_gauss, cached = np.random.get_state()
        version, python_state, gauss = random.getstate()
        state = {
            "model": {"num_timesteps": model.num_timesteps, "n_updates": model._n_updates,
                      "episode_num": model._episode_num,
                      "progress_remaining": model._current_progress_remaining},
            "rng": {"numpy": [name, keys.tolist(), pos, has_gauss, cached],
                    "python": [version, list(python_state), gauss]},
            "curve": curve_state,
            "env": env_tree,
            "wall_s": wall_s,
        }
        (tmp / "state.json").write_text(json.dumps(state))
        if final.exists():
            final.rename(old)
        tmp.rename(final)
        shutil.rmtree(old, ignore_errors=True)

    def load(self, spec: schema.RunSpec, seed: int, device: str,
                        fresh_env: Callable[[], gym.Env]) -> tuple[OffPolicyAlgorithm, dict[str, Any]] | None:
        """(model with its env and replay buffer, saved state), or None without a checkpoint.

        The model is built from `spec` on `fresh_env()` and the checkpoint's data written into
        it; the env gets its saved state, or a fresh episode when the checkpoint holds none.
        The global RNGs are restored here; the caller restores the noise and curve state.
        InputError if the checkpoint is damaged.
        """
        ckpt = self.directory()
        if ckpt is None:
            return None
        model = build.build_model(spec.config, fresh_env(), algo=spec.algo, seed=seed, total_steps=spec.steps,
                                   device=device)
        try:
            state = json.loads(files.read_bytes(ckpt / "state.json", files.JSON_MAX))
            weights = torch.load(files.check_regular(ckpt / "weights.pt", files.MODEL_MAX), map_location=model.device,
                                 weights_only=True)
            model.set_parameters(weights["parameters"], exact_match=True, device=model.device)
            for name, value in weights["variables"].items():
                recursive_getattr(model, name).data.copy_(value)
            buffer = model.replay_buffer
            with np.load(files.check_regular(ckpt / "replay_buffer.npz", files.ARRAYS_MAX)) as stored:
                for name in BUFFER_ARRAYS:
                    getattr(buffer, name)[...] = _same_shape(stored[name], getattr(buffer, name), name)
                buffer.pos, buffer.full = int(stored["pos"]), bool(stored["full"])
            with np.load(files.check_regular(ckpt / "arrays.npz", files.ARRAYS_MAX)) as stored:
                arrays = {key: stored[key] for key in stored.files}
            counters = state["model"]
            model.num_timesteps, model._n_updates = int(counters["num_timesteps"]), int(counters["n_updates"])
            model._episode_num = int(counters["episode_num"])
            model._current_progress_remaining = float(counters["progress_remaining"])
            if model.action_noise is not None:
                model.action_noise.noise_prev = _same_shape(arrays["noise_prev"], model.action_noise.noise_prev,
                                                            "noise_prev")
            venv = model.get_env()
            if state["env"] is not None:
                envstate.restore(venv.envs[0], state["env"],
                                 {key[4:]: value for key, value in arrays.items() if key.startswith("env:")})
                model._last_obs = arrays["last_obs"]
                model._last_episode_starts = arrays["last_episode_starts"]
                venv._reset_seeds()        # the env continues: the seed set at build time is not applied
            else:
                # the model's build seeded the env with the run's seed: draw episodes not seen yet instead
                venv.seed((seed + model.num_timesteps) % (schema.MAX_SEED + 1))
            name, keys, pos, has_gauss, cached = state["rng"]["numpy"]
            np.random.set_state((name, np.array(keys, dtype=np.uint32), pos, has_gauss, cached))
            version, python_state, gauss = state["rng"]["python"]
            random.setstate((version, tuple(python_state), gauss))
            torch.set_rng_state(weights["torch_rng"])
        except (OSError, EOFError, ValueError, KeyError, TypeError, RuntimeError, IndexError,
                pickle.UnpicklingError, zipfile.BadZipFile) as exc:
            # json.JSONDecodeError is a ValueError
            raise InputError(f"{ckpt}: damaged checkpoint ({build.error_summary(exc)}); "
                             f"delete it to restart the run") from None
        state["noise"] = None if model.action_noise is None else model.action_noise.noise_prev.copy()
        return model, state


def _same_shape(stored: np.ndarray, current: np.ndarray, name: str) -> np.ndarray:
    if stored.shape != current.shape:
        raise ValueError(f"{name} has shape {stored.shape}, the run needs {current.shape}")
    return stored
