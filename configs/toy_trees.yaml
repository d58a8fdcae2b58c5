# Figure 3 (section 5.1): TrajeDi on the two trees of Figure 2.
# Values only; every key is documented in launch/toy_trees.py (ToyTreesConfig), e.g.
#   python -c "from pbt.base.config import describe; from launch.toy_trees import ToyTreesConfig; print(describe(ToyTreesConfig))"
# Run: python launch/toy_trees.py  (about 2-4 minutes on 2 cores)

trees: [complete, incomplete]
depth: 4                 # complete binary tree, 16 leaves (paper)
incomplete_leaves: 16    # chain of 16 leaves (paper)
high_reward: 1.0         # leaves 1, 2, 4, 8, 16 (paper)
low_reward: 0.1          # every other leaf (paper)

num_populations: 10      # paper
population_size: 5       # paper: n = number of solutions
alpha: 4.0               # paper's value on the incomplete tree; the paper gives none for the
                         # complete tree, so the same weight is used there
gamma: 1.0               # paper: gamma = 1 (plain trajectory JSD)
estimator: both          # run eq. 6 ("tangent") and docs/design.md §6 ("exact", top-level results:
                         # more solutions found at no cost in return, RESULTS.md, "The reward guard")
guard:                   # reward guard of the TrajeDi settings (agents/guard.py); off = plain alpha
  mode: "off"            # "lagrange" or "gate" to turn it on (quote "off": YAML reads off as false)

# Not given by the paper (our choices, see RESULTS.md for a sensitivity check):
init_sigma: 1.0          # random init: logits ~ N(0, 1)
batch_size: 32           # trajectories per member per update, sampled by that member
iterations: 1000         # every setting has converged by ~500 updates at this step size
optimizer: sgd           # plain policy gradient
lr: 1.0
baseline: leave_one_out  # REINFORCE baseline: mean of the other returns in the batch
coverage_threshold: 0.5  # a solution counts as found if some member puts >= 0.5 on it
log_every: 100
seed: 0
