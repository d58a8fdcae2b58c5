# The project's image for the Ray cluster configs in launch/ (ray up).
#
# Ray inside the image must equal the Ray pinned in constraints.txt (2.61.0),
# the one the project is tested with and the one launch/cluster_*.yaml were
# validated against; use the same Ray on the machine that runs `ray up`.
# tests/test_dockerfile.py checks the tag below against the pin.
#
# CPU image (head and rollout workers):
#   docker build -t trajedi-hanabi:latest .
# GPU image (learners): Ray's -gpu tag (an alias of a CUDA tag; a specific
# -cuXXX tag works too) and a CUDA build of torch. PyPI's Linux torch wheel is
# a CUDA build, or use the download.pytorch.org/whl/cuXXX index that matches
# the base image's CUDA:
#   docker build -t trajedi-hanabi:latest-gpu \
#     --build-arg BASE_IMAGE=rayproject/ray:2.61.0-py311-gpu \
#     --build-arg TORCH_INDEX_URL=https://pypi.org/simple .
# Then push both under your registry's names and put those names in
# launch/cluster_aws.yaml / launch/cluster_local.yaml.
#
# Building needs network access to PyPI (and to download.pytorch.org for the
# CPU torch): constraints.txt pins torch==2.13.0, which a CPU index serves as
# 2.13.0+cpu (a local version that satisfies the pin) without the multi-GB
# CUDA libraries PyPI's wheel pulls in.

ARG BASE_IMAGE=rayproject/ray:2.61.0-py311-cpu
FROM ${BASE_IMAGE}

ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu

# hanabi-learning-environment 0.0.4 ships as source and builds a C++ library
# with CMake; CMake 4 refuses its old cmake_minimum_required without this.
ENV CMAKE_POLICY_VERSION_MINIMUM=3.5

# A compiler and CMake for that build (the base image may have neither), and
# rsync, which `ray rsync-down` runs inside the container (docker exec).
USER root
RUN apt-get update \
    && apt-get install -y --no-install-recommends build-essential cmake rsync \
    && rm -rf /var/lib/apt/lists/*
USER ray

WORKDIR /home/ray/trajedi-hanabi
COPY --chown=ray . .

# torch first, from the chosen index, within the pin; then the project with
# the versions the project is tested with. Ray is already in the base image
# at the pinned version, so pip keeps it. The project's own build (the C step
# of the Hanabi env, envs/_hanabi_c_build.py) needs hanabi-learning-environment
# in pip's isolated build environment too: with pip's cache on for that line,
# HLE is compiled once and its wheel reused for the install, then the cache goes.
RUN pip install --no-cache-dir --index-url "${TORCH_INDEX_URL}" -c constraints.txt torch \
    && pip install -c constraints.txt . && pip cache purge \
    && python -c "import ray, torch, hanabi_learning_environment.pyhanabi, pbt; print('ray', ray.__version__, 'torch', torch.__version__)"
