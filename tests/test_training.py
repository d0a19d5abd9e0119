"""Agents and training: reproducibility, exact resume, save/load/evaluate, the paper's network
details, the learning-rate schedule, divergence and the `train` CLI. Tiny networks, ~1-2k steps."""
import json
import threading

import numpy as np
import pandas as pd
import pytest
import torch

from envs.errors import InputError
from envs.registry import get_test_case
from hpo.agents import build, schema
from hpo.agents.callbacks import TrainingDiverged
from hpo.agents.evaluation import evaluate_agent, evaluate_model, load_agent
from hpo.agents.rundir import read_run_record
from hpo.agents.training import train
from hpo.cli.main import main

from helpers import run_cli

pytestmark = pytest.mark.slow

TINY = {"actor_layers": 1, "actor_neurons": 16, "critic_layers": 1, "critic_neurons": 16,
        "episode_steps": 200, "batch_size": 32}
STEPS = 1500


def tiny_spec(method="sec-ddpg", algo="ddpg", steps=STEPS, **config):
    return schema.RunSpec("grid", method, algo, steps, dict(TINY, **config))


def tiny_train(out_dir=None, steps=STEPS, **kwargs):
    options = dict(seed=0, out_dir=out_dir, progress=False)
    options.update(kwargs)
    return train(tiny_spec(steps=steps), **options)


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    """Seed 0, written to a run directory with checkpoints every 500 steps."""
    eval_steps = []
    result = tiny_train(tmp_path_factory.mktemp("run") / "a", checkpoint_every=500,
                        eval_callback=lambda model, step: eval_steps.append(step), eval_every=500)
    return result, eval_steps


def deterministic(curve):
    """The curve without its wall time (the one column a seed does not fix)."""
    return curve.drop(columns="wall_s")


def hpo_case():
    return get_test_case("grid", "hpo", episodes=2, episode_steps=200)


def test_run_directory_and_eval_callback(reference_run):
    result, eval_steps = reference_run
    assert eval_steps == [500, 1000]
    assert {"config.json", "status.json", "curve.csv", "curve.parquet", "model.zip"} <= {
        p.name for p in result.out_dir.iterdir()}
    assert not (result.out_dir / "checkpoint").exists()          # removed once the run finished
    record = read_run_record(result.out_dir)
    assert (record.seed, record.steps, record.method, record.algo) == (0, STEPS, "sec-ddpg", "ddpg")
    assert record.config == schema.validate(TINY, "sec-ddpg")
    assert {"torch", "stable-baselines3", "gymnasium", "numpy", "optuna"} <= set(record.versions)
    assert record.git_revision
    curve = result.curve
    # 7 finished episodes of 200 steps, then the running one as a partial row
    assert list(curve["step"]) == [*range(200, STEPS + 1, 200), STEPS]
    assert list(curve["length"]) == [200] * 7 + [100] and list(curve["partial"]) == [False] * 7 + [True]
    # SEC penalties are on during training and r = (r_task + r_P + r_I)/(1 + kappas) is not r_task
    assert (curve["penalty_p"] < 0).all() and (curve["penalty_i"] < 0).all()
    assert not np.allclose(curve["reward"], curve["reward_task"] * (1 - record.config["gamma"]))
    pd.testing.assert_frame_equal(pd.read_parquet(result.out_dir / "curve.parquet"), curve)
    assert json.loads((result.out_dir / "status.json").read_text())["finished"] is True


def test_same_seed_gives_the_identical_curve_and_another_seed_does_not(reference_run):
    pd.testing.assert_frame_equal(deterministic(tiny_train().curve), deterministic(reference_run[0].curve))
    other = tiny_train(seed=1, steps=600).curve
    assert not np.allclose(other["reward_task"], reference_run[0].curve["reward_task"][:len(other)])


def test_a_killed_run_resumes_exactly(reference_run, tmp_path):
    class Killed(Exception):
        pass

    def kill(model, step):
        if step >= 1100:
            raise Killed

    with pytest.raises(Killed):
        tiny_train(tmp_path, checkpoint_every=500, eval_callback=kill, eval_every=100)
    assert (tmp_path / "checkpoint" / "replay_buffer.npz").is_file()
    with pytest.raises(InputError, match="already holds a training run"):
        tiny_train(tmp_path)
    with pytest.raises(InputError, match="different seed=0"):
        tiny_train(tmp_path, seed=5, resume=True)
    resumed = tiny_train(tmp_path, checkpoint_every=500, resume=True)
    reference = reference_run[0]
    pd.testing.assert_frame_equal(deterministic(resumed.curve), deterministic(reference.curve))
    for a, b in zip(resumed.model.policy.state_dict().values(), reference.model.policy.state_dict().values()):
        assert torch.equal(a, b)


def test_resume_without_a_capturable_env_state_starts_a_fresh_episode_at_the_global_step(tmp_path):
    def make_env_unpicklable_then_die(model, step):
        model.get_env().envs[0].unwrapped.lock = threading.Lock()
        if step >= 600:
            raise KeyboardInterrupt

    with pytest.warns(UserWarning, match="without the env state"), pytest.raises(KeyboardInterrupt):
        tiny_train(tmp_path, steps=1000, checkpoint_every=500, eval_callback=make_env_unpicklable_then_die,
                   eval_every=100)
    resumed = tiny_train(tmp_path, steps=1000, checkpoint_every=500, resume=True)
    sec = resumed.model.get_env().envs[0].get_wrapper_attr("training_step")
    assert sec == resumed.model.num_timesteps == 1000     # the penalty schedule got the global step
    finished = resumed.curve[~resumed.curve["partial"]]
    assert finished["step"].iloc[-1] == 900                # fresh episode from 500: 500 + 2 x 200


def test_save_load_evaluate_gives_the_identical_metric(reference_run):
    result = reference_run[0]
    record = read_run_record(result.out_dir)
    direct = evaluate_model(result.model, record, hpo_case())
    loaded = evaluate_agent(result.out_dir, hpo_case())
    assert loaded.mean_reward == direct.mean_reward
    assert loaded.mean_reward_noise_free == direct.mean_reward_noise_free
    # the agent controller is model.predict(deterministic=True) in the agent's env stack
    agent = load_agent(result.out_dir)
    controller = agent.controller()
    env = controller.wrap_env(hpo_case().make_env())
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(controller(obs), agent.model.predict(obs, deterministic=True)[0])


def test_leaky_relu_slopes_and_actor_init_scaling_survive_save_load(tmp_path):
    def spec(weight_scale, bias_scale):
        return tiny_spec(steps=1000, actor_weight_scale=weight_scale, actor_bias_scale=bias_scale,
                         actor_slope=0.3, critic_slope=0.01)

    def model(weight_scale, bias_scale):
        config = spec(weight_scale, bias_scale).config
        env = build.make_training_env("grid", config, "sec-ddpg", total_steps=1000)
        return build.build_model(config, env, algo="ddpg", seed=7, total_steps=1000)

    # same seed, so the same default init: only the scaling differs (0.2 = the top of both ranges)
    reference, scaled = model(0.2, 0.2), model(1e-3, 0.1)
    for (name, w0), w in zip(reference.policy.actor.named_parameters(), scaled.policy.actor.parameters()):
        factor = 0.1 / 0.2 if name.endswith("bias") else 1e-3 / 0.2
        torch.testing.assert_close(w, w0 * factor, rtol=1e-6, atol=0)
    for a, b in zip(reference.policy.critic.parameters(), scaled.policy.critic.parameters()):
        assert torch.equal(a, b)                                   # the critic is not scaled
    for a, b in zip(scaled.policy.actor.parameters(), scaled.policy.actor_target.parameters()):
        assert torch.equal(a, b)
    scaled.save(tmp_path / "m.zip")
    # a different init (seed), so equal weights below were read from the file
    loaded = build.load_model(tmp_path / "m.zip", spec(1e-3, 0.1), seed=8)

    def slopes(module):
        return {m.negative_slope for m in module.modules() if isinstance(m, torch.nn.LeakyReLU)}

    assert slopes(loaded.policy.actor) == slopes(loaded.policy.actor_target) == {0.3}
    assert slopes(loaded.policy.critic) == {0.01}
    for a, b in zip(scaled.policy.state_dict().values(), loaded.policy.state_dict().values()):
        assert torch.equal(a, b)


def test_learning_rate_schedule_hand_computed():
    schedule = build.LearningRateSchedule(initial=1e-3, final=1e-4, decay_start=0.2, decay_end=0.6)
    assert schedule.at_fraction(0.0) == schedule.at_fraction(0.2) == 1e-3
    assert schedule.at_fraction(0.4) == pytest.approx(5.5e-4)       # halfway: (1e-3 + 1e-4) / 2
    assert schedule.at_fraction(0.5) == pytest.approx(3.25e-4)      # 1e-3 - 0.75 * 9e-4
    assert schedule.at_fraction(0.6) == schedule.at_fraction(1.0) == 1e-4
    assert schedule(1.0 - 0.4) == pytest.approx(5.5e-4)             # SB3 passes progress_remaining


def test_trained_optimizers_follow_the_schedule_and_the_paper_update_rule():
    spec = tiny_spec("ddpg", steps=800, learning_rate=1e-3, final_learning_rate=2e-4, lr_decay_start=0.0,
                     lr_decay_end=0.5, train_freq=4, optimizer="RMSprop")
    model = train(spec, seed=0, progress=False).model
    for optimizer in (model.policy.actor.optimizer, model.policy.critic.optimizer):
        assert isinstance(optimizer, torch.optim.RMSprop)
        assert optimizer.param_groups[0]["lr"] == pytest.approx(2e-4)
    # one gradient step per env step after the warm-up (SB3 gradient_steps=-1 with train_freq steps)
    assert model._n_updates == 800 - spec.config["learning_starts"]
    assert model.action_space.shape == (3,) and model.get_env().envs[0].unwrapped.episode_steps == 200


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_td3_and_sac_train_and_reload(tmp_path, algo):
    result = train(tiny_spec(algo=algo, steps=400), seed=0, out_dir=tmp_path, progress=False)
    assert len(result.curve) == 2
    record = read_run_record(tmp_path)
    stored = evaluate_model(result.model, record, hpo_case()).mean_reward
    assert evaluate_agent(tmp_path, hpo_case()).mean_reward == stored


@pytest.mark.parametrize("network, message", [
    ("actor", r"non-finite action \[nan .* \(after 300 steps\)"),
    ("critic", r"train/\w+_loss = nan in the last update \(after 302 steps\)"),
])
def test_divergence_raises_a_clear_error(network, message):
    def poison(model, step):
        with torch.no_grad():
            for p in getattr(model.policy, network).parameters():
                p.fill_(float("nan"))

    with pytest.raises(TrainingDiverged, match=message):
        tiny_train(steps=600, eval_callback=poison, eval_every=300)


def test_cli_train_then_evaluate_the_agent(tmp_path, capsys):
    run_file = tmp_path / "tiny.yaml"
    run_file.write_text("benchmark: grid\nmethod: ddpg\nsteps: 400\nconfig:\n"
                        + "".join(f"  {k}: {v}\n" for k, v in TINY.items()))
    out = tmp_path / "run"
    assert main(["train", "--config", str(run_file), "--seed", "2", "--out", str(out), "--no-progress",
                 "--set", "tau=0.01"]) == 0
    record = read_run_record(out)
    assert (record.method, record.seed, record.steps, record.config["tau"]) == ("ddpg", 2, 400, 0.01)
    capsys.readouterr()
    assert main(["evaluate", "--agent", str(out), "--testcase", "steady-state", "--json"]) == 0
    (printed,) = json.loads(capsys.readouterr().out)
    assert printed["mean_reward"] == evaluate_agent(out, "steady-state").mean_reward


@pytest.mark.parametrize("args, message", [
    (["--set", "learning_rat=1e-3"], "unknown hyperparameter 'learning_rat'"),
    (["--set", "learning_rate=1"], "learning_rate = '1' is out of range [1e-06, 0.05] log"),
    (["--method", "ddpg", "--set", "penalty_p=1"],
     "penalty_p is a SEC hyperparameter; it does not exist for method ddpg"),
    (["--config", "/does/not/exist.yaml"], "/does/not/exist.yaml: no such file"),
    (["--steps", "0"], "steps = 0 must be an integer in [1, 1e+09]"),
    (["--seed", "4294967296"], "--seed = 4294967296 must be an integer in [0, 4294967295]"),
    (["--seed", "-1"], "--seed = -1 must be an integer in [0, 4294967295]"),
    (["--device", "quantum"], "device = 'quantum' is not allowed; use cpu, cuda or cuda:N"),
    pytest.param(["--device", "cuda"], "this torch has no usable CUDA device", marks=pytest.mark.skipif(
        torch.cuda.is_available(), reason="CUDA is available here")),
])
def test_cli_train_bad_input_gives_one_line_and_exit_2(args, message, tmp_path, capsys):
    assert main(["train", "--out", str(tmp_path / "r"), "--no-progress", *args]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists()


def test_cli_bad_input_end_to_end(tmp_path):
    proc = run_cli("evaluate", "--agent", str(tmp_path))
    assert proc.returncode == 2 and "config.json: no such file" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
