"""The batched multi-seed engine (hpo.agents.batched, envs.vector) against its specification: the
single envs and stable-baselines3's DDPG. Tiny networks, a few hundred steps.

Tolerance of the agent comparisons: FLOAT32 (atol 1e-6, rtol 1e-5 on parameters of size
~0.01-1). The engine does SB3's float32 arithmetic op for op; what may differ is only the
summation order inside a matrix product (which BLAS kernel torch picks for a batched product,
on another CPU or a GPU), i.e. a few float32 ulps (1.2e-7 relative) per product, which Adam's
normalised steps (each at most ~lr = 3.75e-4) carry over 100-500 updates without amplifying
them to more than ~1e-6. The engine pads every width to a multiple of 16 (a seed's numbers then
do not depend on its batch), which changes the summation order of the products against SB3's
unpadded ones: on the development CPU 100 updates differ by 2.9e-7, the whole training runs by
~1e-7.

Within the engine there is no tolerance: a seed trained alone and inside a batch, at any slot,
is the same agent bit for bit (torch.equal), over thousands of steps.
"""
import numpy as np
import pytest
import torch
from stable_baselines3.common.logger import configure

from envs import vector
from envs.agent_env import wrap_for_agent
from envs.errors import InputError
from envs.grid.env import GridEnv
from envs.registry import get_test_case
from envs.wrappers import SecConfig
from hpo.agents import evaluation, schema
from hpo.agents.batched import evaluation as batched_evaluation
from hpo.agents.batched import learner as batched_learner
from hpo.agents.batched import networks as batched_networks
from hpo.agents.batched import training as batched_training
from hpo.agents.curve import CURVE_COLUMNS
from hpo.agents.rundir import RunDirectory, read_run_record, run_id
from hpo.agents.training import train
from hpo.cli.main import main

from helpers import FLOAT32

# the curve's columns that the seed fixes (not the wall time); the losses are float32 network
# outputs, means of terms ~100x larger than the result: FLOAT32 on them
LOSS_COLUMNS = ["actor_loss", "critic_loss"]
SEEDED_COLUMNS = [column for column in CURVE_COLUMNS if column not in ("wall_s", *LOSS_COLUMNS)]
TINY = {"actor_layers": 1, "actor_neurons": 16, "critic_layers": 2, "critic_neurons": 16,
        "batch_size": 32, "episode_steps": 100, "learning_starts": 100, "train_freq": 2}


def tiny_spec(method="sec-ddpg", steps=600, **config):
    return schema.RunSpec("grid", method, "ddpg", steps, {**TINY, **config})


def assert_same_curve(actual, expected, rtol=1e-6):
    assert list(actual.columns) == list(expected.columns) and len(actual) == len(expected)
    np.testing.assert_allclose(actual[SEEDED_COLUMNS].to_numpy(float), expected[SEEDED_COLUMNS].to_numpy(float),
                               rtol=rtol, atol=1e-9)
    # NaN before the first update and after each of SB3's log dumps, at the same rows
    np.testing.assert_allclose(actual[LOSS_COLUMNS].to_numpy(float), expected[LOSS_COLUMNS].to_numpy(float),
                               **FLOAT32)


def assert_same_parameters(expected: dict, actual: dict):
    assert expected.keys() == actual.keys()
    for key in expected:
        np.testing.assert_allclose(actual[key].numpy(), expected[key].numpy(), err_msg=key, **FLOAT32)


# --- the batched env --------------------------------------------------------------------------------

@pytest.mark.parametrize("sec", [SecConfig(0.31, 0.66, 1.48, 1.13, 0.23, 0.55, 0.946, total_steps=120), None],
                         ids=["sec", "plain"])
def test_vector_env_equals_k_single_envs_fed_the_same_actions(sec):
    seeds, steps = [3, 5, 8], 40
    singles = [wrap_for_agent(GridEnv(episode_steps=steps), past_measurements=5, sec=sec) for _ in seeds]
    venv = vector.wrap_for_agent(vector.VectorGridEnv([GridEnv(episode_steps=steps) for _ in seeds]),
                                 past_measurements=5, sec=sec)
    rng = np.random.default_rng(0)
    width = venv.single_action_space.shape[0]
    for episode in range(2):  # the second reset continues each env's own stream
        reset_seeds = seeds if episode == 0 else [None] * len(seeds)
        expected = np.stack([env.reset(seed=s)[0] for env, s in zip(singles, reset_seeds)])
        np.testing.assert_array_equal(venv.reset(seed=reset_seeds)[0], expected)
        for t in range(steps):
            actions = rng.uniform(-1.3, 1.3, (len(seeds), width)).astype(np.float32)  # saturates often
            if sec is not None:
                for env in singles:
                    env.env.set_training_step(episode * steps + t)
            venv.set_training_step(episode * steps + t)
            results = [env.step(a) for env, a in zip(singles, actions)]
            obs, rewards, terminated, truncated, info = venv.step(actions)
            # bit for bit (the frame changes are elementwise, the ZOH coefficients each env's own)
            np.testing.assert_array_equal(obs, np.stack([r[0] for r in results]))
            np.testing.assert_array_equal(rewards, [r[1] for r in results])
            for key in ("reward_task", "reward_noise_free", "v_dq0", "i_dq0", "m_abc", "tracking_error"):
                np.testing.assert_array_equal(info[key], np.stack([r[4][key] for r in results]), err_msg=key)
            assert list(truncated) == [r[3] for r in results] and not terminated.any()


def test_vector_env_refuses_bad_actions_and_mixed_envs():
    venv = vector.VectorGridEnv([GridEnv(episode_steps=5) for _ in range(2)])
    venv.reset(seed=[0, 1])
    with pytest.raises(InputError, match=r"shape \(2, 3\)"):
        venv.step(np.zeros(3))
    with pytest.raises(InputError, match="env 1 must be finite"):
        venv.step(np.array([[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0]]))
    with pytest.raises(InputError, match="same params"):
        vector.VectorGridEnv([GridEnv(episode_steps=5), GridEnv(episode_steps=6)])


# --- the engine against SB3 -------------------------------------------------------------------------

def plain_forward(net, x, flat):
    """The network's forward as plain torch ops on the padded layers of `flat` (autograd's
    reference): the input zero-padded, the real outputs sliced off."""
    params = net.tensors(flat)
    x = torch.nn.functional.pad(x, (0, params[0].shape[2] - x.shape[-1]))
    for j in range(len(params) // 2):
        x = torch.baddbmm(params[2 * j + 1][:, None, :], x, params[2 * j].transpose(1, 2))
        if j < len(params) // 2 - 1:
            x = torch.nn.functional.leaky_relu(x, net.slope)
    x = x[..., :net.out_features]
    return torch.tanh(x) if net.squash else x


@pytest.mark.parametrize("squash, out", [(False, 1), (True, 3)])   # a critic, an actor
def test_stacked_network_backward_equals_autograd_through_plain_ops(squash, out):
    # the reference: autograd through each layer's baddbmm, leaky_relu and tanh (torch's own
    # backward); the engine's written-out forward and backward must give the same float32
    # numbers, bit for bit
    k, batch, sizes, slope = 3, 17, (5, 8, 7, out), 0.3
    g = torch.Generator().manual_seed(0)
    weights = [torch.randn(k, b, a, generator=g) / a ** 0.5 for a, b in zip(sizes, sizes[1:])]
    biases = [torch.randn(k, b, generator=g) * 0.1 for b in sizes[1:]]
    net = batched_networks.StackedMLP([f"l{j}" for j in range(3)], weights, biases, slope, squash)
    x = torch.randn(k, batch, sizes[0], generator=g)
    upstream = torch.randn(k, batch, out, generator=g)

    flat = net.flat.clone().requires_grad_(True)
    x_ref = x.clone().requires_grad_(True)
    expected = plain_forward(net, x_ref, flat)
    (expected * upstream).sum().backward()
    net.grad.fill_(np.nan)   # overwritten, not accumulated
    actual, saved = net.forward(x, save=True)
    grad_x = net.backward(upstream, saved, inputs=True)
    assert torch.equal(actual, expected) and torch.equal(net(x), expected)
    assert torch.equal(net.grad, flat.grad) and net.flat.grad is net.grad
    assert torch.equal(grad_x, x_ref.grad)
    # the input's gradient only: the parameters' are left alone
    net.grad.fill_(np.nan)
    assert torch.equal(net.backward(upstream, saved, params=False, inputs=True), x_ref.grad)
    assert net.grad.isnan().all()
    assert net.backward(upstream, saved) is None and torch.equal(net.grad, flat.grad)


@pytest.mark.slow
def test_engine_update_gradients_equal_autograd_of_the_losses():
    # SB3's losses through autograd (the networks as plain ops of their stacked layers) against
    # the engine's written-out gradients of one update, bit for bit, for the critic and the actor;
    # a batch of 37 rows, so that 1 / N is not a power of two (it rounds)
    spec = tiny_spec(steps=10_000, batch_size=37)
    learner = batched_learner.BatchedTD3([batched_training.build_sb3_model(spec, seed, "cpu") for seed in (0, 1)],
                                         spec.config)
    g = torch.Generator().manual_seed(3)
    k, batch = 2, spec.config["batch_size"]
    obs_dim = learner.actor.in_features
    obs, next_obs = torch.randn(k, batch, obs_dim, generator=g), torch.randn(k, batch, obs_dim, generator=g)
    actions = torch.rand(k, batch, learner.actor.out_features, generator=g) * 2 - 1
    dones = (torch.rand(k, batch, 1, generator=g) < 0.2).float()
    rewards = torch.rand(k, batch, 1, generator=g) * -0.1

    critic, actor, critic_target = learner.critics[0], learner.actor, learner.critic_targets[0]
    with torch.no_grad():
        next_actions = plain_forward(learner.actor_target, next_obs, learner.actor_target.flat).clamp(-1, 1)
        next_q = plain_forward(critic_target, torch.cat([next_obs, next_actions], -1), critic_target.flat)
        target_q = rewards + (1 - dones) * learner.gamma * next_q
    critic_flat = critic.flat.clone().requires_grad_(True)
    q = plain_forward(critic, torch.cat([obs, actions], -1), critic_flat)
    critic_loss = ((q - target_q) ** 2).mean(dim=(1, 2))
    critic_loss.sum().backward()
    # the actor's loss is taken at the same critic: the engine's optimiser steps are left out
    actor_flat = actor.flat.clone().requires_grad_(True)
    actor_loss = -plain_forward(critic, torch.cat([obs, plain_forward(actor, obs, actor_flat)], -1),
                                critic.flat).mean(dim=(1, 2))
    actor_loss.sum().backward()
    learner.critic_optimizer.step = learner.actor_optimizer.step = lambda: None
    critic_losses, actor_losses = learner.update(obs, actions, next_obs, dones, rewards)
    assert torch.equal(critic_losses, critic_loss.detach()) and torch.equal(actor_losses, actor_loss.detach())
    assert torch.equal(critic.grad, critic_flat.grad) and torch.equal(actor.grad, actor_flat.grad)


def test_engine_updates_match_sb3_ddpg():
    """K = 1, the same initial weights, replay contents and minibatch indices: 100 updates."""
    spec = tiny_spec(steps=10_000)
    model = batched_training.build_sb3_model(spec, seed=4, device="cpu")
    learner = batched_learner.BatchedTD3([model], spec.config)   # copies the initial weights

    rng = np.random.default_rng(1)
    n, obs_dim, action_dim = 500, model.observation_space.shape[0], model.action_space.shape[0]
    data = dict(obs=rng.normal(size=(n, obs_dim)), next_obs=rng.normal(size=(n, obs_dim)),
                actions=rng.uniform(-1, 1, (n, action_dim)), rewards=rng.uniform(-0.1, 0, n),
                dones=(rng.random(n) < 0.1).astype(float))
    buffer = batched_learner.BatchedReplayBuffer(1, n, obs_dim, action_dim, "cpu")
    for j in range(n):
        model.replay_buffer.add(data["obs"][j], data["next_obs"][j], data["actions"][j], data["rewards"][j:j + 1],
                                data["dones"][j:j + 1], [{}])
        buffer.add(*(data[key][None, j] for key in ("obs", "next_obs", "actions", "rewards", "dones")))

    model.set_logger(configure(None, []))
    model._current_progress_remaining = 0.7   # step fraction 0.3: inside the lr decay (0.275 to 0.324)
    np.random.seed(11)                        # SB3 samples its minibatches from numpy's global stream
    model.train(gradient_steps=100, batch_size=spec.config["batch_size"])

    learner.set_learning_rate(model.lr_schedule(0.7))
    indices_rng = [np.random.RandomState(11)]
    for _ in range(100):
        learner.update(*buffer.get(buffer.sample_indices(indices_rng, spec.config["batch_size"])))
    assert_same_parameters(model.policy.state_dict(), learner.policy_state_dict(0))
    assert model._n_updates == learner.n_updates == 100


@pytest.mark.slow
@pytest.mark.parametrize("benchmark, method, algo", [("grid", "sec-ddpg", "ddpg"), ("grid", "ddpg", "ddpg"),
                                                     ("grid", "sec-ddpg", "td3"), ("drive", "sec-ddpg", "ddpg"),
                                                     ("drive", "ddpg", "td3")])
def test_engine_training_reproduces_sb3_training(benchmark, method, algo):
    """The whole loop with K = 1 (warm-up, OU noise, truncation, lr and SEC schedules, TD3's
    twin critics, delay and target noise): 600 steps, 500 gradient steps, against
    hpo.agents.training.train with the same seed (the drive: SB3 on DriveEnv's default plant)."""
    spec = schema.RunSpec(benchmark, method, algo, 600, dict(TINY))
    reference = train(spec, seed=3, progress=False)
    engine = batched_training.fit_batched(spec, [3])
    assert_same_parameters(reference.model.policy.state_dict(), engine.learner.policy_state_dict(0))
    curve = engine.curves.frame(0)
    assert len(curve) == 6 and curve["critic_loss"].notna().any()
    # the drive's episode sums are float32 actions' round-off apart (the networks' products are
    # other kernels than SB3's): measured 1.3e-6 relative on its SEC penalty after 500 updates
    assert_same_curve(curve, reference.curve, rtol=1e-6 if benchmark == "grid" else 1e-5)


@pytest.mark.slow
def test_every_engine_stops_at_the_budget_when_train_freq_does_not_divide_it():
    """train_freq 250 on a 600-step budget: collections of 250, 250 and 100 env steps, each followed
    by as many gradient steps (SB3 alone would collect 750 and update 750 times). SB3 with
    ExactBudget, the batched engine and a population of one train the same agent."""
    from hpo.agents.batched.population import Member
    from hpo.agents.batched.population_training import fit_population

    spec = schema.RunSpec("grid", "sec-ddpg", "ddpg", 600, {**TINY, "train_freq": 250})
    reference = train(spec, seed=3, progress=False)
    assert reference.model.num_timesteps == 600 and reference.model._n_updates == 600
    engine = batched_training.fit_batched(spec, [3])
    assert engine.num_timesteps == 600 and engine.learner.n_updates == 600
    population = fit_population([Member(spec, 3)])
    assert population.members[0].num_timesteps == 600
    for state in (engine.learner.policy_state_dict(0), population.policy_state_dict(0)):
        assert_same_parameters(reference.model.policy.state_dict(), state)
    assert_same_curve(engine.curves.frame(0), reference.curve)


# a small but real configuration: odd widths everywhere (33 observations, 6 actions, a 25-wide
# actor, the critic's one output), the sizes whose products MKL rounds differently by batch
# count and slot unless the engine pads them
INVARIANCE = {"actor_layers": 2, "actor_neurons": 25, "critic_layers": 2, "critic_neurons": 64,
              "batch_size": 32, "episode_steps": 500, "learning_starts": 100, "train_freq": 2}


def assert_identical_agents(alone: batched_training.BatchedTraining, k_alone: int,
                            together: batched_training.BatchedTraining,
                            k_together: int) -> None:
    """Bit for bit: parameters, both optimisers' moments and the learning curve (not its wall time)."""
    expected, actual = alone.learner.policy_state_dict(k_alone), together.learner.policy_state_dict(k_together)
    assert expected.keys() == actual.keys()
    assert all(torch.equal(expected[key], actual[key]) for key in expected)
    for name in ("actor", "critic"):
        templates = [batched_training.build_sb3_model(run.spec, run.seeds[k], "cpu").policy.get_submodule(name)
                     for run, k in ((alone, k_alone), (together, k_together))]
        states = [batched_networks.optimizer_state(getattr(run.learner, f"{name}_optimizer"),
                                          [run.learner.actor] if name == "actor" else run.learner.critics, k,
                                          template.optimizer.state_dict())["state"]
                  for (run, k), template in zip(((alone, k_alone), (together, k_together)), templates)]
        assert states[0].keys() == states[1].keys()
        for index, moments in states[0].items():
            assert all(torch.equal(value, states[1][index][key]) for key, value in moments.items()), (name, index)
    columns = [column for column in CURVE_COLUMNS if column != "wall_s"]
    expected_curve, actual_curve = alone.curves.frame(k_alone)[columns], together.curves.frame(k_together)[columns]
    assert expected_curve.equals(actual_curve)


@pytest.mark.slow
@pytest.mark.parametrize("benchmark, batch", [("grid", [5, 6, 7]), ("drive", [7, 4, 5, 6])])
def test_a_seed_trained_alone_is_bit_for_bit_the_seed_trained_in_a_batch(benchmark, batch):
    """5000 env steps (4900 gradient steps): training amplifies a last-bit difference of one
    product into visibly different agents well before that (0.65 apart with unpadded widths).
    The drive's observation (20 features with SEC) and actions (4) are odd widths too."""
    spec = schema.RunSpec(benchmark, "sec-ddpg", "ddpg", 5000, dict(INVARIANCE))
    alone = batched_training.fit_batched(spec, [7])
    together = batched_training.fit_batched(spec, batch)
    assert_identical_agents(alone, 0, together, batch.index(7))
    # and the seeds of a batch are different agents
    first, third = together.learner.policy_state_dict(0), together.learner.policy_state_dict(1)
    assert not torch.allclose(first["actor.mu.0.weight"], third["actor.mu.0.weight"])


@pytest.mark.parametrize("k, slot", [(2, 1), (3, 0), (3, 2), (8, 5)])
def test_a_seeds_updates_do_not_depend_on_its_batch_size_or_slot(k, slot):
    """30 updates of seed 7 on its own replay rows, alone and at `slot` of a batch of k seeds
    (the others train on other rows), for minibatches of 1, 37 and 261 rows: bit for bit."""
    spec = tiny_spec(steps=10_000, **INVARIANCE)
    seeds = list(range(20, 20 + k - 1))
    seeds.insert(slot, 7)
    for batch_size in (1, 37, 261):
        results = []
        for batch in ([7], seeds):
            models = [batched_training.build_sb3_model(spec, seed, "cpu") for seed in batch]
            learner = batched_learner.BatchedTD3(models, spec.config)
            g = torch.Generator().manual_seed(5)
            n, obs_dim, action_dim = 400, learner.actor.in_features, learner.actor.out_features
            rows = {seed: (torch.randn(n, obs_dim, generator=g), torch.rand(n, action_dim, generator=g) * 2 - 1,
                           torch.randn(n, obs_dim, generator=g), (torch.rand(n, 1, generator=g) < 0.1).float(),
                           -torch.rand(n, 1, generator=g)) for seed in sorted(set(seeds))}
            rng = np.random.RandomState(3)
            for _ in range(30):
                index = torch.as_tensor(rng.randint(0, n, batch_size))
                learner.update(*(torch.stack([rows[seed][f][index] for seed in batch]) for f in range(5)))
            results.append(learner.policy_state_dict(batch.index(7)))
        assert all(torch.equal(results[0][key], results[1][key]) for key in results[0]), batch_size


# --- run directories and batched evaluation -------------------------------------------------------------

@pytest.fixture(scope="module")
def batch_runs(tmp_path_factory):
    spec = tiny_spec(steps=400)
    return spec, batched_training.train_batched(spec, [0, 5], tmp_path_factory.mktemp("batch"), progress=False)


@pytest.mark.slow
def test_each_seed_is_a_normal_run_directory(batch_runs):
    spec, paths = batch_runs
    assert [p.name for p in paths] == ["grid-sec-ddpg-ddpg-seed0", "grid-sec-ddpg-ddpg-seed5"]
    agent = evaluation.load_agent(paths[1])
    assert agent.record.seed == 5 and agent.record.spec == spec
    status = RunDirectory(paths[1]).status()
    assert status["engine"] == "batched" and status["batch_seeds"] == [0, 5]
    assert status["steps_done"] == spec.steps and status["finished"]
    # the saved optimiser has its moments: Adam's step count is the updates done, one per env
    # step after learning_starts
    state = agent.model.actor.optimizer.state_dict()["state"]
    assert float(state[0]["step"]) == spec.steps - spec.config["learning_starts"]
    result = evaluation.evaluate_agent(paths[1], "steady-state")
    assert np.isfinite(result.mean_reward)


def test_nothing_is_written_for_refused_input(tmp_path, batch_runs):
    spec, paths = batch_runs
    with pytest.raises(InputError, match="already holds a training run"):
        batched_training.train_batched(spec, [5, 6], paths[0].parent, progress=False)
    assert not (paths[0].parent / "grid-sec-ddpg-ddpg-seed6").exists()
    with pytest.raises(InputError, match="ddpg, td3 only"):
        batched_training.train_batched(schema.RunSpec("grid", "sec-ddpg", "sac", 100), [0], tmp_path)
    with pytest.raises(InputError, match="distinct"):
        batched_training.train_batched(tiny_spec(), [1, 1], tmp_path)
    with pytest.raises(InputError, match="device"):
        batched_training.train_batched(tiny_spec(), [1], tmp_path, device="tpu")
    assert list(tmp_path.iterdir()) == []


@pytest.fixture(scope="module")
def drive_batch_runs(tmp_path_factory):
    spec = schema.RunSpec("drive", "sec-ddpg", "ddpg", 400, dict(TINY))
    return spec, batched_training.train_batched(spec, [0, 5], tmp_path_factory.mktemp("drive"), progress=False)


@pytest.mark.slow
@pytest.mark.parametrize("benchmark, case", [("grid", "hpo"), ("grid", "steady-state"), ("grid", "load-steps"),
                                             ("drive", "hpo"), ("drive", "steady-state"),
                                             ("drive", "reference-changes")])
def test_batched_evaluation_equals_sequential_exactly(benchmark, case, request):
    """The same floats as the episodes run one after another through TestCase.run (the batched
    plant computes what each env computes alone, the policy runs row by row on aligned rows).
    (The grid's validation case is one long episode of the same code path as steady-state.)"""
    spec, paths = request.getfixturevalue("batch_runs" if benchmark == "grid" else "drive_batch_runs")
    agent = evaluation.load_agent(paths[0])
    test_case = get_test_case(benchmark, case)
    sequential = test_case.run(evaluation.AgentController(agent.model, agent.record.spec))
    together = batched_evaluation.evaluate_batched(agent.model, agent.record, test_case)
    assert together.summary() == sequential.summary()
    assert together.window_rewards == sequential.window_rewards and together.steps == sequential.steps
    # and evaluate_model takes the batched path for several episodes, with the same result
    assert batched_evaluation.batchable(spec, test_case) == (len(test_case.episode_seeds) > 1)
    assert evaluation.evaluate_model(agent.model, agent.record, test_case).summary() == sequential.summary()
    # several agents as one batch (a sweep batch's seeds): each agent, in any slot, its own floats
    other = evaluation.load_agent(paths[1]).model
    alone = evaluation.evaluate_model(other, spec, test_case)
    results = evaluation.evaluate_models([agent.model, other, agent.model], spec, test_case)
    assert [r.summary() for r in results] == [sequential.summary(), alone.summary(), sequential.summary()]
    assert [r.window_rewards for r in results] == [sequential.window_rewards, alone.window_rewards,
                                                   sequential.window_rewards]


@pytest.mark.slow
def test_a_batch_of_agents_whose_one_fails_its_scoring_fails_that_cell_alone(batch_runs):
    """A sweep batch's cells are scored as one batch; an agent with a non-finite action stops the
    batch, so each is then scored alone: its cell fails, the others get their own metrics."""
    from types import SimpleNamespace

    from hpo.sweeps.cell import CellObjective

    spec, paths = batch_runs
    good = [evaluation.load_agent(path).model for path in paths]
    broken = evaluation.load_agent(paths[0]).model
    with torch.no_grad():
        for parameter in broken.policy.actor.parameters():
            parameter.fill_(float("nan"))
    objective = CellObjective(SimpleNamespace(benchmark="grid", problem=SimpleNamespace(test_cases=["steady-state"])))
    scores = objective._scores([good[0], broken, good[1]], spec)
    assert isinstance(scores[1], Exception) and "non-finite" in str(scores[1])
    expected = [objective._scores([model], spec)[0] for model in good]
    assert [scores[0], scores[2]] == expected and all("steady-state" in score for score in expected)


def test_batched_evaluation_refuses_the_gem_plant():
    """GEM steps one env at a time: a drive test case on plant=gem is no batch (sequential scoring runs it)."""
    spec = schema.RunSpec("drive", "sec-ddpg", "ddpg", 100, dict(TINY))
    assert not batched_evaluation.batchable(spec, get_test_case("drive", "hpo", episodes=2, plant="gem"))
    assert batched_evaluation.batchable(spec, get_test_case("drive", "hpo", episodes=2))
    assert not batched_evaluation.batchable(schema.RunSpec("drive", "sec-ddpg", "sac", 100, dict(TINY)),
                                            get_test_case("drive", "hpo", episodes=2))
    with pytest.raises(InputError, match="plant='vector'"):
        batched_evaluation.evaluate_batched(None, schema.RunSpec("drive", "sec-ddpg", "ddpg", 100, dict(TINY)),
                                            get_test_case("drive", "steady-state", plant="gem"))


# --- sec-hpo train --engine batched -------------------------------------------------------------------

def tiny_cli_args(steps=200):
    return ["--steps", str(steps), "--no-progress", *(f"--set={k}={v}" for k, v in TINY.items())]


def test_cli_trains_the_seeds_as_one_batch_into_one_run_directory_each(tmp_path, capsys):
    assert main(["train", "--engine", "batched", "--seeds", "4-5", "--out", str(tmp_path), *tiny_cli_args()]) == 0
    assert "seeds 4-5 as one batch" in capsys.readouterr().out
    spec = tiny_spec(steps=200)
    for seed in (4, 5):
        run = RunDirectory(tmp_path / run_id(spec, seed))
        record = read_run_record(run.path)
        assert (record.seed, record.spec) == (seed, spec)
        assert run.status()["batch_seeds"] == [4, 5] and run.finished()
    # the seeds are the engine's: the CLI's seed-5 agent is fit_batched's seed 5
    agent = evaluation.load_agent(tmp_path / run_id(spec, 5))
    assert_same_parameters(batched_training.fit_batched(spec, [5]).learner.policy_state_dict(0),
                           agent.model.policy.state_dict())


@pytest.mark.parametrize("args, message", [
    (["--engine", "batched", "--resume"], "--resume is not available with --engine batched"),
    (["--engine", "batched", "--eval-every", "100", "--eval-testcase", "steady-state"], "--eval-every is not"),
    (["--engine", "batched", "--seeds", "3-1"], "--seeds 3-1: the range is empty"),
    (["--engine", "batched", "--seed", "1", "--seeds", "1-2"], "--seed and --seeds"),
    (["--engine", "batched", "--algo", "sac"], "trains algo ddpg, td3 only"),
    (["--engine", "batched", "--device", "quantum"], "device = 'quantum' is not allowed"),
    (["--seeds", "0-3"], "--seeds goes with --engine batched"),
])
def test_cli_batched_bad_input_gives_one_line_and_exit_2(args, message, tmp_path, capsys):
    assert main(["train", "--out", str(tmp_path / "r"), "--no-progress", *args]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists()
