"""Exact eq. 7 analysis of small enumerable two-seat games (numpy only: no torch, no Ray).

Eq. 7 of the paper (docs/design.md §12 states the definitions used here) scores a population
pi_1..pi_n and its common best response BR as

    V = sum_i J_SP(pi_i) + alpha * JSD_gamma(pi_1..pi_n) + B(BR; pi_1..pi_n)

with the BR's part B under one of two weightings (`WEIGHTINGS`):

    eq7:   B = J_SP(BR) + sum_i  J_XP(BR, pi_i)      (the paper's: n XP terms to one SP term)
    equal: B = J_SP(BR) + mean_i J_XP(BR, pi_i)      (SP and XP weighted 1:1)

J_XP(a, b) = (J(a at seat 0, b at seat 1) + J(b at seat 0, a at seat 1)) / 2 (both seat
orders, as the rollout workers play them), and J_SP(a) = J(a, a). Every quantity is computed
exactly by enumerating the game's trajectories (`EnumGame`): a game is a list of trajectories,
each a list of steps (acting seat, information-set key, action), a chance probability and a
return. A policy is a table ``probs[I, A]`` over the game's information sets (both seats').

Two classes of BR are searched (`BR_CLASSES`):

- ``memory``: any pure policy of the full information sets (a seat's whole observation
  history, what an LSTM agent can condition on). The best one is found by coordinate ascent
  over the two seats, each step an exact backward-induction best response, and is certified
  optimal when it reaches an upper bound (`BestBR.certified`).
- ``memoryless``: any pure policy of the coarse information sets (``coarse`` keys: what the
  acting seat sees of the current round only), by brute-force enumeration.

`analyse` enumerates population configurations (multisets of n members from a game's
candidate conventions), finds each one's best BR, and reports the best configuration of each
kind (collapse, diverse with a common BR, diverse without) and the alpha windows in which
each kind is eq. 7's optimum. `launch/eq7_table.py` prints it.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Hashable, Iterable, Literal, Sequence

import numpy as np

Weighting = Literal["eq7", "equal"]
WEIGHTINGS: tuple[Weighting, ...] = ("eq7", "equal")
BRClass = Literal["memory", "memoryless"]
BR_CLASSES: tuple[BRClass, ...] = ("memory", "memoryless")
LOG_FLOOR = -1e30
"""Floor for log 0 (a deterministic policy's other actions), as in `pbt.base.trajedi`."""
TOL = 1e-9


@dataclass(frozen=True)
class Step:
    """One decision of a trajectory."""

    seat: int
    key: Hashable
    """Full information set: everything the acting seat has observed (must include the seat)."""
    coarse: Hashable
    """Memoryless information set: what the seat sees of the current round only."""
    action: int
    legal: tuple[int, ...]


@dataclass(frozen=True)
class Trajectory:
    steps: tuple[Step, ...]
    prob: float
    """Chance probability epsilon(tau)."""
    ret: float
    """Return R(tau)."""


@dataclass
class EnumGame:
    """A finite two-seat game as the table of all its trajectories (built by `build`).

    K trajectories padded to T steps, I full information sets, C coarse ones, A actions.
    """

    name: str
    action_names: tuple[str, ...]
    keys: list[Hashable]
    """[I] full information-set keys."""
    seat_of: np.ndarray
    """[I] int: acting seat of each information set."""
    legal: np.ndarray
    """[I, A] bool."""
    coarse_of: np.ndarray
    """[I] int: the coarse information set of each full one."""
    coarse_keys: list[Hashable]
    coarse_legal: np.ndarray
    """[C, A] bool."""
    infoset: np.ndarray
    """[K, T] int (0 on padding)."""
    action: np.ndarray
    """[K, T] int (0 on padding)."""
    seat: np.ndarray
    """[K, T] int (-1 on padding)."""
    mask: np.ndarray
    """[K, T] bool."""
    env_prob: np.ndarray
    """[K] chance probability."""
    ret: np.ndarray
    """[K] return."""
    sp_max: float
    """Best self-play value of the game (used only by the upper bound of `best_br`)."""
    depth: np.ndarray = field(init=False)
    """[I] int: number of own earlier decisions before an information set (perfect recall)."""

    def __post_init__(self) -> None:
        depth = np.full(len(self.keys), -1, np.int64)
        K, T = self.mask.shape
        for k in range(K):
            count = [0, 0]
            for t in range(T):
                if not self.mask[k, t]:
                    break
                i, s = int(self.infoset[k, t]), int(self.seat[k, t])
                if depth[i] not in (-1, count[s]):
                    raise ValueError(f"{self.name}: information set {self.keys[i]!r} is met at "
                                     "different own depths (no perfect recall)")
                depth[i] = count[s]
                count[s] += 1
        self.depth = depth

    @property
    def num_infosets(self) -> int:
        return len(self.keys)

    @property
    def num_actions(self) -> int:
        return len(self.action_names)

    # ------------------------------------------------------------ policies
    def pure(self, choose: Callable[[Hashable], int]) -> np.ndarray:
        """[I, A] the deterministic policy playing ``choose(coarse key)`` (a memoryless policy)."""
        probs = np.zeros((self.num_infosets, self.num_actions))
        for i in range(self.num_infosets):
            a = int(choose(self.coarse_keys[self.coarse_of[i]]))
            if not self.legal[i, a]:
                raise ValueError(f"{self.name}: action {a} illegal at {self.coarse_keys[self.coarse_of[i]]!r}")
            probs[i, a] = 1.0
        return probs

    def from_actions(self, actions: np.ndarray) -> np.ndarray:
        """[I, A] one-hot policy from [I] chosen actions."""
        probs = np.zeros((self.num_infosets, self.num_actions))
        probs[np.arange(self.num_infosets), actions] = 1.0
        return probs

    def compose(self, seat0: np.ndarray, seat1: np.ndarray) -> np.ndarray:
        """[I, A]: seat 0's information sets from `seat0`, seat 1's from `seat1`."""
        return np.where((self.seat_of == 0)[:, None], seat0, seat1)

    def step_probs(self, probs: np.ndarray) -> np.ndarray:
        """[K, T] pi(a_t | I_t), 1 on padding."""
        return np.where(self.mask, probs[self.infoset, self.action], 1.0)

    def reach(self, probs: np.ndarray) -> np.ndarray:
        """[K] P(tau | pi) = epsilon(tau) prod_t pi(a_t | I_t)."""
        return self.env_prob * self.step_probs(probs).prod(axis=1)

    def value(self, seat0: np.ndarray, seat1: np.ndarray) -> float:
        """J(seat0 at seat 0, seat1 at seat 1), exactly."""
        return float(self.reach(self.compose(seat0, seat1)) @ self.ret)

    def sp(self, probs: np.ndarray) -> float:
        return self.value(probs, probs)

    def xp(self, a: np.ndarray, b: np.ndarray) -> float:
        """J_XP(a, b): the mean over both seat orders."""
        return 0.5 * (self.value(a, b) + self.value(b, a))


def build(name: str, action_names: Sequence[str], trajectories: Iterable[Trajectory],
          sp_max: float) -> EnumGame:
    """The `EnumGame` of an explicit list of trajectories (chance probabilities must sum to 1)."""
    trajs = list(trajectories)
    A = len(action_names)
    keys: dict[Hashable, int] = {}
    ckeys: dict[Hashable, int] = {}
    seat_of: list[int] = []
    legal: list[np.ndarray] = []
    coarse_of: list[int] = []
    clegal: list[np.ndarray] = []
    T = max(len(t.steps) for t in trajs)
    K = len(trajs)
    infoset = np.zeros((K, T), np.int64)
    action = np.zeros((K, T), np.int64)
    seat = np.full((K, T), -1, np.int64)
    mask = np.zeros((K, T), bool)
    for k, tr in enumerate(trajs):
        for t, st in enumerate(tr.steps):
            lm = np.zeros(A, bool)
            lm[list(st.legal)] = True
            if st.key not in keys:
                keys[st.key] = len(keys)
                seat_of.append(st.seat)
                legal.append(lm)
                if st.coarse not in ckeys:
                    ckeys[st.coarse] = len(ckeys)
                    clegal.append(lm)
                coarse_of.append(ckeys[st.coarse])
            i = keys[st.key]
            if seat_of[i] != st.seat or not np.array_equal(legal[i], lm) \
                    or coarse_of[i] != ckeys.get(st.coarse, -1):
                raise ValueError(f"{name}: information set {st.key!r} is inconsistent")
            if not np.array_equal(clegal[coarse_of[i]], lm):
                raise ValueError(f"{name}: coarse set {st.coarse!r} mixes legal-move sets")
            infoset[k, t], action[k, t], seat[k, t], mask[k, t] = i, st.action, st.seat, True
    env_prob = np.array([t.prob for t in trajs])
    uniform = sum(t.prob * float(np.prod([1.0 / len(st.legal) for st in t.steps])) for t in trajs)
    if not math.isclose(uniform, 1.0, rel_tol=1e-9):
        raise ValueError(f"{name}: the trajectories' probabilities under the uniform policy sum "
                         f"to {uniform}, not 1 (a trajectory is missing or repeated)")
    return EnumGame(name=name, action_names=tuple(action_names), keys=list(keys),
                    seat_of=np.array(seat_of, np.int64), legal=np.array(legal),
                    coarse_of=np.array(coarse_of, np.int64), coarse_keys=list(ckeys),
                    coarse_legal=np.array(clegal), infoset=infoset, action=action, seat=seat,
                    mask=mask, env_prob=env_prob, ret=np.array([t.ret for t in trajs], float),
                    sp_max=float(sp_max))


# --------------------------------------------------------------------- JSD_gamma (eq. 5)
def log_step_probs(game: EnumGame, members: Sequence[np.ndarray]) -> np.ndarray:
    """[n, K, T] log pi_j(a_t | I_t) of each member (self-play: it acts at both seats), floored
    at `LOG_FLOOR`; 0 on padding."""
    out = []
    for p in members:
        sp = game.step_probs(p)
        with np.errstate(divide="ignore"):
            out.append(np.where(game.mask, np.maximum(np.log(sp), LOG_FLOOR), 0.0))
    return np.stack(out)


def jsd_gamma(game: EnumGame, members: Sequence[np.ndarray], gamma: float) -> float:
    """JSD_gamma of eq. 5 over the members' self-play trajectory distributions, exactly.

    The same quantity as `pbt.base.trajedi.jsd_gamma_exact` (docs/design.md §3; tested
    against it): (1/n) sum_i sum_tau P(tau | pi_i) (1/T(tau)) sum_t (log delta_i,t -
    log delta_hat_t), log delta_j,t = sum_t' gamma^|t - t'| log p_j,t' (0^0 = 1).
    """
    if len(members) < 2:
        raise ValueError(f"jsd_gamma needs at least 2 members, got {len(members)}")
    return jsd_gamma_logs(log_step_probs(game, members), game.mask, game.env_prob, gamma)


def jsd_gamma_logs(lp: np.ndarray, mask: np.ndarray, env_prob: np.ndarray, gamma: float) -> float:
    """`jsd_gamma` from the members' step log-probabilities lp [n, K, T] (0 on padding) of a
    game's K trajectories, with mask [K, T] and chance probabilities env_prob [K]: for policies
    that are not tables, e.g. networks driven through every trajectory (`pbt.signal_exact`)."""
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")
    n = lp.shape[0]
    if n < 2:
        raise ValueError(f"jsd_gamma needs at least 2 members, got {n}")
    T = lp.shape[2]
    d = np.abs(np.arange(T)[:, None] - np.arange(T)[None, :])
    kern = np.where(d == 0, 1.0, gamma ** np.maximum(d, 1) if gamma > 0 else 0.0)  # [T, T]
    ld = np.einsum("nks,ts->nkt", lp, kern)                      # [n, K, T] log delta_j,t
    m = ld.max(axis=0)
    ldhat = m + np.log(np.exp(ld - m).sum(axis=0)) - math.log(n)  # [K, T]
    length = mask.sum(axis=1)                                    # [K]
    terms = ((ld - ldhat) * mask).sum(axis=2) / np.maximum(length, 1)   # [n, K]
    weight = env_prob[None, :] * np.exp(lp.sum(axis=2))           # [n, K] P(tau | pi_i)
    return float((weight * terms).sum() / n)


# --------------------------------------------------------------------- eq. 7
def br_weights(weighting: str, n: int) -> tuple[float, float]:
    """(weight of J_SP(BR), weight of each J_XP(BR, pi_i)) under a weighting."""
    if weighting == "eq7":
        return 1.0, 1.0
    if weighting == "equal":
        return 1.0, 1.0 / n
    raise ValueError(f"weighting: expected one of {WEIGHTINGS}, got {weighting!r}")


def br_term(game: EnumGame, br: np.ndarray, members: Sequence[np.ndarray], weighting: str) -> float:
    w_sp, w_xp = br_weights(weighting, len(members))
    return w_sp * game.sp(br) + w_xp * sum(game.xp(br, m) for m in members)


def eq7_value(game: EnumGame, members: Sequence[np.ndarray], br: np.ndarray, alpha: float,
              gamma: float, weighting: str) -> float:
    """V = sum_i J_SP(pi_i) + alpha JSD_gamma + the BR's part under `weighting`."""
    jsd = jsd_gamma(game, members, gamma) if alpha else 0.0
    return sum(game.sp(m) for m in members) + alpha * jsd + br_term(game, br, members, weighting)


# --------------------------------------------------------------------- best responses
def seat_best_response(game: EnumGame, seat: int, partners: Sequence[tuple[np.ndarray, float]],
                       prefer: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Exact pure best response of `seat`'s information sets to a weighted set of partners.

    Maximises sum_p w_p J(seat plays sigma, the other seat plays p) by backward induction over
    the seat's own information sets (deepest first; exact under perfect recall). Returns
    ([I] actions, defined on `seat`'s information sets; elsewhere from `prefer` or 0, value).
    Ties keep `prefer`'s action.
    """
    other = game.seat != seat                                   # [K, T] (padding: seat -1)
    W = np.zeros(game.env_prob.shape)
    for probs, w in partners:
        sp = np.where(other & game.mask, game.step_probs(probs), 1.0)
        W += w * game.env_prob * sp.prod(axis=1)                # [K]
    acts = (prefer.argmax(axis=1) if prefer is not None else np.zeros(game.num_infosets, np.int64))
    acts = acts.copy()
    L = np.ones_like(W)                                          # own later steps played
    own = (game.seat == seat) & game.mask
    step_depth = np.where(own, game.depth[game.infoset], -1)     # [K, T]
    for dpt in range(int(step_depth.max()), -1, -1):
        ks, ts = np.nonzero(step_depth == dpt)
        inf, act = game.infoset[ks, ts], game.action[ks, ts]
        val = np.zeros((game.num_infosets, game.num_actions))
        np.add.at(val, (inf, act), W[ks] * L[ks] * game.ret[ks])
        for i in np.unique(inf):
            v = np.where(game.legal[i], val[i], -np.inf)
            best = float(v.max())
            if v[acts[i]] < best - TOL * max(1.0, abs(best)) or not game.legal[i, acts[i]]:
                acts[i] = int(v.argmax())
        L[ks] = L[ks] * (act == acts[inf])
    return acts, float((W * L * game.ret).sum())


@dataclass
class BestBR:
    probs: np.ndarray
    """[I, A] the best BR found (pure)."""
    value: float
    """Its BR part of eq. 7 under the weighting."""
    upper: float
    """An upper bound on any BR's part (memory class; = value for memoryless enumeration)."""

    @property
    def certified(self) -> bool:
        return self.value >= self.upper - 1e-7 * max(1.0, abs(self.upper))


def best_br_memory(game: EnumGame, members: Sequence[np.ndarray], weighting: str,
                   starts: Sequence[np.ndarray] = (), max_iter: int = 50) -> BestBR:
    """The best pure full-memory BR, by coordinate ascent over the seats from several starts.

    Each step is `seat_best_response` of one seat to {the BR's other seat: w_sp, each member:
    w_xp / 2}. The upper bound is w_sp sp_max + (w_xp / 2) (max_sigma0 sum_i J(sigma0, pi_i) +
    max_sigma1 sum_i J(pi_i, sigma1)); a BR reaching it is optimal.
    """
    n = len(members)
    w_sp, w_xp = br_weights(weighting, n)
    best: tuple[float, np.ndarray] | None = None
    for start in list(starts) + list(members):
        cur = start.copy()
        val = br_term(game, cur, members, weighting)
        for _ in range(max_iter):
            for s in (0, 1):
                partners = [(cur, w_sp)] + [(m, w_xp / 2) for m in members]
                acts, _ = seat_best_response(game, s, partners, prefer=cur)
                cur = game.compose(*((game.from_actions(acts), cur) if s == 0
                                     else (cur, game.from_actions(acts))))
            new = br_term(game, cur, members, weighting)
            if new <= val + TOL:
                val = max(val, new)
                break
            val = new
        if best is None or val > best[0] + TOL:
            best = (val, cur)
    assert best is not None
    _, u0 = seat_best_response(game, 0, [(m, w_xp / 2) for m in members])
    _, u1 = seat_best_response(game, 1, [(m, w_xp / 2) for m in members])
    return BestBR(probs=best[1], value=best[0], upper=w_sp * game.sp_max + u0 + u1)


class MemorylessClass:
    """Every pure memoryless policy of a game (one action per coarse information set), with
    the exact value arrays that make any configuration's best memoryless BR a lookup."""

    def __init__(self, game: EnumGame, limit: int = 200_000, chunk: int = 4096):
        choices = [np.flatnonzero(row) for row in game.coarse_legal]
        count = int(np.prod([len(c) for c in choices], dtype=np.float64))
        if count > limit:
            raise ValueError(f"{game.name}: {count} memoryless pure policies (> {limit})")
        self.game = game
        # int8: A < 128, and the gathers below are memory-bound
        self.actions = np.array(list(itertools.product(*choices)), np.int8)  # [P, C]
        self.size = len(self.actions)
        self._full = self.actions[:, game.coarse_of]              # [P, I]
        # Whether policy p plays the seat-s steps of trajectory k is computed once per distinct
        # "own steps" signature (many trajectories differ only in the other seat's moves):
        # self._sig[s] = ([P, U_s] bool, [K] signature of each trajectory).
        self._sig = [self._matches(s) for s in (0, 1)]
        w = game.env_prob * game.ret
        (m0, i0), (m1, i1) = self._sig
        self.sp = np.concatenate([(m0[a:a + chunk][:, i0] & m1[a:a + chunk][:, i1]) @ w
                                  for a in range(0, self.size, chunk)])   # [P]

    def _matches(self, seat: int) -> tuple[np.ndarray, np.ndarray]:
        g = self.game
        own = (g.seat == seat) & g.mask                            # [K, T]
        coarse = np.where(own, g.coarse_of[g.infoset], -1)
        act = np.where(own, g.action, -1)
        sig = np.concatenate([coarse, act], axis=1)               # [K, 2T]
        uniq, inv = np.unique(sig, axis=0, return_inverse=True)
        T = g.mask.shape[1]
        uc, ua = uniq[:, :T], uniq[:, T:]                          # [U, T]
        out = np.ones((self.size, len(uniq)), bool)
        for t in range(T):
            on = uc[:, t] >= 0
            out[:, on] &= self.actions[:, uc[on, t]] == ua[on, t].astype(np.int8)[None, :]
        return out, inv.reshape(-1)

    def xp_with(self, member: np.ndarray) -> np.ndarray:
        """[P] J_XP(p, member) for every pure memoryless p."""
        g = self.game
        r = []
        for seat in (0, 1):
            other = (g.seat == 1 - seat) & g.mask
            w = g.env_prob * np.where(other, g.step_probs(member), 1.0).prod(axis=1) * g.ret
            match, inv = self._sig[seat]
            r.append(match @ np.bincount(inv, weights=w, minlength=match.shape[1]))
        return 0.5 * (r[0] + r[1])

    def policy(self, p: int) -> np.ndarray:
        return self.game.from_actions(self._full[p])


# --------------------------------------------------------------------- configurations
@dataclass
class Candidate:
    name: str
    probs: np.ndarray


@dataclass
class ConfigResult:
    members: tuple[str, ...]
    sp_sum: float
    jsd: float
    br: dict[str, dict[str, Any]]
    """(class, weighting) -> {"br": name, "value": B, "xp": [...], "sp": J_SP(BR),
    "certified": bool}; keys "memory/eq7" etc."""
    kind: str = ""


def describe_policy(game: EnumGame, probs: np.ndarray, candidates: Sequence[Candidate],
                    namer: Callable[[EnumGame, np.ndarray], str] | None) -> str:
    for c in candidates:
        if np.array_equal(c.probs, probs):
            return c.name
    # Equal on every trajectory it can reach with some partner = same behaviour
    return namer(game, probs) if namer else "other"


def analyse(game: EnumGame, candidates: Sequence[Candidate], ns: Sequence[int] = (2, 3),
            gamma: float = 0.5, classes: Sequence[str] = BR_CLASSES,
            namer: Callable[[EnumGame, np.ndarray], str] | None = None,
            alpha_max: float = 100.0) -> dict[str, Any]:
    """Every multiset of n candidates with its best BR per (class, weighting), the best
    configuration of each kind, and the alpha windows where each kind is eq. 7's optimum."""
    exhaustive = len(game.coarse_keys) == game.num_infosets
    ml = MemorylessClass(game) if ("memoryless" in classes or exhaustive) else None
    xp_arr = {c.name: ml.xp_with(c.probs) for c in candidates} if ml else {}
    sp_of = {c.name: game.sp(c.probs) for c in candidates}
    uniform = game.legal / game.legal.sum(axis=1, keepdims=True)
    out: dict[str, Any] = {"game": game.name, "gamma": gamma, "sp_max": game.sp_max,
                           "candidates": {c.name: sp_of[c.name] for c in candidates},
                           # the pull on a learner whose partner has not settled yet
                           "xp_with_uniform": {c.name: game.xp(c.probs, uniform) for c in candidates},
                           "n": {}}
    for n in ns:
        results: list[ConfigResult] = []
        for combo in itertools.combinations_with_replacement(range(len(candidates)), n):
            mem = [candidates[i] for i in combo]
            probs = [m.probs for m in mem]
            jsd = jsd_gamma(game, probs, gamma)
            res = ConfigResult(members=tuple(m.name for m in mem),
                               sp_sum=sum(sp_of[m.name] for m in mem), jsd=jsd, br={})
            for wt in WEIGHTINGS:
                w_sp, w_xp = br_weights(wt, n)
                ml_best = None
                if ml is not None:
                    tot = w_sp * ml.sp + w_xp * sum(xp_arr[m.name] for m in mem)
                    p = int(tot.argmax())
                    ml_best = (ml.policy(p), float(tot[p]))
                for cls in classes:
                    if cls == "memoryless":
                        assert ml_best is not None
                        brp, val, cert = ml_best[0], ml_best[1], True
                    elif ml_best is not None and exhaustive:
                        # every information set is its own coarse one: the enumeration is
                        # over all pure policies, so it is the memory class's optimum too
                        brp, val, cert = ml_best[0], ml_best[1], True
                    else:
                        starts = [c.probs for c in candidates] + ([ml_best[0]] if ml_best else [])
                        b = best_br_memory(game, probs, wt, starts=starts)
                        brp, val, cert = b.probs, b.value, b.certified
                    xps = [game.xp(brp, m.probs) for m in mem]
                    res.br[f"{cls}/{wt}"] = {
                        "br": describe_policy(game, brp, candidates, namer), "value": val,
                        "sp": game.sp(brp), "xp": xps, "certified": bool(cert)}
            res.kind = _kind(res, sp_of, game.sp_max)
            results.append(res)
        out["n"][str(n)] = _summarise(results, classes, alpha_max)
    return out


def _kind(res: ConfigResult, sp_of: dict[str, float], sp_max: float) -> str:
    """collapse (JSD ~ 0) | diverse_common_br (every member SP-optimal and some BR matches
    each member's SP in XP, i.e. a BR class in the paper's sense; tested with the eq7 memory
    BR when present) | diverse (anything else)."""
    if res.jsd < 1e-9:
        return "collapse"
    key = "memory/eq7" if "memory/eq7" in res.br else "memoryless/eq7"
    b = res.br[key]
    opt = all(sp_of[m] >= sp_max - 1e-9 for m in res.members)
    common = all(x >= sp_of[m] - 1e-9 for x, m in zip(b["xp"], res.members, strict=True))
    return "diverse_common_br" if opt and common and b["sp"] >= sp_max - 1e-9 else "diverse"


def alpha_windows(lines: Sequence[tuple[float, float, str]], alpha_max: float) -> list[dict[str, Any]]:
    """The upper envelope of lines V(alpha) = a + alpha j on [0, alpha_max]: a list of
    {"from", "to", "label"} intervals, label of the optimal line (ties: the higher slope
    above the breakpoint, which is what the interval's interior sees)."""
    a = np.array([x[0] for x in lines])
    j = np.array([x[1] for x in lines])
    bps = {0.0, alpha_max}
    for p in range(len(lines)):
        dj = j[p] - j
        ok = np.abs(dj) > 1e-12
        x = (a[ok] - a[p]) / dj[ok]
        bps.update(float(v) for v in x[(x > 0) & (x < alpha_max)])
    pts = sorted(bps)
    out: list[dict[str, Any]] = []
    for lo, hi in zip(pts[:-1], pts[1:], strict=True):
        if hi - lo < 1e-12:
            continue
        mid = 0.5 * (lo + hi)
        v = a + mid * j
        top = int(np.argmax(v))
        lab = lines[top][2]
        if out and out[-1]["label"] == lab:
            out[-1]["to"] = hi
        else:
            out.append({"from": lo, "to": hi, "label": lab})
    return out


def _summarise(results: list[ConfigResult], classes: Sequence[str], alpha_max: float) -> dict[str, Any]:
    summary: dict[str, Any] = {}
    for cls in classes:
        for wt in WEIGHTINGS:
            key = f"{cls}/{wt}"
            tot = [r.sp_sum + r.br[key]["value"] for r in results]
            best_of_kind: dict[str, Any] = {}
            for kind in ("collapse", "diverse_common_br", "diverse"):
                idx = [i for i, r in enumerate(results) if r.kind == kind]
                if not idx:
                    continue
                # best at alpha = 0, ties broken by the larger JSD
                i = max(idx, key=lambda i: (round(tot[i], 9), results[i].jsd))
                r = results[i]
                best_of_kind[kind] = {"members": list(r.members), "sp_sum": r.sp_sum,
                                      "jsd": r.jsd, "value_at_alpha0": tot[i], **r.br[key]}
            lines = [(tot[i], r.jsd, r.kind) for i, r in enumerate(results)]
            windows = alpha_windows(lines, alpha_max)
            # the same with configuration names, for the winners
            named = alpha_windows([(tot[i], r.jsd, "+".join(r.members)) for i, r in enumerate(results)],
                                  alpha_max)
            summary[key] = {"best": best_of_kind, "windows": windows, "winners": named,
                            "all_certified": all(r.br[key]["certified"] for r in results)}
    return summary


# --------------------------------------------------------------------- games
def reached_infosets(game: EnumGame, probs: np.ndarray, partners: Sequence[np.ndarray]) -> np.ndarray:
    """[I] bool: information sets reached with positive probability in self-play or in
    cross-play (both seat orders) with any of `partners`."""
    hit = np.zeros(game.num_infosets, bool)
    for a, b in [(probs, probs)] + [(probs, p) for p in partners] + [(p, probs) for p in partners]:
        joint = game.compose(a, b)
        sp = game.step_probs(joint)
        # reach before step t
        before = np.cumprod(np.concatenate([np.ones((sp.shape[0], 1)), sp[:, :-1]], axis=1), axis=1)
        live = (before * game.env_prob[:, None] > 0) & game.mask
        hit[np.unique(game.infoset[live])] = True
    return hit


def policy_summary(game: EnumGame, probs: np.ndarray, partners: Sequence[np.ndarray]) -> str:
    """A pure policy in words: per coarse information set the action(s) it takes where it is
    reached (with itself or `partners`); several actions = it adapts to the history."""
    hit = reached_infosets(game, probs, partners)
    acts: dict[Hashable, set[str]] = {}
    for i in np.flatnonzero(hit):
        key = game.coarse_keys[game.coarse_of[i]]
        acts.setdefault(key, set()).add(game.action_names[int(probs[i].argmax())])
    parts = [f"{_key_str(k)}:{'/'.join(sorted(v))}" for k, v in acts.items()]
    adaptive = any(len(v) > 1 for v in acts.values())
    return ("adaptive " if adaptive else "") + " ".join(sorted(parts))


def _key_str(key: Hashable) -> str:
    if isinstance(key, tuple):
        return ".".join(_key_str(k) for k in key if k is not None)
    return str(key)


def matrix_game(payoff: Sequence[Sequence[float]], name: str = "matrix") -> EnumGame:
    """Seat 0 picks a row, then seat 1 a column without seeing it; both get payoff[row][col]."""
    m = np.asarray(payoff, float)
    rows, cols = m.shape
    names = [f"r{r + 1}" for r in range(rows)] + [f"c{c + 1}" for c in range(cols)]
    trajs = [Trajectory(steps=(Step(0, (0, "row"), "row", r, tuple(range(rows))),
                               Step(1, (1, "col"), "col", rows + c, tuple(range(rows, rows + cols)))),
                        prob=1.0, ret=float(m[r, c]))
             for r in range(rows) for c in range(cols)]
    return build(name, names, trajs, sp_max=float(m.max()))


def corridor_game(reward: float = 1.0) -> EnumGame:
    """Figure 1's corridor with its walk collapsed to the choice of an end: A (seat 0) picks
    left/right, B (seat 1) sees it and picks an end; reward iff both pick the same end."""
    names = ["A:left", "A:right", "B:left", "B:right"]
    trajs = [Trajectory(steps=(Step(0, (0, "A"), "A", a, (0, 1)),
                               Step(1, (1, "B", a), ("B", a), 2 + b, (2, 3))),
                        prob=1.0, ret=reward if a == b else 0.0)
             for a in (0, 1) for b in (0, 1)]
    return build("corridor", names, trajs, sp_max=reward)


def signal_game(num_cards: int = 3, num_signals: int | None = None, rounds: int = 2,
                guess_reward: float = 4.0, reveal_cost: float = 1.0) -> EnumGame:
    """The signalling game of envs/signal_game.py (no Other-Play), as a trajectory table.

    Full information sets are a seat's whole observation history (its cards, every move it
    saw, revealed cards, outcomes); coarse ones the current round only: ("send", card) or
    ("recv", sender move, revealed card or None). Actions use the env's indices.
    """
    K, R = num_cards, rounds
    M = num_signals if num_signals is not None else K
    V = M
    names = [f"S{i + 1}" for i in range(M)] + ["V"] + [f"G{k + 1}" for k in range(K)]
    send_legal = tuple(range(M + 1))
    guess_legal = tuple(range(M + 1, M + 1 + K))
    trajs: list[Trajectory] = []

    def rec(r: int, cards: tuple[int, ...], hist: tuple[tuple, tuple], steps: tuple[Step, ...],
            ret: float) -> None:
        if r == R:
            trajs.append(Trajectory(steps=steps, prob=float(K) ** -R, ret=ret))
            return
        c, snd = cards[r], r % 2
        rcv = 1 - snd
        h = list(hist)
        h[snd] = h[snd] + (("card", c),)
        for m in send_legal:
            st1 = Step(snd, (snd, h[snd]), ("send", c), m, send_legal)
            h2 = list(h)
            h2[snd] = h[snd] + (("move", "me", m),)
            h2[rcv] = h[rcv] + (("move", "partner", m, c if m == V else None),)
            seen = c if m == V else None
            for g in range(K):
                st2 = Step(rcv, (rcv, h2[rcv]), ("recv", names[m], seen), M + 1 + g, guess_legal)
                right = g == c
                h3 = (h2[0] + (("guess", "me" if rcv == 0 else "partner", g, right),),
                      h2[1] + (("guess", "me" if rcv == 1 else "partner", g, right),))
                rec(r + 1, cards, h3, steps + (st1, st2),
                    ret - (reveal_cost if m == V else 0.0) + (guess_reward if right else 0.0))

    for cards in itertools.product(range(K), repeat=R):
        rec(0, cards, ((), ()), (), 0.0)
    return build(f"signal(K={K},M={M},R={R})", names, trajs, sp_max=R * guess_reward)


def signal_candidates(game: EnumGame, num_cards: int = 3, num_signals: int | None = None
                      ) -> list[Candidate]:
    """The signalling game's conventions: every bijective code (send signal code[c], decode
    it, read a reveal) and the reveal (reveal, read it; signals decoded by the identity)."""
    K = num_cards
    M = num_signals if num_signals is not None else K
    out = []

    def policy(send: Callable[[int], int], decode: Callable[[int], int]) -> np.ndarray:
        def choose(key: Hashable) -> int:
            assert isinstance(key, tuple)
            if key[0] == "send":
                return send(int(key[1]))
            m, seen = key[1], key[2]
            return M + 1 + (int(seen) if m == "V" else decode(int(m[1:]) - 1))
        return game.pure(choose)

    if M >= K:
        for perm in itertools.permutations(range(M), K):
            inv = {s: c for c, s in enumerate(perm)}
            out.append(Candidate("code" + "".join(str(p + 1) for p in perm),
                                 policy(perm.__getitem__, _decoder(inv))))
    out.append(Candidate("reveal", policy(lambda c: M, lambda s: min(s, K - 1))))
    return out


def _decoder(inv: dict[int, int]) -> Callable[[int], int]:
    """signal -> card of a code (signals the code does not use decode to card 0)."""
    return lambda s: inv.get(s, 0)


def matrix_candidates(game: EnumGame) -> list[Candidate]:
    """Every pure joint policy (row, column) of a matrix game."""
    rows = [a for a in range(game.num_actions) if game.action_names[a].startswith("r")]
    cols = [a for a in range(game.num_actions) if game.action_names[a].startswith("c")]
    def joint(r: int, c: int) -> Callable[[Hashable], int]:
        return lambda key: r if key == "row" else c

    return [Candidate(f"{game.action_names[r]}{game.action_names[c]}", game.pure(joint(r, c)))
            for r in rows for c in cols]


def corridor_candidates(game: EnumGame) -> list[Candidate]:
    """Every pure policy: A's end, B's answer to each end (follow, always left/right, swap)."""
    out = []
    names = {(2, 3): "follow", (2, 2): "left", (3, 3): "right", (3, 2): "swap"}
    def policy(a: int, bl: int, br: int) -> Callable[[Hashable], int]:
        return lambda key: a if key == "A" else (bl if key[1] == 0 else br)  # type: ignore[index]

    for a in (0, 1):
        for (bl, br), nm in names.items():
            out.append(Candidate(f"A{'LR'[a]}/B{nm}", game.pure(policy(a, bl, br))))
    return out


# --------------------------------------------------------------------- registry
@dataclass(frozen=True)
class GameSpec:
    """An enumerable game the CLI knows: how to build it and its candidate conventions."""

    build: Callable[[], EnumGame]
    candidates: Callable[[EnumGame], list[Candidate]]
    about: str


FIG4_PAYOFF = [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.6], [0.0, 0.6, 1.0]]
"""The repo's Figure 4 matrix (configs/matrix_game.yaml)."""


def _testbed() -> EnumGame:
    from envs.matrix_env import MatrixEnvConfig  # the env's default payoff is the testbed

    return matrix_game(MatrixEnvConfig().payoff, name="testbed(matrix_env)")


def _signal() -> EnumGame:
    from envs.signal_game import SignalGameConfig  # the env's defaults (configs/zsc)

    c = SignalGameConfig()
    return signal_game(c.num_cards, c.num_signals, c.rounds, c.guess_reward, c.reveal_cost)


GAMES: dict[str, GameSpec] = {
    "matrix": GameSpec(lambda: matrix_game(FIG4_PAYOFF), matrix_candidates,
                       "the repo's Figure 4 matrix (configs/matrix_game.yaml), every pure joint policy"),
    "corridor": GameSpec(corridor_game, corridor_candidates,
                         "Figure 1's corridor, every pure policy"),
    "signal": GameSpec(_signal, signal_candidates,
                       "the signalling game of configs/zsc (envs/signal_game.py defaults): "
                       "members are the 6 codes and the reveal"),
    "testbed": GameSpec(_testbed, matrix_candidates,
                        "configs/zsc2's matrix game (envs/matrix_env.py default: Figure 4 x 5), "
                        "every pure joint policy"),
}
