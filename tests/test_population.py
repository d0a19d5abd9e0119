"""The population engine (hpo.agents.batched.population*): a member is the agent it is alone, bit for
bit, whatever its batchmates (other widths, depths, observation sizes, minibatch sizes,
train_freq, learning rates, optimisers, SEC settings), the population size, its slot and when it
joined; and a population of one member is the batched engine's agent (and so SB3's) within the
FLOAT32 tolerance of tests/test_batched.py (the summation orders of the products differ).
"""
import random

import numpy as np
import pytest
import torch
from test_batched import FLOAT32, TINY, assert_same_curve, assert_same_parameters

from hpo.agents import build, schema
from hpo.agents.batched import training as batched_training
from hpo.agents.batched.population import Member
from hpo.agents.batched.population_networks import (
    MemberNet,
    PopulationMLP,
    PopulationShape,
    contraction_edges,
    padded_contraction,
)
from hpo.agents.batched.population_optim import MemberOptimizer
from hpo.agents.batched.population_training import fit_population
from hpo.agents.curve import CURVE_COLUMNS


def test_the_contraction_grid_is_nested():
    assert [padded_contraction(n) for n in (1, 32, 33, 64, 65, 295, 1024)] == [32, 32, 64, 64, 128, 320, 1024]
    assert contraction_edges(320) == (0, 32, 64, 128, 192, 256, 320)
    # a shorter contraction's blocks are the first blocks of a longer one: padding appends blocks
    for n in (32, 64, 128, 320):
        assert contraction_edges(1024)[:len(contraction_edges(n))] == contraction_edges(n)
    with pytest.raises(ValueError, match="not on the grid"):
        contraction_edges(100)


# --- optimisers -------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["Adam", "RMSprop", "SGD"])
def test_member_optimizer_is_torch_optim_with_each_members_learning_rate(kind):
    """200 steps, learning rates 1e-6 to 5e-2, members stepping at different times (their own
    step counts), gradients 1e-4 to 10: each member's parameters equal torch.optim's with its
    scalar rate bit for bit, and padded entries (zero, with zero gradients) stay exactly zero."""
    g = torch.Generator().manual_seed(0)
    K, P = 5, 999
    rates = np.array([3.75e-4, 1e-3, 3.13e-4, 5e-2, 1e-6])
    init = torch.randn(K, P, generator=g)
    padding = torch.rand(K, P, generator=g) < 0.3
    init[padding] = 0
    flat = init.clone()
    flat.grad = torch.zeros_like(flat)
    optimizer = MemberOptimizer(flat, [kind] * K)
    references = [init[k].clone() for k in range(K)]
    for p in references:
        p.grad = torch.zeros_like(p)
    torch_optimizers = [build.OPTIMIZERS[kind]([p], lr=rate) for p, rate in zip(references, rates)]
    rng = np.random.default_rng(1)
    for _ in range(200):
        grad = (torch.randn(K, P, generator=g) * 10.0 ** torch.randint(-4, 2, (K, 1),
                                                                       generator=g)).masked_fill(padding, 0)
        active = rng.random(K) < 0.7
        flat.grad.copy_(grad)
        optimizer.step(rates, active)
        for k in np.flatnonzero(active):
            references[k].grad.copy_(grad[k])
            torch_optimizers[k].step()
    assert torch.equal(flat, torch.stack(references))
    assert (flat[padding] == 0).all()


def test_member_optimizer_refuses_unknown_kinds():
    with pytest.raises(ValueError, match="'Adagrad'"):
        MemberOptimizer(torch.zeros(2, 3), ["Adam", "Adagrad"])


# --- networks ---------------------------------------------------------------------------------------

def random_net(rng: random.Random) -> MemberNet:
    return MemberNet((rng.choice([9, 21, 33, 57]), rng.choice([3, 6])), rng.randint(10, 150), rng.randint(1, 4),
                     rng.choice([1, 3, 6]), rng.choice([0.208, 6.79e-3, 0.5]))


def random_layers(net: MemberNet, g: torch.Generator):
    weights, biases, width = [], [], sum(net.inputs)
    for j in range(net.layers + 1):
        out = net.hidden if j < net.layers else net.out_features
        weights.append(torch.randn(out, width, generator=g) / width ** 0.5)
        biases.append(torch.randn(out, generator=g) * 0.1)
        width = net.hidden
    return weights, biases


def forward_backward(nets, layers, shape, rows, inputs, upstream, squash):
    """Each member's output, parameter gradients and action-group input gradient, in SB3 sizes."""
    population = PopulationMLP(shape, nets, squash)
    for k, (weights, biases) in enumerate(layers):
        population.load_member(k, weights, biases)
    x = torch.zeros(len(nets), padded_contraction(max(rows)), shape.in_features)
    grad = torch.zeros(len(nets), x.shape[1], shape.out_features)
    for k, net in enumerate(nets):
        start, column = 0, 0
        for width, padded in zip(net.inputs, shape.inputs):
            x[k, :rows[k], column:column + width] = inputs[k][:, start:start + width]
            start, column = start + width, column + padded
        grad[k, :rows[k], :net.out_features] = upstream[k]
    out, saved = population.forward(x, save=True)
    grad_input = population.backward(grad, saved, input_group=1)
    gradients = population.views(population.grad)
    results = [(out[k, :rows[k], :net.out_features], population.member_layers(k, gradients),
                grad_input[k, :rows[k], :net.inputs[1]]) for k, net in enumerate(nets)]
    return results, population


def assert_identical(actual, expected):
    (out_a, grads_a, input_a), (out_e, grads_e, input_e) = actual, expected
    assert torch.equal(out_a, out_e) and torch.equal(input_a, input_e)
    assert all(torch.equal(a, e) for pair_a, pair_e in zip(grads_a, grads_e) for a, e in zip(pair_a, pair_e))


@pytest.mark.parametrize("squash", [True, False], ids=["actor", "critic"])
def test_a_member_computes_the_same_in_any_population(squash):
    """Forward, weight and bias gradients and input gradients of one member (odd widths, 1 to 4
    layers, 1 to 261 rows) alone and at a random slot of populations of 2, 3, 8 and 33 members
    of other widths, depths, input sizes, outputs, slopes and row counts: bit for bit. Alone,
    it matches plain unpadded torch (F.linear, autograd) to float32 round-off."""
    rng, g = random.Random(0), torch.Generator().manual_seed(0)
    for trial in range(4):
        member, rows = random_net(rng), rng.choice([1, 37, 64, 261])
        layers = random_layers(member, g)
        x, upstream = torch.randn(rows, sum(member.inputs), generator=g), torch.randn(rows, member.out_features,
                                                                                      generator=g)
        (alone,), _ = forward_backward([member], [layers], PopulationShape.covering([member]), [rows], [x], [upstream],
                                       squash)
        assert_matches_plain_torch(member, layers, x, upstream, squash, alone)
        for K in (2, 3, 8, 33):
            nets = [random_net(rng) for _ in range(K)]
            slot = rng.randrange(K)
            nets[slot] = member
            all_rows = [rng.choice([1, 16, 37, 100, 300]) for _ in range(K)]
            all_rows[slot] = rows
            all_layers = [layers if k == slot else random_layers(net, g) for k, net in enumerate(nets)]
            inputs = [x if k == slot else torch.randn(n, sum(net.inputs), generator=g)
                      for k, (n, net) in enumerate(zip(all_rows, nets))]
            grads = [upstream if k == slot else torch.randn(n, net.out_features, generator=g)
                     for k, (n, net) in enumerate(zip(all_rows, nets))]
            results, population = forward_backward(nets, all_layers, PopulationShape.covering(nets), all_rows, inputs,
                                                   grads, squash)
            assert_identical(results[slot], alone)
            assert_padding_has_zero_gradient(population)


def assert_matches_plain_torch(net, layers, x, upstream, squash, result):
    weights = [w.clone().requires_grad_(True) for w in layers[0]]
    biases = [b.clone().requires_grad_(True) for b in layers[1]]
    x = x.clone().requires_grad_(True)
    h = x
    for j in range(net.layers):
        h = torch.nn.functional.leaky_relu(torch.nn.functional.linear(h, weights[j], biases[j]), net.slope)
    out = torch.nn.functional.linear(h, weights[-1], biases[-1])
    out = torch.tanh(out) if squash else out
    (out * upstream).sum().backward()
    out_e, grads_e, input_e = result
    torch.testing.assert_close(out_e, out.detach(), **FLOAT32)
    for (w, b), weight, bias in zip(grads_e, weights, biases):
        torch.testing.assert_close(w, weight.grad, atol=1e-4, rtol=1e-5)   # sums of up to 261 rows of O(1) terms
        torch.testing.assert_close(b, bias.grad, atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(input_e, x.grad[:, net.inputs[0]:], **FLOAT32)


def assert_padding_has_zero_gradient(population: PopulationMLP):
    """Outside each member's real weights the gradient is exactly zero (loading ones into the
    real parts marks them)."""
    marked = PopulationMLP(population.shape, population.nets, population.squash)
    for k, net in enumerate(population.nets):
        ones = random_layers(net, torch.Generator().manual_seed(k))
        marked.load_member(k, [torch.ones_like(w) for w in ones[0]], [torch.ones_like(b) for b in ones[1]])
    assert (population.grad[marked.flat == 0] == 0).all()


def test_a_member_skips_the_layers_it_lacks_exactly():
    """A 1-layer member in a 4-layer population computes what it computes in a 1-layer one."""
    g = torch.Generator().manual_seed(2)
    shallow, deep = MemberNet((33, 6), 25, 1, 6, 0.2), MemberNet((33, 6), 64, 4, 6, 0.01)
    layers = [random_layers(shallow, g), random_layers(deep, g)]
    x = [torch.randn(37, 39, generator=g) for _ in range(2)]
    up = [torch.randn(37, 6, generator=g) for _ in range(2)]
    (alone,), _ = forward_backward([shallow], layers[:1], PopulationShape.covering([shallow]), [37], x[:1], up[:1],
                                   True)
    results, _ = forward_backward([shallow, deep], layers, PopulationShape.covering([shallow, deep]), [37, 37], x, up,
                                  True)
    assert_identical(results[0], alone)


# --- training ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("benchmark, method, algo", [("grid", "sec-ddpg", "ddpg"), ("grid", "ddpg", "ddpg"),
                                                     ("grid", "sec-ddpg", "td3"), ("drive", "sec-ddpg", "ddpg")])
def test_a_population_of_one_is_the_batched_engines_agent(benchmark, method, algo):
    """600 steps, 500 gradient steps: the same agent as fit_batched (and so SB3) within FLOAT32."""
    spec = schema.RunSpec(benchmark, method, algo, 600, dict(TINY))
    population = fit_population([Member(spec, 3)])
    engine = batched_training.fit_batched(spec, [3])
    assert_same_parameters(engine.learner.policy_state_dict(0), population.policy_state_dict(0))
    # the drive's SEC penalty sums: float32 round-off (see test_batched's SB3 test), 2e-6 relative
    assert_same_curve(population.members[0].curves.frame(0), engine.curves.frame(0),
                      rtol=1e-6 if benchmark == "grid" else 1e-5)


def spec(method, steps, **config):
    return schema.RunSpec("grid", method, "ddpg", steps, config)


# the member under test: odd widths, SEC, Adam; 5000 steps, 4900 gradient steps
TARGET = Member(spec("sec-ddpg", 5000, actor_layers=2, actor_neurons=25, critic_layers=2, critic_neurons=64,
                     batch_size=64, episode_steps=500, learning_starts=100, train_freq=2), seed=7)
# batchmates that differ in every way the schema allows (kept at most as wide and deep as 3 x 64 so
# that the test runs in minutes: every member computes at the population's padded shape)
MATES = [
    Member(spec("ddpg", 1500, actor_layers=1, actor_neurons=40, critic_layers=3, critic_neurons=48, batch_size=37,
                train_freq=1, learning_rate=1e-3, final_learning_rate=1e-4, past_measurements=2, episode_steps=300,
                gamma=0.9, tau=0.01, actor_slope=0.05, critic_slope=0.1), seed=1),
    Member(spec("sec-ddpg", 1200, actor_layers=3, actor_neurons=16, critic_layers=1, critic_neurons=60, batch_size=50,
                train_freq=5, learning_rate=1e-4, final_learning_rate=1e-5, optimizer="RMSprop", past_measurements=8,
                episode_steps=400, penalty_p=0.5, penalty_i=1.9, integrator_gain=1.0, anti_windup_gain=0.1,
                noise_diffusion=0.1), seed=2),
    Member(spec("ddpg", 1000, actor_layers=2, actor_neurons=10, critic_layers=3, critic_neurons=30, batch_size=16,
                train_freq=3, learning_rate=1e-2, final_learning_rate=1e-3, optimizer="SGD", past_measurements=0,
                episode_steps=250), seed=3),
    Member(spec("sec-ddpg", 800, critic_layers=1, critic_neurons=20, actor_layers=1, actor_neurons=12, batch_size=24,
                buffer_size=0.1, learning_starts=300, train_freq=4, past_measurements=1), seed=7),
    Member(spec("ddpg", 900, actor_layers=3, actor_neurons=20, critic_layers=2, critic_neurons=20, batch_size=50,
                train_freq=2, episode_steps=150, noise_stiffness=5.0), seed=11),
    Member(spec("sec-ddpg", 700, actor_layers=1, actor_neurons=30, critic_layers=2, critic_neurons=36, batch_size=60,
                train_freq=1, penalty_p_decay_start=0.0, penalty_i_decay_start=0.1, lr_decay_start=0.0,
                lr_decay_end=0.5), seed=12),
]


def optimizer_state(training, k):
    """Member k's step counts and moments, layer by layer in SB3 sizes."""
    learner, state = training.learner, []
    for net, optimizer in [(learner.actor, learner.actor_optimizer), *zip(learner.critics, learner.critic_optimizers)]:
        state.append(torch.tensor(optimizer.member_state(k)["step"]))
        for moment in (optimizer.exp_avg, optimizer.exp_avg_sq):
            state += [t for layer in net.member_layers(k, net.views(moment)) for t in layer]
    return state


def assert_same_member(alone, k_alone, together, k_together):
    """Bit for bit: parameters, optimiser state (step counts, moments) and the learning curve."""
    expected, actual = alone.policy_state_dict(k_alone), together.policy_state_dict(k_together)
    assert expected.keys() == actual.keys()
    assert all(torch.equal(expected[key], actual[key]) for key in expected)
    assert all(torch.equal(a, b) for a, b in zip(optimizer_state(alone, k_alone), optimizer_state(together,
                                                                                                  k_together)))
    columns = [column for column in CURVE_COLUMNS if column != "wall_s"]
    curve_a = alone.members[k_alone].curves.frame(0)[columns]
    curve_b = together.members[k_together].curves.frame(0)[columns]
    assert len(curve_a) >= 10 and curve_a.equals(curve_b)


@pytest.mark.slow
def test_a_member_is_the_same_agent_alone_and_in_populations_of_2_and_8():
    """5000 env steps. Population of 2: slot 1, beside a plain-DDPG member with other widths,
    observations, minibatch, train_freq, learning rate, gamma, tau and slopes. Population of 8:
    slot 5, joining at tick 300, among members of every kind above and more (RMSprop, SGD,
    other SEC gains and schedules, depths 1 to 3, other buffer sizes and warm-ups)."""
    alone = fit_population([TARGET])
    pair = fit_population([MATES[0], TARGET])
    assert_same_member(alone, 0, pair, 1)
    late = Member(TARGET.spec, TARGET.seed, join_step=300)
    eight = fit_population(MATES[:5] + [late] + MATES[5:] + [MATES[0]])
    assert len(eight.members) == 8 and eight.learner.critics[0].shape.layers == 3
    assert_same_member(alone, 0, eight, 5)


def test_members_run_on_their_own_clocks_and_the_updates_say_how_full_they_were():
    """Two members of train_freq 1 and 4 (SB3: 4 gradient steps after every 4 env steps): each
    takes exactly its SB3 number of gradient steps; the population does not wait for the slower
    member's rounds (each tick updates whoever is in a round), and its stats count the updates."""
    quick = Member(spec("ddpg", 400, **{**TINY, "train_freq": 1, "batch_size": 32, "learning_starts": 100}), seed=1)
    slow = Member(spec("ddpg", 400, **{**TINY, "train_freq": 4, "batch_size": 64, "learning_starts": 100}), seed=2)
    training = fit_population([quick, slow])
    assert list(training.learner.n_updates) == [300, 300]        # env steps after learning_starts
    stats = training.stats()
    assert stats["members"] == 2 and training.member_updates == 600
    # the quick member alternates an env step and an update (2 ticks per step), the slow one 4 and 4:
    # both finish near tick 2 x 400; lockstep rounds would have needed 300 + 300 x 3 / 4 update calls
    assert training.ticks <= 2 * 400 + 8
    assert 300 <= training.update_calls < 600 and stats["fill"] == pytest.approx(600 / training.update_calls / 2)
    # both in one update: the 32-row member is padded to 64 rows
    assert 0 < stats["row_padding"] <= 1 / 3
