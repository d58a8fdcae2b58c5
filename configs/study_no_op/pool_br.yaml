# CPU study without Other-Play (RESULTS.md, "Small Hanabi", second study): pool of 2 members + a common BR without diversity (alpha = 0; the JSD is still monitored).
# Other-Play off, so that independent agents can settle on colour conventions; TrajeDi weight
# 0.002 (the first study's 0.01 drove one member of every pool to bomb out at once).
# The variant of configs/local.yaml: 2 colours x 3 ranks, 3 cards in hand (perfect score 6),
# Other-Play, aux task, partner's last action hidden. One process (serial runtime), one thread,
# a fixed wall-clock budget per run, so that every run of the study costs the same CPU time.
name: study_pool_br
runtime: serial
env: {colors: 2, ranks: 3, hand_size: 3, max_information_tokens: 4, max_life_tokens: 2,
      other_play: false, hide_last_action: true}
network: {ff_hidden: 128, ff_layers: 1, lstm_hidden: 128, lstm_layers: 1}
exploration: {mode: boltzmann, act_temperature: 0.25}
learner:
  lr: 5.0e-4
  batch_size: 32
  target_sync: 200
  n_step: 3
  aux_weight: 0.25
  temperature: 0.25
  trajedi: {alpha: 0.0, gamma: 0.5, estimator: tangent, is_level: local, is_clip: 1.0, monitor: true}
xp_batch_size: 32
replay: {capacity: 20000}
population: {n_members: 2, train_br: true, br_weighting: equal}
rollout: {num_workers: 1, games_per_worker: 64, steps_per_call: 50}
flow: {warmup_episodes: 256, max_samples_per_insert: 6.0, publish_every: 10, br_max_staleness: 200}
budget: {total_env_steps: 100000000, max_wall_s: 390}
eval: {every_env_steps: 0, games: 200}
checkpoint: {every_s: 0, save_replay: false}
logging: {progress_every_s: 60, tb_every_s: 30}
ray: {learner_torch_threads: 1}
