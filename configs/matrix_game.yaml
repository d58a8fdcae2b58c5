# Figure 4 (section 5.2): a common best response (BR) to a TrajeDi population in a one-step
# cooperative matrix game. Values only; keys documented in launch/matrix_game.py
# (MatrixGameConfig). Run: python launch/matrix_game.py  (about a minute on 2 cores)
# Exact expected gradients over alpha x init sigma: python launch/matrix_game_sweep.py --set gradients=exact
#
# The payoff matrix (row player = seat 0 picks a row, column player = seat 1 a column, both
# get the entry). The paper's Figure 4a is an image that did not survive extraction; this
# matrix is designed from the paper's description, by reasoning, not tuned on results:
#
#          c1    c2    c3
#   r1    1.0   0.0   0.0      (r1,c1), (r2,c1), (r3,c2), (r4,c3) are the four SP optima.
#   r2    1.0   0.0   0.0      c1 is the best response to two different optimal rows, so
#   r3    0.0   1.0   0.6      "r1 or r2 with c1" is the only pair of distinct optimal joint
#   r4    0.0   0.6   1.0      actions with a common BR: the unique ZSC-robust solution (a BR
#                              class of size 2; the two conventions are classes of size 1).
#
# The off-diagonal 0.6 inside the {r3,r4} x {c2,c3} block is what pulls independent learners
# towards the arbitrary conventions: a row player whose partner has not settled on a column
# gets (1 + 0.6)/3 = 0.53 on average from r3 or r4 but only 1/3 from r1 or r2, so rows drift
# into the block, and there either convention is as good as the other. (Against a uniform row
# player c1 averages 0.5 and c2/c3 only 0.4, which keeps the robust class reachable.) Two
# learners that settled independently then disagree often: robust vs convention pays 0, the two
# conventions against each other 0.6. A TrajeDi pair cannot be diverse inside the block without
# costing the common BR 0.4 of cross-play per mismatched member, whereas (r1,c1) + (r2,c1) are
# fully diverse (JSD = log 2) and the BR (r1 or r2, c1) is optimal with both.
payoff:
  - [1.0, 0.0, 0.0]
  - [1.0, 0.0, 0.0]
  - [0.0, 1.0, 0.6]
  - [0.0, 0.6, 1.0]

num_runs: 50            # paper: 50 runs per scheme
population_size: 2      # paper: populations of two agents (+ the BR)
alpha: 1.0              # not given by the paper; JSD <= log 2 ~ 0.69 is then on the payoff's scale
gamma: 1.0              # one-step game: the paper notes gamma does not matter there
estimator: tangent      # eq. 6, the paper's estimator ("exact" = docs/design.md §6)
gradients: sampled      # REINFORCE on sampled games; "exact": the expected gradient, by enumeration

# Not given by the paper (our choices; the same optimiser as the tree experiment):
init_sigma: 1.0         # random init: logits ~ N(0, 1)
batch_size: 32          # games per policy (SP) and per (member, BR, seat order) (XP) per update
iterations: 1000
optimizer: sgd
lr: 1.0
baseline: leave_one_out
eval_every: 10          # exact SP/XP evaluation every 10 updates (learning curves)
log_every: 100
seed: 0
