"""Batched multi-seed DDPG (and TD3): K seeded agents of one configuration trained as one computation.

This is stable-baselines3's DDPG as `hpo.agents.build_model` builds it, detail for detail (SB3
2.x: OffPolicyAlgorithm.learn / collect_rollouts / _sample_action / _store_transition,
TD3.train with DDPG's settings, ReplayBuffer.sample, OrnsteinUhlenbeckActionNoise), for K
seeds at once (issue 12). Seed k is the agent SB3 trains with seed k:
  * initial weights: SB3's model for seed k is built and its weights are stacked;
  * random streams, drawn in SB3's order: numpy's legacy RandomState(k) (SB3 seeds the global
    one) gives the OU noise (one normal per action dimension per env step) and the minibatch
    indices (per gradient step); a Box seeded k gives the uniform warm-up actions; the env is
    reset with seed k first, then continues its own stream (DummyVecEnv);
  * each env step: a uniform action while k < learning_starts, else the actor's; SB3's
    scale/unscale round trip, + OU noise, clipped to [-1, 1]; the transition is stored with
    next_obs = the terminal observation and done = terminated, so a truncated episode
    bootstraps (SB3's timeout handling); the noise restarts from 0 with each episode;
  * every train_freq env steps, once k > learning_starts: the learning rate of the schedule at
    progress 1 - k/N, then as many gradient steps as env steps were collected
    (gradient_steps = -1), each: critic to r + (1 - done) gamma Q'(s', mu'(s')), actor to
    max Q(s, mu(s)), Polyak update of the critic's then the actor's target;
  * the SEC penalty schedule kappa(k) on the global step k (as hpo.agents.training.SecSchedule).

Stacking: a layer is W (K, out, in) and b (K, out), its widths zero-padded to multiples of 16
(`networks.WIDTH_QUANTUM`) so that a seed's numbers do not depend on K or its slot (MKL rounds odd
widths differently by batch count and alignment); products over the seed axis are batched
matmuls (`stacked_linear`); a network's layers are views of one flat tensor. The update's
gradients are written out rather than taken by autograd (`StackedMLP.backward`,
`BatchedTD3.update`): autograd's ops in autograd's order, so the same float32 numbers, without
building a graph for every step. With the hidden activations computed in place, an update at
K = 8 takes 28 % less time than through autograd (3.59 vs 4.97 ms, medians of 5 runs side by
side on the 2-core development machine). The optimisers are torch.optim's over the stacked
tensors: Adam, RMSprop and SGD are elementwise with a step count common to all seeds (every
seed updates at the same steps), so one optimiser over stacked tensors is K independent
optimisers. Losses are summed over seeds; the gradient of the sum with respect to seed k's
parameters is seed k's own.

Each seed ends as a normal run directory (hpo.agents.rundir.RunDirectory: config.json, curve.csv,
model.zip, status.json with engine "batched" and the batch's seeds) holding a normal SB3 model,
so `sec-hpo evaluate --agent DIR` works.
The grid and the drive (the benchmarks with a batched plant env: envs.vector, envs.drive.vector);
DDPG and TD3; no checkpoints.

The package, by job: `networks` (StackedMLP, the stacked layers and their written-out backward),
`learner` (noise, replay, BatchedTD3's update), `training` (the loop, curves, run directories),
`evaluation` (a test case as one batch). The population engine (a prototype: members of
different configurations in one computation, each bit for bit the agent it is alone; see
docs/population.md): `population_networks` (padded networks with blocked contractions),
`population_optim` (per-member Adam, RMSprop, SGD), `population` (the update, replay, loop).
"""
