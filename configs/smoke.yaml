# CI smoke run: tiny Hanabi variant and networks, two rollout workers,
# population of 2 + BR with TrajeDi on. About two minutes on 2 CPU cores.
name: smoke
seed: 0
runtime: ray
env:
  colors: 2
  ranks: 2
  hand_size: 2
  max_information_tokens: 3
  max_life_tokens: 1
  other_play: true
  hide_last_action: true
network:
  ff_hidden: 32
  ff_layers: 1
  lstm_hidden: 32
  lstm_layers: 1
exploration:
  mode: boltzmann
  act_temperature: 0.25
learner:
  lr: 1.0e-3
  batch_size: 8
  target_sync: 50
  temperature: 0.25
  trajedi:
    alpha: 0.5
    gamma: 0.5
    estimator: tangent
xp_batch_size: 8
replay:
  capacity: 2000
population:
  n_members: 2
  train_br: true
  br_weighting: equal   # BR SP:XP 1:1, as before this key existed (eq7: n:1)
rollout:
  num_workers: 2
  games_per_worker: 16
  steps_per_call: 50
flow:
  warmup_episodes: 16
  max_samples_per_insert: 8.0
  publish_every: 5
  br_max_staleness: 50
budget:
  total_env_steps: 20000
eval:
  every_env_steps: 10000
  games: 32
checkpoint:
  every_s: 60
logging:
  progress_every_s: 5
  tb_every_s: 5
# Reservations fit a 2-CPU cluster (`ray start --head --num-cpus 2`, README "Running on a
# cluster"): 3 learners x 0.25 + 2 workers x 0.5 = 1.75 CPUs. They are Ray's bookkeeping only;
# the processes share the cores the machine has.
ray:
  worker_num_cpus: 0.5
  learner_num_cpus: 0.25
