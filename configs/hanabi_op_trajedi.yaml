# The paper's Hanabi set-up (Table 1, row "OP POOL BR + TRAJEDI"): full two-player Hanabi,
# Other-Play colour permutations, the auxiliary card task, the partner's last action hidden,
# a pool of 3 members + a common best response, TrajeDi on.
#
# R2D2 / Other-Play hyperparameters follow facebookresearch/hanabi_SAD
# (pyhanabi/tools/op_2player.sh and the defaults of pyhanabi/selfplay.py): Adam lr 6.25e-5,
# eps 1.5e-5, gradient clip 5, discount 0.999, 3-step targets, batch 128, target sync every
# 2500 updates, 512-unit LSTM with 2 layers, prioritized replay alpha 0.9 / beta 0.6, buffer of
# 131072 episodes, Ape-X epsilons with base 0.1 and alpha 7, 80 x 80 = 6400 parallel games,
# colour shuffling (Other-Play). The TrajeDi weight and action discount are not given in the
# paper's main text: alpha and gamma below are our choice.
#
# Scale: the paper trained each agent on 2 GPUs for 48-72 h; this needs a cluster
# (launch/cluster_aws.yaml). Replay here: 3 members + BR = 4 policies, each with an SP and an XP
# buffer; keep replay.capacity x 18 kB x 8 buffers (about 19 GB; observations are stored
# bit-packed, see BENCHMARKS.md) within the replay nodes' memory.
name: op_trajedi
seed: 0
runtime: ray
env:
  colors: 5
  ranks: 5
  hand_size: 5
  max_information_tokens: 8
  max_life_tokens: 3
  other_play: true
  hide_last_action: true
network:
  ff_hidden: 512
  ff_layers: 1
  lstm_hidden: 512
  lstm_layers: 2
  dueling: true
  aux: true
# Acting: the Other-Play recipe is epsilon-greedy (base 0.1, alpha 7). We act with Boltzmann over
# the softmax head at the learner's temperature instead, in all three configs so that the
# methods stay comparable: with epsilon-greedy behaviour the TrajeDi importance weights pi / mu
# collapse (measured on configs/local.yaml: mean 0.02, ESS 3-8 %). For the plain OP recipe set
# mode: epsilon, eps_base: 0.1, eps_alpha: 7.0.
exploration:
  mode: boltzmann
  act_temperature: 0.25
learner:
  lr: 6.25e-5
  adam_eps: 1.5e-5
  discount: 0.999
  n_step: 3
  target_sync: 2500
  batch_size: 128
  max_grad_norm: 5.0
  priority_eta: 0.9
  aux_weight: 0.25
  temperature: 0.25
  device: cuda
  trajedi:
    alpha: 0.05
    gamma: 0.5
    estimator: tangent
    is_level: local
    is_clip: 1.0
xp_batch_size: 128
replay:
  capacity: 131072
  alpha: 0.9
  beta: 0.6
population:
  n_members: 3
  train_br: true
  xp_weight: 1.0
  br_sp_weight: 1.0
  br_weighting: equal   # BR SP:XP 1:1, as before this key existed (eq7: n:1)
rollout:
  num_workers: 40
  games_per_worker: 160
  steps_per_call: 100
flow:
  warmup_episodes: 10000
  max_samples_per_insert: 0.0
  publish_every: 50
  br_updates_per_member_update: 1.0
  br_max_staleness: 500
budget:
  total_env_steps: 20000000000
  max_wall_s: 259200
eval:
  every_env_steps: 50000000
  games: 1000
checkpoint:
  every_s: 1800
  keep: 2
  save_replay: false
logging:
  progress_every_s: 60
  tb_every_s: 60
ray:
  address: auto
  worker_num_cpus: 1
  learner_num_cpus: 4
  learner_num_gpus: 1
  learner_torch_threads: 4
  worker_max_restarts: 10
  call_timeout_s: 900
