# Zero-shot coordination testbed 2 (docs/matrix_env.md): the one-shot matrix game of
# envs/matrix_env.py. Method `trajedi_no_xp`, a control of the decisive study (issue 20, item 7):
# trajedi.yaml with members that get no cross-play training (population.member_xp: false). The
# members learn from their self-play games and the TrajeDi term only; the XP games with the BR
# are still played and train the BR as in trajedi.yaml. It tests the pull: the BR's cross-play
# drawing the members onto one convention. Same budget and settings as trajedi.yaml but that key.
name: zsc2_trajedi_no_xp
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
  # 0.1, not 1: at 1 a member's softmax over rows worth 5 and 0 stays far from one-hot, and the
  # TrajeDi push (scaled by 1/temperature) moved no greedy action up to alpha 10 (RESULTS.md,
  # "Alpha pilot"); chosen on pilot seeds 100-103, disjoint from the study's 0-9.
  temperature: 0.1
  trajedi:
    alpha: 2.0
    gamma: 0.5
    estimator: tangent
    is_level: local
    is_clip: 1.0
    monitor: true
    # the repairing guard (agents/guard.py, docs/design.md §11): a member whose greedy SP falls
    # below 4.5 (below the optimum 5, i.e. off every SP-optimal cell) for 2 checks is restored;
    # the lagrange guard let members settle on cells worth 3 or 0 in the pilots
    guard: {mode: restore, floor: fixed, floor_value: 4.5, alpha_cut: 0.5}
xp_batch_size: 64
# Uniform replay (alpha 0): with the default prioritised replay (alpha 0.9, beta 0.6) 3 of 5
# independent pilot runs stalled at SP 0 (docs/matrix_env.md, "Pilot"); uniform, they train.
replay: {capacity: 20000, alpha: 0.0}
population: {n_members: 2, train_br: true, br_weighting: eq7, member_xp: false}
rollout: {num_workers: 1, games_per_worker: 256, steps_per_call: 50}
flow: {warmup_episodes: 512, max_samples_per_insert: 6.0, publish_every: 10, br_max_staleness: 200}
budget: {total_env_steps: 100000000, max_wall_s: 0, max_cpu_s: 240}
eval: {every_env_steps: 0, games: 200}
checkpoint: {every_s: 0, save_replay: false}
logging: {progress_every_s: 30, tb_every_s: 10}
ray: {learner_torch_threads: 1}
