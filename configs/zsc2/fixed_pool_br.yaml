# Zero-shot coordination testbed 2 (docs/matrix_env.md): the one-shot matrix game of
# envs/matrix_env.py. Method `fixed_pool_br`, a control of the decisive study (issue 20, item 7),
# the upper bound: pool_br.yaml with the 2 members replaced by fixed scripted players inside the
# robust class (population.fixed_members, 1-based [row, col]): member 0 plays (r1, c1), member 1
# (r2, c1), deterministically, and never learn. Only the BR trains, in SP and in XP with them
# under the same eq7 weighting, so its XP / SP say what a BR of a perfectly diverse in-class pool
# reaches at this budget. Same budget and settings as pool_br.yaml but that key.
name: zsc2_fixed_pool_br
runtime: serial
game: matrix
matrix: {payoff: [[5, 0, 0], [5, 0, 0], [0, 5, 3], [0, 3, 5]]}
network: {ff_hidden: 64, ff_layers: 1, lstm_hidden: 64, lstm_layers: 1}
exploration: {mode: epsilon, eps_base: 0.4, eps_alpha: 7.0}
learner:
  lr: 3.0e-3
  batch_size: 64
  target_sync: 100
  n_step: 3
  aux_weight: 0.0
  temperature: 1.0
  trajedi: {alpha: 0.0, gamma: 0.5, estimator: tangent, is_level: local, is_clip: 1.0, monitor: true}
xp_batch_size: 64
# Uniform replay (alpha 0): with the default prioritised replay (alpha 0.9, beta 0.6) 3 of 5
# independent pilot runs stalled at SP 0 (docs/matrix_env.md, "Pilot"); uniform, they train.
replay: {capacity: 20000, alpha: 0.0}
population: {n_members: 2, train_br: true, br_weighting: eq7, fixed_members: [[1, 1], [2, 1]]}
rollout: {num_workers: 1, games_per_worker: 256, steps_per_call: 50}
flow: {warmup_episodes: 512, max_samples_per_insert: 6.0, publish_every: 10, br_max_staleness: 200}
budget: {total_env_steps: 100000000, max_wall_s: 0, max_cpu_s: 240}
eval: {every_env_steps: 0, games: 200}
checkpoint: {every_s: 0, save_replay: false}
logging: {progress_every_s: 30, tb_every_s: 10}
ray: {learner_torch_threads: 1}
