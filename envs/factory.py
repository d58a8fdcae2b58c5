"""The one place a batched env is built: `make_vec_env` picks the game a config selects.

A training run's config (`pbt.pool_config.PoolConfig`) names its game in
``game`` ("hanabi", the default: the ``env`` section; "signal": the
``signal`` section; "matrix": the ``matrix`` section, envs/matrix_env.py). Every component that needs an env (rollout workers,
evaluation, `launch/evaluate.py`, benchmarks) calls `make_vec_env` with
that run config or with the selected game's own config (`game_config`), so
adding a game means adding it here only.

This module imports neither torch nor ray.
"""

from __future__ import annotations

from typing import Any, Literal, Mapping, Union

from envs.hanabi import HanabiConfig, HanabiVecEnv
from envs.matrix_env import MatrixEnvConfig, MatrixVecEnv
from envs.signal_game import SignalGameConfig, SignalGameVecEnv
from envs.vec_env import VecEnv
from pbt.base.config import ConfigError, from_dict

Game = Literal["hanabi", "signal", "matrix"]
EnvConfig = Union[HanabiConfig, SignalGameConfig, MatrixEnvConfig]
"""The config of one game's env."""

# game name -> (its section of a run config, its config class)
GAMES: dict[str, tuple[str, type]] = {"hanabi": ("env", HanabiConfig), "signal": ("signal", SignalGameConfig),
                                      "matrix": ("matrix", MatrixEnvConfig)}


def game_config(cfg: Any) -> EnvConfig:
    """The env config `cfg` selects: `cfg` itself if it is a game's config, else the section
    its ``game`` names (a run config: ``cfg.env`` for hanabi, ``cfg.signal`` for signal)."""
    if isinstance(cfg, (HanabiConfig, SignalGameConfig, MatrixEnvConfig)):
        return cfg
    game = getattr(cfg, "game", None)
    if game not in GAMES:
        raise TypeError(f"game_config: expected a HanabiConfig, a SignalGameConfig or a run config "
                        f"with game in {sorted(GAMES)}, got {type(cfg).__name__} (game={game!r})")
    return getattr(cfg, GAMES[game][0])


def game_name(env_cfg: EnvConfig) -> Game:
    """'hanabi', 'signal' or 'matrix': the game an env config is for."""
    for name, (_, cls) in GAMES.items():
        if isinstance(env_cfg, cls):
            return name  # type: ignore[return-value]
    raise TypeError(f"game_name: not a game's env config: {type(env_cfg).__name__}")


def game_config_from_dict(data: Mapping[str, Any]) -> EnvConfig:
    """The selected game's env config from a run config as plain data (a checkpoint
    manifest's): ``game`` (absent = "hanabi", as before the key existed) and its section.
    ConfigError naming the key on bad data."""
    game = data.get("game", "hanabi")
    if game not in GAMES:
        raise ConfigError(f"expected one of {', '.join(map(repr, GAMES))}, got {game!r}", "game")
    section, cls = GAMES[game]
    return from_dict(cls, dict(data.get(section) or {}), _prefix=section)


def make_vec_env(cfg: Any, num_games: int, seed: int) -> VecEnv:
    """`num_games` games of the game `cfg` selects (see `game_config`), seeded by `seed`."""
    env_cfg = game_config(cfg)
    if isinstance(env_cfg, SignalGameConfig):
        return SignalGameVecEnv(env_cfg, num_games, seed)
    if isinstance(env_cfg, MatrixEnvConfig):
        return MatrixVecEnv(env_cfg, num_games, seed)
    return HanabiVecEnv(env_cfg, num_games, seed)
