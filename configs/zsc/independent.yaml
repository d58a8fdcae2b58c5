# Zero-shot coordination testbed (RESULTS.md section "ZSC"): the signalling game of
# envs/signal_game.py (docs/signal_game.md): 2 rounds, 3 cards, 3 free signals and a costly
# grounded reveal. Method `independent`: one self-play agent per run, no BR, no diversity, no
# Other-Play. Each run learns some arbitrary code (cards -> signals, one of 3! = 6), and runs of
# different seeds pick different codes, so their cross-play is far below their self-play.
# One process (serial runtime), one thread, a fixed wall-clock budget per run (as the two pool
# methods), so every run of `launch/cpu_study.py --configs configs/zsc` costs the same CPU time.
name: zsc_independent
runtime: serial
game: signal
signal: {rounds: 2, num_cards: 3, num_signals: 3, guess_reward: 4, reveal_cost: 1, other_play: false}
network: {ff_hidden: 64, ff_layers: 1, lstm_hidden: 64, lstm_layers: 1}
# Epsilon-greedy (Ape-X per-game epsilons): nothing here needs mu close to pi (no TrajeDi).
exploration: {mode: epsilon, eps_base: 0.4, eps_alpha: 7.0}
learner:
  # lr and batch: 120 s runs on one core reached greedy SP 5.0 (lr 1e-3, batch 32 / 64) and
  # 7.1 (lr 3e-3, batch 128) of 8; the learner is the bottleneck, so fewer, bigger steps pay.
  lr: 3.0e-3
  batch_size: 128
  target_sync: 100
  n_step: 3
  aux_weight: 0.25
  temperature: 1.0
  trajedi: {alpha: 0.0, gamma: 0.5, estimator: tangent, is_level: local, is_clip: 1.0, monitor: false}
xp_batch_size: 128
replay: {capacity: 20000}
population: {n_members: 1, train_br: false, br_weighting: equal}
rollout: {num_workers: 1, games_per_worker: 256, steps_per_call: 50}
flow: {warmup_episodes: 512, max_samples_per_insert: 6.0, publish_every: 10, br_max_staleness: 200}
budget: {total_env_steps: 100000000, max_wall_s: 240}
eval: {every_env_steps: 0, games: 200}
checkpoint: {every_s: 0, save_replay: false}
logging: {progress_every_s: 30, tb_every_s: 10}
ray: {learner_torch_threads: 1}
