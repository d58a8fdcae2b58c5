"""The interface every batched two-player env of the project has (`VecEnv`), and its records.

Two envs implement it: `envs.hanabi.HanabiVecEnv` (Hanabi over HLE) and
`envs.signal_game.SignalGameVecEnv` (a small signalling game);
`envs.factory.make_vec_env` builds the one a config selects. Everything
outside ``envs/`` (rollout workers, replay, learners, evaluation, analysis)
uses only what `VecEnv` and `StepOutput` declare here, so both games run
through the same system. HLE-only extras (``layout``, ``hle_state``,
``uid_to_move``, ...) stay on `HanabiVecEnv` and are used by its tests only.

Conventions shared by both envs: N games stepped together, seats 0 and 1;
the acting seat gives a legal move, the waiting seat the no-op (index
``A - 1``); a finished game is replaced at once by a new one in its slot
(auto-reset: ``reward``, ``done``, ``score``, ``bombed`` and
``final_colour_perm`` describe the game that ended, every other field the new
game's first position); Other-Play permutations ``colour_perm[n, s, c]``:
seat s sees the game's symmetric label c (a Hanabi colour, a signal of the
signalling game) as ``colour_perm[n, s, c]`` (identity when Other-Play is off).

This module imports neither torch nor ray.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass
class StepOutput:
    """What `VecEnv.reset` / `step` return; N games, seats 0 and 1 (see module doc)."""

    obs: np.ndarray
    """[N, 2, D] uint8 0/1: seat s's observation of the current position, in seat s's
    Other-Play frame."""
    legal: np.ndarray
    """[N, 2, A] bool: acting seat: its legal moves in its own frame (no-op False);
    the other seat: only the no-op (index A - 1)."""
    acting: np.ndarray
    """[N] int8: the seat to move next."""
    reward: np.ndarray
    """[N] float32: score change caused by the move just made (Hanabi: losing the last life
    drops the score to 0, so that move's reward is minus the fireworks total). 0 on reset."""
    done: np.ndarray
    """[N] bool: the move just made ended the game (the slot already holds a new game)."""
    score: np.ndarray
    """[N] int32: final score of the game that just ended where done, else 0."""
    aux: np.ndarray
    """[N, 2, H] int8: aux-head targets, classes 0..2 per slot (Hanabi: per own card 0
    playable now, 1 already played on its firework, 2 other; the signalling game: see
    `envs.signal_game`)."""
    aux_mask: np.ndarray
    """[N, 2, H] bool: which aux targets count (Hanabi: the slot holds a card)."""
    colour_perm: np.ndarray
    """[N, 2, C] int8: Other-Play permutation of the current game: seat s sees true label c
    as colour_perm[n, s, c] (identity when Other-Play is off)."""
    final_colour_perm: np.ndarray
    """[N, 2, C] int8: permutation of the game that reward/done/score describe; differs from
    colour_perm only where done."""
    bombed: np.ndarray
    """[N] bool: where done, the game ended by losing the last life token (Hanabi's end-of-game
    status OUT_OF_LIFE_TOKENS; its score is then 0); False elsewhere (always False in games
    without lives)."""


class IllegalActionError(ValueError):
    """An action that is not legal for its seat; the message names game, seat and legal moves."""


def check_actions(actions: np.ndarray, num_games: int, num_actions: int, who: str) -> np.ndarray:
    """``actions`` as an [N, 2] int64 array, after the checks every env's ``step`` makes
    (type, shape, integer dtype, range); `who` names the caller in the messages (e.g.
    ``"HanabiVecEnv.step"``). Legality per seat is the env's own check."""
    N, A = num_games, num_actions
    if not isinstance(actions, np.ndarray):
        raise TypeError(f"{who}: actions must be a numpy array of shape "
                        f"[num_games={N}, 2], got {type(actions).__name__}")
    if actions.shape != (N, 2):
        raise ValueError(f"{who}: actions must have shape [num_games={N}, 2] "
                         f"(one action per seat), got {actions.shape}")
    if not np.issubdtype(actions.dtype, np.integer):
        raise TypeError(f"{who}: actions must have an integer dtype "
                        f"(shape [{N}, 2]), got {actions.dtype}")
    act = actions.astype(np.int64, copy=False)
    bad = (act < 0) | (act >= A)
    if bad.any():
        g, s = (int(i) for i in np.argwhere(bad)[0])
        raise IllegalActionError(f"{who}: game {g}, seat {s}: action "
                                 f"{int(act[g, s])} out of range [0, {A})")
    return act


class VecEnv(Protocol):
    """What the system reads of a batched env (`HanabiVecEnv`, `SignalGameVecEnv`)."""

    num_games: int
    """N."""
    obs_dim: int
    """D, the length of one seat's observation."""
    num_actions: int
    """A: the game's moves plus the no-op (the last index)."""
    noop: int
    """A - 1."""
    hand_size: int
    """H: slots of the aux targets (the aux head's size)."""
    num_colors: int
    """C: length of an Other-Play permutation."""
    max_score: int
    """The best final score a game can have."""
    game_seeds: np.ndarray
    """[N] int64: the seed of each game slot's own random stream (decks, cards)."""

    def reset(self) -> StepOutput: ...

    def step(self, actions: np.ndarray) -> StepOutput: ...

    def move_names(self) -> list[str]:
        """A names, the last ``"noop"`` (analysis groups them by their first letter)."""
        ...

    def close(self) -> None: ...
