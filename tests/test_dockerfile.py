"""Static checks of the Dockerfile (no Docker engine runs here, so it is never built in CI).

The checks that matter for `ray up`: the base image's Ray equals the pinned Ray,
the project is installed with the pinned versions, and the CMake workaround for
hanabi-learning-environment 0.0.4 is in force when it builds.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
import ray

ROOT = Path(__file__).resolve().parents[1]
WORKDIR = "/home/ray/trajedi-hanabi"


def instructions(text: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) pairs, comments dropped, continuation lines joined."""
    out, pending = [], ""
    for line in text.splitlines():
        stripped = line.strip()
        if not pending and (not stripped or stripped.startswith("#")):
            continue
        if stripped.startswith("#"):
            continue  # a comment inside a continued instruction
        if stripped.endswith("\\"):
            pending += stripped[:-1] + " "
            continue
        full = (pending + stripped).strip()
        pending = ""
        word, _, rest = full.partition(" ")
        out.append((word.upper(), rest.strip()))
    return out


def pinned(name: str) -> str:
    """The ``name==X`` pin in constraints.txt."""
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        m = re.fullmatch(rf"\s*{re.escape(name)}==(\S+)\s*(#.*)?", line)
        if m:
            return m.group(1)
    raise AssertionError(f"constraints.txt pins no {name}")


def check_dockerfile(text: str, ray_version: str, min_python: tuple[int, int]) -> None:
    """Raise AssertionError naming the first requirement `text` misses."""
    ins = instructions(text)
    args: dict[str, str] = {}
    froms = []
    for word, rest in ins:
        if word == "ARG" and "=" in rest:
            key, _, value = rest.partition("=")
            args.setdefault(key.strip(), value.strip().strip('"'))
        if word == "FROM":
            froms.append(re.sub(r"\$\{(\w+)\}|\$(\w+)", lambda m: args[m.group(1) or m.group(2)],
                                rest.split()[0]))
    assert len(froms) == 1, f"expected one FROM, got {froms}"
    m = re.fullmatch(r"rayproject/ray:(\d+\.\d+\.\d+)-py(\d)(\d+)-(cpu|gpu|cu\d+)", froms[0])
    assert m, f"FROM {froms[0]}: expected rayproject/ray:<ray version>-py<XY>-<cpu|gpu|cuXXX>"
    assert m.group(1) == ray_version, \
        f"FROM {froms[0]}: Ray {m.group(1)} in the image, {ray_version} pinned"
    py = (int(m.group(2)), int(m.group(3)))
    assert py >= min_python, f"FROM {froms[0]}: Python {py} < requires-python {min_python}"

    def index(pred, what):
        for i, (word, rest) in enumerate(ins):
            if pred(word, rest):
                return i
        raise AssertionError(f"the Dockerfile has no {what}")

    def pip_installs_project(word, rest):
        if word != "RUN":
            return False
        lexer = shlex.shlex(rest, posix=True, punctuation_chars=True)
        lexer.whitespace_split = True
        commands: list[list[str]] = [[]]
        for tok in lexer:  # split on && ; | outside quotes
            if tok in ("&&", ";", "||", "|"):
                commands.append([])
            else:
                commands[-1].append(tok)
        for tokens in commands:
            if "pip" in tokens and "install" in tokens:
                pos = [t for t in tokens[tokens.index("install") + 1:] if not t.startswith("-")]
                if "." in pos and "-c" in tokens and \
                        tokens[tokens.index("-c") + 1] == "constraints.txt":
                    return True
        return False

    install = index(pip_installs_project, "RUN pip install -c constraints.txt .")
    env = index(lambda w, r: w == "ENV" and re.search(r"CMAKE_POLICY_VERSION_MINIMUM[= ]3\.5\b", r),
                "ENV CMAKE_POLICY_VERSION_MINIMUM=3.5")
    assert env < install, "CMAKE_POLICY_VERSION_MINIMUM is set only after the project installs"
    tools = index(lambda w, r: w == "RUN" and "cmake" in r.split(), "RUN installing cmake")
    assert tools < install, "cmake is installed only after the project installs"
    workdir = index(lambda w, r: w == "WORKDIR" and r == WORKDIR, f"WORKDIR {WORKDIR}")
    copy = index(lambda w, r: w == "COPY" and r.split()[-2:] == [".", "."],
                 "COPY . . (the build context into WORKDIR)")
    assert workdir < copy < install, "WORKDIR, then COPY . ., then the install, in that order"


def test_dockerfile_matches_the_pinned_ray_and_installs_the_project():
    assert ray.__version__ == pinned("ray"), "the venv's Ray differs from constraints.txt"
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert f'"ray[default]=={ray.__version__}"' in pyproject
    req = re.search(r'requires-python\s*=\s*">=(\d+)\.(\d+)"', pyproject)
    check_dockerfile((ROOT / "Dockerfile").read_text(), ray.__version__,
                     (int(req.group(1)), int(req.group(2))))


def test_dockerfile_gpu_instructions_use_the_same_ray_version():
    text = (ROOT / "Dockerfile").read_text()
    gpu = re.findall(r"rayproject/ray:(\S+)-py\d+-gpu", text)
    assert gpu and set(gpu) == {ray.__version__}, gpu


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace("rayproject/ray:2.61.0-py311-cpu", "rayproject/ray:2.60.0-py311-cpu"),
     "Ray 2.60.0 in the image"),
    (lambda t: t.replace("rayproject/ray:2.61.0-py311-cpu", "rayproject/ray:2.61.0-py39-cpu"),
     "requires-python"),
    (lambda t: t.replace("ENV CMAKE_POLICY_VERSION_MINIMUM=3.5", ""), "CMAKE_POLICY_VERSION_MINIMUM"),
    (lambda t: t.replace("pip install -c constraints.txt .", "pip install ."), "constraints.txt"),
    (lambda t: t.replace("WORKDIR /home/ray/trajedi-hanabi", "WORKDIR /tmp"), "WORKDIR"),
    (lambda t: t.replace("build-essential cmake", "build-essential"), "cmake"),
])
def test_the_check_rejects_a_broken_dockerfile(edit, message):
    text = (ROOT / "Dockerfile").read_text()
    broken = edit(text)
    assert broken != text, "the edit no longer applies: update this test with the Dockerfile"
    with pytest.raises(AssertionError, match=message):
        check_dockerfile(broken, ray.__version__, (3, 10))


def test_dockerignore_keeps_sources_and_drops_the_venv():
    lines = {ln.strip().rstrip("/") for ln in (ROOT / ".dockerignore").read_text().splitlines()
             if ln.strip() and not ln.startswith("#")}
    assert ".venv" in lines
    pyproject = (ROOT / "pyproject.toml").read_text()
    packages = re.search(r"include = \[([^\]]*)\]", pyproject).group(1)
    needed = {p.strip(' "*') for p in packages.split(",")} | {"pyproject.toml", "constraints.txt",
                                                              "README.md"}
    assert not needed & lines, f"the build context would lack {needed & lines}"
