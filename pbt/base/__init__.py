"""The bottom layer: what every other part of the project builds on, importing nothing of it.

- `pbt.base.core`: the typed records that cross component boundaries (Episode, Batch,
  Snapshot, ...), the episode spec table, the component Protocols and episode routing;
- `pbt.base.config`: the dataclass-config machinery (strict YAML, one-line errors);
- `pbt.base.trajedi`: the TrajeDi maths (kernels, divergence, the estimators).

`tests/test_import_contract.py` checks that nothing here imports upward.
"""
