# Zero-shot coordination testbed (RESULTS.md section "ZSC"): the signalling game of
# envs/signal_game.py (docs/signal_game.md). Method `trajedi`: pool_br.yaml plus the TrajeDi
# term (alpha) with the reward guard on (learner.trajedi.guard, agents/guard.py): each member's
# diversity weight shrinks while its own return is below its best so far (the guard's tolerance).
# Epsilon-greedy acting (as every configs/zsc method): TrajeDi's importance weights pi/mu are
# truncated at 1 (is_clip) and stay usable on this 4-move game (RESULTS.md, ZSC pilots).
name: zsc_trajedi
runtime: serial
game: signal
signal: {rounds: 2, num_cards: 3, num_signals: 3, guess_reward: 4, reveal_cost: 1, other_play: false}
network: {ff_hidden: 64, ff_layers: 1, lstm_hidden: 64, lstm_layers: 1}
exploration: {mode: epsilon, eps_base: 0.4, eps_alpha: 7.0}
learner:
  # lr and batch: 120 s runs on one core reached greedy SP 5.0 (lr 1e-3, batch 32 / 64) and
  # 7.1 (lr 3e-3, batch 128) of 8; the learner is the bottleneck, so fewer, bigger steps pay.
  lr: 3.0e-3
  batch_size: 64
  target_sync: 100
  n_step: 3
  aux_weight: 0.25
  temperature: 1.0
  trajedi:
    alpha: 0.05
    gamma: 0.5
    estimator: tangent
    is_level: local
    is_clip: 1.0
    monitor: true
    guard: {mode: lagrange, tolerance: 0.05, lr: 0.3, ema: 0.9, warmup_updates: 0}
xp_batch_size: 64
replay: {capacity: 20000}
population: {n_members: 2, train_br: true, br_weighting: equal}
rollout: {num_workers: 1, games_per_worker: 256, steps_per_call: 50}
flow: {warmup_episodes: 512, max_samples_per_insert: 6.0, publish_every: 10, br_max_staleness: 200}
budget: {total_env_steps: 100000000, max_wall_s: 240}
eval: {every_env_steps: 0, games: 200}
checkpoint: {every_s: 0, save_replay: false}
logging: {progress_every_s: 30, tb_every_s: 10}
ray: {learner_torch_threads: 1}
