"""Only what pyproject.toml cannot declare: the cffi extension `envs._hanabi_c` (the C backend
of `envs.hanabi.HanabiVecEnv`), compiled by envs/_hanabi_c_build.py at install time."""

from setuptools import setup

setup(cffi_modules=["envs/_hanabi_c_build.py:ffibuilder"])
