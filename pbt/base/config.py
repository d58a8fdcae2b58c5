"""Typed configuration: one dataclass per component, YAML supplies values only.

Every component of the project declares its settings as a dataclass whose
fields carry a docstring each (the string literal right under the field).
`from_dict` builds such a dataclass from plain data (parsed YAML, a CLI
override, a checkpoint's stored config) and is strict on purpose:

- a key the dataclass does not declare is an error naming the full dotted key
  (``learner.lr_rate: unknown key; known keys: ...``), so a typo can never be
  silently ignored and leave a default in force;
- a value of the wrong type is an error naming the key, the expected type and
  the value (``env.colors: expected int, got 'five'``); ``true`` is not an
  int and ``1`` is not a bool;
- every float must be finite: NaN, +-inf and literals that overflow (``1e400``) are
  errors here, the one place every config float passes, so no range check has to
  think about NaN (which fails no comparison);
- YAML is read with `StrictLoader`: a key given twice in one mapping is an error
  naming the dotted key and both lines (plain YAML keeps the last silently);
- range checks live in each dataclass's ``__post_init__`` and raise
  `ConfigError` with the field name; `from_dict` prefixes the path.

Usage::

    cfg = load_config(PoolConfig, "configs/local.yaml", overrides=["learner.lr=1e-4"])
    print(describe(PoolConfig))   # every field with its type, default and doc
    diff = config_diff(to_dict(cfg_a), to_dict(cfg_b))   # ["learner.lr", ...]
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import math
import reprlib
import textwrap
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin

import yaml

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value or key is wrong. The message names the key."""

    def __init__(self, message: str, key: str | None = None):
        self.key = key
        self.bare_message = message
        super().__init__(f"{key}: {message}" if key else message)

    def with_prefix(self, prefix: str) -> ConfigError:
        key = f"{prefix}.{self.key}" if self.key else prefix
        return ConfigError(self.bare_message, key=key)


class _NotFiniteError(ConfigError):
    """A float field got NaN or +-inf (also "1e400", which parses as inf)."""


_SHORT = reprlib.Repr()
_SHORT.maxstring = _SHORT.maxother = 80
_SHORT.maxlevel, _SHORT.maxlist, _SHORT.maxdict, _SHORT.maxlong = 3, 8, 8, 40


def first_line(err: BaseException, limit: int = 200) -> str:
    """The first line of an exception's message (cut to `limit` characters), or its type's name
    when it says nothing: what a one-line error quotes of an error it wraps."""
    text = str(err).strip()
    return text.splitlines()[0][:limit] if text else type(err).__name__


def _show(value: Any) -> str:
    """`repr(value)` cut short: an error message stays one short line whatever a value holds."""
    text = _SHORT.repr(value)
    return text if len(text) <= 160 else text[:157] + "..."


def check(condition: bool, key: str, message: str) -> None:
    """Raise `ConfigError(message, key)` unless `condition` holds.

    Meant for ``__post_init__`` range checks: ``check(0 <= self.gamma <= 1,
    "gamma", f"must be in [0, 1], got {self.gamma}")``.
    """
    if not condition:
        raise ConfigError(message, key=key)


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if origin in (Union, types.UnionType):
        return " or ".join(_type_name(a) for a in get_args(tp))
    if origin is not None:
        args = ", ".join(_type_name(a) for a in get_args(tp))
        return f"{getattr(origin, '__name__', str(origin))}[{args}]"
    if tp is type(None):
        return "null"
    return getattr(tp, "__name__", str(tp))


def _convert_union(value: Any, tp: Any, key: str) -> Any:
    args = get_args(tp)
    if value is None:
        if type(None) in args:
            return None
        raise ConfigError(f"expected {_type_name(tp)}, got null", key)
    for arg in args:
        if arg is type(None):
            continue
        try:
            return _convert(value, arg, key)
        except _NotFiniteError:
            raise  # a float arm that got NaN / inf says so, not "expected float or null"
        except ConfigError:
            pass
    raise ConfigError(f"expected {_type_name(tp)}, got {_show(value)}", key)


def _convert_sequence(value: Any, tp: Any, key: str) -> Any:
    origin = get_origin(tp)
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"expected {_type_name(tp)}, got {_show(value)}", key)
    args = get_args(tp)
    if origin is tuple and args and args[-1] is not Ellipsis:
        if len(args) != len(value):
            raise ConfigError(f"expected {len(args)} items, got {len(value)}", key)
        items = [_convert(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True))]
    else:
        item_tp = args[0] if args else Any
        items = [_convert(v, item_tp, f"{key}[{i}]") for i, v in enumerate(value)]
    return tuple(items) if origin is tuple else items


def _convert_scalar(value: Any, tp: Any, key: str) -> Any:
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"expected bool (true/false), got {_show(value)}", key)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"expected int, got {_show(value)}", key)
        if not -(2**63) <= value < 2**63:  # no field counts beyond 64 bits (numpy, torch do not)
            raise ConfigError(f"must fit in 64 bits, got {_show(value)}", key)
        return value
    if tp is float:
        number: float | None = None
        if not isinstance(value, bool) and isinstance(value, (int, float)):
            try:
                number = float(value)
            except OverflowError:  # an int beyond the float range
                number = math.inf
        elif isinstance(value, str):
            # YAML reads "1e-4" (no dot) as a string: accept it when it parses.
            try:
                number = float(value)
            except ValueError:
                pass
        if number is None:
            raise ConfigError(f"expected float, got {_show(value)}", key)
        # The one place every config float passes: no field means anything by NaN or inf
        # (NaN fails every range check silently; 1e400 parses as inf).
        if not math.isfinite(number):
            raise _NotFiniteError(f"must be a finite number, got {_show(value)}", key)
        return number
    if isinstance(tp, type) and not isinstance(value, tp):
        raise ConfigError(f"expected {_type_name(tp)}, got {_show(value)}", key)
    return value


def _convert(value: Any, tp: Any, key: str) -> Any:
    """Check `value` against the annotation `tp`, converting where lossless."""
    origin = get_origin(tp)
    if tp is Any:
        return value
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"expected a mapping for {tp.__name__}, got {_show(value)}", key)
        return from_dict(tp, value, _prefix=key)
    if origin is Literal:
        # YAML reads an unquoted `off` / `on` as false / true: take them as the option's name
        # when the choices are strings that include it (e.g. `guard: {mode: off}`).
        if isinstance(value, bool) and ("on" if value else "off") in get_args(tp):
            value = "on" if value else "off"
        if not any(value == a and type(value) is type(a) for a in get_args(tp)):
            raise ConfigError(f"expected {_type_name(tp)}, got {_show(value)}", key)
        return value
    if origin in (Union, types.UnionType):
        return _convert_union(value, tp, key)
    if origin in (list, tuple):
        return _convert_sequence(value, tp, key)
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"expected a mapping, got {_show(value)}", key)
        ktp, vtp = get_args(tp) or (Any, Any)
        return {_convert(k, ktp, key): _convert(v, vtp, f"{key}.{k}") for k, v in value.items()}
    return _convert_scalar(value, tp, key)


def from_dict(cls: type[T], data: dict[str, Any] | None, _prefix: str = "") -> T:
    """Build dataclass `cls` from `data`, strictly (see module docstring)."""
    if not (dataclasses.is_dataclass(cls) and isinstance(cls, type)):
        raise TypeError(f"{cls!r} is not a dataclass type")
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ConfigError(f"expected a mapping for {cls.__name__}, got {_show(data)}", _prefix or None)
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    kwargs = {}
    for key, value in data.items():
        full = f"{_prefix}.{key}" if _prefix else str(key)
        if key not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(f"unknown key for {cls.__name__}; known keys: {known}", full)
        kwargs[key] = _convert(value, hints[key], full)
    try:
        return cls(**kwargs)
    except ConfigError as err:
        raise (err.with_prefix(_prefix) if _prefix else err) from None


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain-data view of a config dataclass (tuples become lists, YAML-safe)."""

    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(cfg)


def _set_dotted(data: dict[str, Any], dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    node = data
    for part in parts[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError("cannot set a sub-key of a non-mapping value", dotted)
    node[parts[-1]] = value


MAX_YAML_DEPTH = 64
"""Deepest nesting of collections a YAML document may have (a config nests 3-4 deep). The
composer recurses once per level: ~3000 levels would end in a RecursionError."""
MAX_YAML_VALUES = 100_000
"""Most values a YAML document may hold once its aliases are expanded (a config holds a few
hundred). Nine levels of nine aliases each (a "billion laughs") hold 10^9: anything that
walks the data (a check, an error message, `to_dict`) would run for minutes and exhaust
memory."""


class StrictLoader(yaml.SafeLoader):
    """PyYAML's safe loader that refuses a key given twice in one mapping, and documents
    nested deeper than `MAX_YAML_DEPTH` or holding more than `MAX_YAML_VALUES` values with
    aliases expanded (or an alias inside the collection it names).

    Plain YAML keeps the last of two equal keys, so a second ``lr:`` further down a file
    would silently win. Before constructing a document this walks its node graph once
    (aliases visited once, so a recursive or exponential alias structure costs linear
    work) and raises `ConfigError` naming the dotted key and both lines. Depth is bounded
    while composing, before the composer's recursion can overflow.
    """

    def compose_node(self, parent: Any, index: Any) -> Any:
        depth = getattr(self, "_depth", 0) + 1
        if depth > MAX_YAML_DEPTH:
            mark = self.peek_event().start_mark
            raise ConfigError(f"nested more than {MAX_YAML_DEPTH} levels deep (at line "
                              f"{mark.line + 1}, column {mark.column + 1}); a config is not")
        self._depth = depth
        try:
            return super().compose_node(parent, index)
        finally:
            self._depth = depth - 1

    def construct_document(self, node: yaml.Node) -> Any:
        _refuse_duplicate_keys(node)
        _refuse_alias_bombs(node)
        return super().construct_document(node)


def _refuse_alias_bombs(root: yaml.Node) -> None:
    """ConfigError when the document, aliases expanded, holds more than MAX_YAML_VALUES values,
    or an alias sits inside the collection it refers to (a value that contains itself).

    Expanded sizes are counted bottom-up over the node graph, each node once (an iterative
    depth-first walk: linear in the document's text however its aliases multiply)."""
    size: dict[int, int] = {}
    on_path: set[int] = set()
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    while stack:
        node, children_done = stack.pop()
        key = id(node)
        if isinstance(node, yaml.SequenceNode):
            children = list(node.value)
        elif isinstance(node, yaml.MappingNode):
            children = [n for pair in node.value for n in pair]
        else:
            size[key] = 1
            continue
        if children_done:
            on_path.discard(key)
            size[key] = total = 1 + sum(size[id(c)] for c in children)
            if total > MAX_YAML_VALUES:
                mark = node.start_mark
                raise ConfigError(f"the YAML holds more than {MAX_YAML_VALUES} values once its "
                                  f"aliases are expanded (the collection at line {mark.line + 1} "
                                  "alone); a config holds a few hundred")
            continue
        if key in size:
            continue
        if key in on_path:
            mark = node.start_mark
            raise ConfigError(f"an alias refers to the collection it is inside (line "
                              f"{mark.line + 1}); a config value cannot contain itself")
        on_path.add(key)
        stack.append((node, True))
        for child in children:
            if id(child) in on_path:
                mark = child.start_mark
                raise ConfigError(f"an alias refers to the collection it is inside (line "
                                  f"{mark.line + 1}); a config value cannot contain itself")
            if id(child) not in size:
                stack.append((child, False))


_MERGE_TAG = "tag:yaml.org,2002:merge"


def _refuse_duplicate_keys(root: yaml.Node) -> None:
    seen_nodes: set[int] = set()
    stack: list[tuple[yaml.Node, str]] = [(root, "")]
    while stack:
        node, path = stack.pop()
        if id(node) in seen_nodes:
            continue
        seen_nodes.add(id(node))
        if isinstance(node, yaml.SequenceNode):
            stack.extend((child, f"{path}[{i}]") for i, child in enumerate(node.value))
        elif isinstance(node, yaml.MappingNode):
            first_line: dict[tuple[str, str], int] = {}
            for key_node, value_node in node.value:
                if isinstance(key_node, yaml.ScalarNode) and key_node.tag != _MERGE_TAG:
                    name = (key_node.tag, key_node.value)
                    dotted = f"{path}.{key_node.value}" if path else str(key_node.value)
                    line = key_node.start_mark.line + 1
                    if name in first_line:
                        raise ConfigError(f"duplicate key at line {line} (first given at line "
                                          f"{first_line[name]}); a key may appear once", dotted)
                    first_line[name] = line
                    stack.append((value_node, dotted))
                else:
                    stack.append((value_node, path))


def _yaml_problem(err: yaml.YAMLError) -> str:
    """One line for a YAML error: what is wrong and where (PyYAML's text spans lines)."""
    if isinstance(err, yaml.MarkedYAMLError) and err.problem:
        mark = err.problem_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        context = ""
        if err.context:
            cm = err.context_mark
            started = f" started at line {cm.line + 1}, column {cm.column + 1}" if cm is not None else ""
            context = f" ({err.context}{started})"
        return f"{err.problem}{where}{context}"
    return " ".join(str(err).split())


def parse_yaml(text: str) -> Any:
    """`text` parsed with `StrictLoader`; ConfigError (one line) for invalid YAML."""
    try:
        return yaml.load(text, Loader=StrictLoader)  # noqa: S506 (a SafeLoader subclass)
    except yaml.YAMLError as err:
        raise ConfigError(f"not valid YAML: {_yaml_problem(err)}") from None


def apply_overrides(data: dict[str, Any], overrides: list[str] | None) -> dict[str, Any]:
    """Apply ``key.sub=value`` strings (value parsed as YAML) to plain data."""
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form key=value")
        key, raw = item.split("=", 1)
        key = key.strip()
        if not key or any(not part for part in key.split(".")):
            raise ConfigError(f"override {item!r} names no key; give KEY=VALUE, e.g. "
                              "learner.lr=1e-4")
        try:
            value = parse_yaml(raw)
        except ConfigError as err:
            raise (err.with_prefix(key) if err.key else ConfigError(err.bare_message, key)) from None
        _set_dotted(data, key, value)
    return data


MAX_CONFIG_BYTES = 16 * 2**20
"""Largest config file read (configs are a few kB; a bigger file is not a config)."""


def load_yaml(path: str | Path) -> dict[str, Any]:
    """A YAML config file's top-level mapping ({} for an empty file).

    Every way the file can be unusable is one ConfigError line starting with the path:
    missing, not a regular file (a directory, a device), unreadable, too big, not UTF-8,
    not valid YAML, a key given twice, a top level that is not a mapping.
    """
    path = Path(path)
    try:
        if not path.exists():
            raise ConfigError(f"{path}: file not found")
        if path.is_dir():
            raise ConfigError(f"{path}: is a directory, not a YAML file")
        if not path.is_file():
            raise ConfigError(f"{path}: not a regular file")
        size = path.stat().st_size
        if size > MAX_CONFIG_BYTES:
            raise ConfigError(f"{path}: {size} bytes, more than a config file has "
                              f"(limit {MAX_CONFIG_BYTES} bytes)")
        raw = path.read_bytes()
    except OSError as err:
        raise ConfigError(f"{path}: cannot read: {err.strerror or err}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not UTF-8 text (byte 0x{raw[err.start]:02x} at offset "
                          f"{err.start})") from None
    try:
        data = parse_yaml(text)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping of config keys, got "
                          f"{type(data).__name__}")
    return data


def load_config(cls: type[T], source: str | Path | dict[str, Any] | None,
                overrides: list[str] | None = None) -> T:
    """Load `cls` from a YAML path (or a dict), then apply CLI overrides."""
    if source is None:
        data: dict[str, Any] = {}
    elif isinstance(source, dict):
        data = dict(source)
    else:
        data = load_yaml(source)
    try:
        return from_dict(cls, apply_overrides(data, overrides))
    except ConfigError as err:
        where = f" (in {source})" if isinstance(source, (str, Path)) else ""
        raise ConfigError(err.bare_message + where, err.key) from None


def config_diff(a: Any, b: Any, _prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two plain-data configs."""
    if isinstance(a, dict) and isinstance(b, dict):
        out: list[str] = []
        for key in sorted(set(a) | set(b), key=str):
            full = f"{_prefix}.{key}" if _prefix else str(key)
            if key not in a or key not in b:
                out.append(full)
            else:
                out.extend(config_diff(a[key], b[key], full))
        return out
    return [] if a == b else [_prefix or "<root>"]


def field_docs(cls: type) -> dict[str, str]:
    """The docstring written under each field of dataclass `cls`."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError):
            continue
        body = tree.body[0].body  # type: ignore[attr-defined]
        for node, nxt in zip(body, body[1:], strict=False):
            if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                    and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                    and isinstance(nxt.value.value, str)):
                docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def describe(cls: type, _prefix: str = "") -> str:
    """Human-readable list of every field: dotted key, type, default, doc."""
    lines = []
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    for f in dataclasses.fields(cls):
        key = f"{_prefix}{f.name}"
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp) and isinstance(tp, type):
            lines.append(f"{key}:  ({tp.__name__}) {docs.get(f.name, '')}".rstrip())
            lines.append(describe(tp, key + "."))
            continue
        if f.default is not dataclasses.MISSING:
            default = repr(f.default)
        elif f.default_factory is not dataclasses.MISSING:
            default = repr(f.default_factory())
        else:
            default = "required"
        lines.append(f"{key}: {_type_name(tp)} = {default}  -- {docs.get(f.name, '')}".rstrip(" -"))
    return "\n".join(lines)
