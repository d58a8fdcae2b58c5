"""cffi (API mode) build script of `envs._hanabi_c`, the C backend of `envs.hanabi.HanabiVecEnv`.

Run by setuptools at install time through ``cffi_modules`` in setup.py, so the
project's usual install (``make install``: ``pip install -c constraints.txt -e
".[dev]"``) compiles it; by hand: ``python envs/_hanabi_c_build.py`` (writes
the module next to this file).

The C source (envs/hanabi_step.c) is compiled against the declarations of the
``pyhanabi.h`` that hanabi-learning-environment ships: its ``extern "C"``
block (the same lines pyhanabi.py itself reads as its cdef) with
``<stdbool.h>`` for its ``bool``. Under pip's build isolation the installed
copy of the target environment is not visible, so hanabi-learning-environment
is a build requirement in pyproject.toml (pip reuses the wheel it caches). The
extension does not link against ``libpyhanabi.so``: at import time
`envs.hanabi` hands it the addresses of pyhanabi's own loaded functions
(``hb_bind``), so both drive the same library instance.
"""

from __future__ import annotations

import hashlib
import importlib.util
import re
from pathlib import Path

from cffi import FFI

HERE = Path(__file__).resolve().parent
# Not "_hanabi_c.c": cffi writes its generated module source under that name.
SOURCE = HERE / "hanabi_step.c"

# The API Python sees; it mirrors the definitions in _hanabi_c.c (cffi checks the struct
# layout against them when it compiles).
CDEF = """
typedef struct hb_dims {
    int num_games; int num_moves; int hand_size; int colors; int ranks; int dim;
    int board; int fireworks; int info; int life; int discards; int last_action; int knowledge;
    int last_action_stop; int deck_bits; int max_info; int max_life; int rank_counts[5];
    int hide_last_action; int num_perms;
} hb_dims;
typedef struct hb_env hb_env;

const char *hb_source_digest(void);
const char *hb_function_names(void);
int hb_bind(const uint64_t *addr, int n);
hb_env *hb_env_new(const hb_dims *d, const uint64_t *game_ptrs, const uint64_t *move_ptrs,
                   const int32_t *uid_table, const int32_t *obs_src, const int32_t *act_src);
void hb_env_free(hb_env *e);
uint64_t hb_state_address(hb_env *e, int g);
int hb_is_live(hb_env *e, int g);
void hb_reset(hb_env *e, int8_t *acting);
int hb_apply(hb_env *e, const int64_t *actions, const int64_t *perm_id, const uint8_t *legal,
             float *reward, uint8_t *done, int32_t *score, uint8_t *bombed, int8_t *acting);
int hb_observe(hb_env *e, const int8_t *acting, const int64_t *perm_id, uint8_t *obs,
               uint8_t *legal, uint8_t *legal_keep, int8_t *aux, uint8_t *aux_mask);
"""


def hle_header() -> Path:
    """The ``pyhanabi.h`` of the installed hanabi-learning-environment (not imported)."""
    spec = importlib.util.find_spec("hanabi_learning_environment")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("building envs._hanabi_c needs hanabi-learning-environment "
                           "installed (it ships pyhanabi.h)")
    path = Path(next(iter(spec.submodule_search_locations))) / "pyhanabi.h"
    if not path.is_file():
        raise RuntimeError(f"building envs._hanabi_c: no pyhanabi.h at {path}")
    return path


def c_declarations(header: Path) -> str:
    """The ``extern "C" { ... }`` block of pyhanabi.h without its C++ wrapper lines."""
    lines, inside, found = [], False, False
    for line in header.read_text().splitlines():
        if re.match(r'extern *"C" *{', line):
            inside = found = True
        elif re.match(r'} */[*] *extern *"C" *[*]/', line):
            inside = False
        elif inside:
            lines.append(line)
    if not found or inside:
        raise RuntimeError(f"building envs._hanabi_c: no extern \"C\" block in {header}")
    return "\n".join(lines)


def source_digest(folder: Path = HERE) -> str:
    """sha256 of the C source and this script in ``folder``: compiled into the module, and
    compared at import by `envs.hanabi`, so a build from other sources is refused."""
    h = hashlib.sha256()
    for name in ("hanabi_step.c", "_hanabi_c_build.py"):
        h.update((folder / name).read_bytes())
    return h.hexdigest()


def make_builder() -> FFI:
    header = hle_header()
    preamble = "\n".join([
        "#include <stdbool.h>", "#include <stdint.h>", "#include <stdlib.h>",
        "#include <string.h>",
        f'#line 1 "{header}"', c_declarations(header),
        f'#line 1 "{SOURCE}"', SOURCE.read_text(),
        f'const char *hb_source_digest(void) {{ return "{source_digest()}"; }}',
    ])
    ffi = FFI()
    ffi.cdef(CDEF)
    ffi.set_source("envs._hanabi_c", preamble, extra_compile_args=["-O3", "-std=gnu11"])
    return ffi


ffibuilder = make_builder()

if __name__ == "__main__":
    import shutil
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        built = Path(ffibuilder.compile(tmpdir=tmp))
        for old in HERE.glob("_hanabi_c*.so"):     # e.g. pip's _hanabi_c.abi3.so: one copy only
            old.unlink()
        shutil.copy(built, HERE / built.name)
        print(HERE / built.name)
