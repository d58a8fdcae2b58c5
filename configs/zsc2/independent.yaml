# Zero-shot coordination testbed 2 (docs/matrix_env.md): the one-shot matrix game of
# envs/matrix_env.py, the repo's Figure 4 matrix times 5. Its eq. 7 analysis
# (python launch/eq7_table.py --game testbed) shows a BR class of size 2 ({r1, r2} with c1) that
# TrajeDi can fill for free, and a pull (the 3s) that draws independent learners into the
# {r3, r4} x {c2, c3} block. Method `independent`: one self-play agent per run, no BR, no
# diversity. Runs of different seeds that settle on different optima cross-play badly.
# One process (serial runtime), one thread, a CPU-time budget per run, as the pool methods.
name: zsc2_independent
runtime: serial
game: matrix
matrix: {payoff: [[5, 0, 0], [5, 0, 0], [0, 5, 3], [0, 3, 5]]}
network: {ff_hidden: 64, ff_layers: 1, lstm_hidden: 64, lstm_layers: 1}
exploration: {mode: epsilon, eps_base: 0.4, eps_alpha: 7.0}
learner:
  lr: 3.0e-3
  batch_size: 128
  target_sync: 100
  n_step: 3
  aux_weight: 0.0
  temperature: 1.0
  trajedi: {alpha: 0.0, gamma: 0.5, estimator: tangent, is_level: local, is_clip: 1.0, monitor: false}
xp_batch_size: 128
# Uniform replay (alpha 0): with the default prioritised replay (alpha 0.9, beta 0.6) 3 of 5
# independent pilot runs stalled at SP 0 (docs/matrix_env.md, "Pilot"); uniform, they train.
replay: {capacity: 20000, alpha: 0.0}
population: {n_members: 1, train_br: false, br_weighting: eq7}
rollout: {num_workers: 1, games_per_worker: 256, steps_per_call: 50}
flow: {warmup_episodes: 512, max_samples_per_insert: 6.0, publish_every: 10, br_max_staleness: 200}
budget: {total_env_steps: 100000000, max_wall_s: 0, max_cpu_s: 240}
eval: {every_env_steps: 0, games: 200}
checkpoint: {every_s: 0, save_replay: false}
logging: {progress_every_s: 30, tb_every_s: 10}
ray: {learner_torch_threads: 1}
