# The README's default run: a small Hanabi variant that visibly learns in 10-20 minutes on a
# laptop CPU (2 colours x 3 ranks, 3 cards in hand: perfect score 6), with everything the paper's
# set-up has: Other-Play, the aux task, the partner's last action hidden, a population of 2
# members + a common best response trained with TrajeDi, on a local Ray instance.
name: local
seed: 0
runtime: ray
env:
  colors: 2
  ranks: 3
  hand_size: 3
  max_information_tokens: 4
  max_life_tokens: 2
  other_play: true
  hide_last_action: true
network:
  ff_hidden: 128
  ff_layers: 1
  lstm_hidden: 128
  lstm_layers: 1
# Boltzmann acting over the softmax head at the learner's temperature keeps the behaviour policy
# close to the policy TrajeDi differentiates: epsilon-greedy acting made the importance weights
# collapse (mean 0.02, effective sample size 3-8 % on this config), which turns TrajeDi off.
exploration:
  mode: boltzmann
  act_temperature: 0.25
learner:
  lr: 5.0e-4
  batch_size: 32
  target_sync: 200
  n_step: 3
  aux_weight: 0.25
  temperature: 0.25
  # TrajeDi weight: the CPU study's second value (RESULTS.md). At 0.01 one member of every pool
  # collapsed to a short, bombing policy; at 0.005 (a 5-minute run of this config) too; at 0.002
  # one pool in three. Watch score/sp/member* and trajedi/jsd_mean in TensorBoard.
  trajedi:
    alpha: 0.002
    gamma: 0.5
    estimator: tangent
    is_level: local
    is_clip: 1.0
xp_batch_size: 32
replay:
  capacity: 20000
population:
  n_members: 2
  train_br: true
  br_weighting: equal   # BR SP:XP 1:1, as before this key existed (eq7: n:1)
rollout:
  num_workers: 2
  games_per_worker: 64
  steps_per_call: 200
flow:
  warmup_episodes: 256
  # rollouts wait while a learner has replayed fewer than 4 episodes per episode inserted: on a
  # laptop the learners, not the env, limit how fast the population improves
  min_samples_per_insert: 4.0
  max_samples_per_insert: 8.0
  publish_every: 10
  br_max_staleness: 200
budget:
  total_env_steps: 5000000
  max_wall_s: 900
eval:
  every_env_steps: 250000
  games: 200
checkpoint:
  every_s: 300
logging:
  progress_every_s: 30
  tb_every_s: 15
# fits a 2-CPU machine or cluster: 3 learners x 0.25 + 2 workers x 0.5 = 1.75 CPUs reserved
ray:
  worker_num_cpus: 0.5
  learner_num_cpus: 0.25
