"""Variant strings of config files (`configs/x.py:tiny,segment=2`), typed config sections with their checks,
config files and `section.key=value` overrides as the CLIs take them. Imports no JAX: config files are loaded
before train.py sets the GPU XLA flags.

Errors about what a user typed (a variant, a field, an override) are `ConfigError`s: the CLIs print them as
one `prog: error: ...` line (`cli_error`) and exit with status 2; anything else keeps its traceback.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib.util
import json
import math
import os
import sys
import types
import typing
from collections.abc import Mapping

from dynin_jax.io.names import closest_name, did_you_mean


class ConfigError(ValueError):
    """A bad config value, variant, override or flag, named with what was expected (one line at a CLI)."""


def error_line(prog: str, message) -> str:
    """`prog: error: message` on one line (argparse's form)."""
    return f"{prog}: error: " + " ".join(str(message).split())


def cli_error(prog: str, message) -> typing.NoReturn:
    """Print `error_line(prog, message)` on stderr and exit with status 2 (argparse's convention)."""
    print(error_line(prog, message), file=sys.stderr)
    raise SystemExit(2)


# ---- variants ------------------------------------------------------------------------------------
def parse_variants(arg: str, known) -> dict:
    """'tiny,segment=2' -> {'tiny': True, 'segment': '2'}. `known`: the variant names, or {name: type} with
    type bool (a name without a value), int, float or str (values cast, a bad one is a ConfigError naming it).
    Unknown names are a ConfigError with the closest known name."""
    out = {}
    for part in filter(None, (arg or "").split(",")):
        key, _, value = part.partition("=")
        out[key.strip()] = value.strip() if value else True
    unknown = [k for k in out if k not in known]
    if unknown:
        raise ConfigError(f"unknown config variant {unknown[0]!r}{did_you_mean(unknown[0], known)} "
                          f"(known: {', '.join(sorted(known))})")
    if isinstance(known, Mapping):
        for k, v in out.items():
            out[k] = _cast_variant(k, v, known[k])
    return out


def _cast_variant(key, value, kind):
    if kind is bool:
        if value is not True:
            raise ConfigError(f"config variant {key!r} takes no value (got {key}={value})")
        return True
    if value is True:
        raise ConfigError(f"config variant {key!r} needs a value: {key}=VALUE")
    try:
        return kind(value)
    except ValueError:
        raise ConfigError(f"config variant {key}={value!r} must be {_TYPE_WORDS.get(kind, kind.__name__)}") from None


# ---- typed sections ------------------------------------------------------------------------------
_TYPE_WORDS = {bool: "a bool (true/false)", int: "an int", float: "a number", str: "a string",
               tuple: "a list", list: "a list", dict: "a mapping"}


def check_type(path: str, value, tp) -> None:
    """ConfigError unless `value` fits annotation `tp` (bool, int, float, str, X | None, tuple[X, ...],
    Mapping[K, V]; other annotations are not checked). ints pass as floats, bools never pass as numbers."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1:
            check_type(path, value, rest[0])
        return
    base = origin or tp
    if base is bool:
        ok = isinstance(value, bool)
    elif base is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif base is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    elif base is str:
        ok = isinstance(value, str)
    elif base in (tuple, list):
        ok = isinstance(value, (list, tuple))
        if ok and len(args) == 2 and args[1] is Ellipsis:
            for i, v in enumerate(value):
                check_type(f"{path}[{i}]", v, args[0])
    elif base in (dict, Mapping, typing.Mapping):
        ok = isinstance(value, Mapping)
        if ok and len(args) == 2:
            for k, v in value.items():
                check_type(f"{path}[{k!r}]", v, args[1])
    else:
        return
    if not ok:
        word = _TYPE_WORDS.get(base, getattr(base, "__name__", str(base)))
        raise ConfigError(f"{path}={value!r} must be {word}, got {type(value).__name__}")


def check_range(path: str, value, rule: str) -> None:
    """ConfigError unless `value` is finite and meets `rule`: '> 0', '>= 1', '<= 1', or an interval '[0, 1)',
    '(0, 1]'."""
    rule = rule.strip()
    v = float(value)
    if rule[0] in "[(":
        lo, hi = (float(x) for x in rule[1:-1].split(","))
        ok = (v >= lo if rule[0] == "[" else v > lo) and (v <= hi if rule[-1] == "]" else v < hi)
        want = f"in {rule}"
    else:
        op, num = rule.split()
        x = float(num)
        ok = {">": v > x, ">=": v >= x, "<": v < x, "<=": v <= x}[op]
        want = rule
    if not ok or not math.isfinite(v):
        raise ConfigError(f"{path}={value!r} must be {want}")


def check_ranges(section: str, obj, rules: Mapping[str, str]) -> None:
    """check_range for each `field: rule` of a (dataclass) section object."""
    for field, rule in rules.items():
        check_range(f"{section}.{field}", getattr(obj, field), rule)


def check_choice(path: str, value, options) -> None:
    """ConfigError naming `path`, the options and the closest one unless `value` is one of them."""
    if value not in options:
        names = [repr(o) for o in options]
        expected = names[0] if len(names) == 1 else f"{', '.join(names[:-1])} or {names[-1]}"
        raise ConfigError(f"{path}={value!r}; expected {expected}{did_you_mean(value, options)}")


def config_section(name: str, cls, values, what: str = "config"):
    """Typed section `cls(**values)` of a nested config dict. Unknown keys fail with a did-you-mean hint
    (`{what}` names the config kind in the message), every value is checked against its field's annotation
    (`check_type`), required fields must be there; lists become tuples and mappings dicts, so the frozen
    dataclasses stay hashable."""
    if not isinstance(values, Mapping):
        raise ConfigError(f"{what} section {name!r} must be a mapping of its fields, got {values!r}")
    fields = [f.name for f in dataclasses.fields(cls)]
    unknown = [k for k in values if k not in fields]
    if unknown:
        hints = []
        for k in unknown:
            close = closest_name(k, fields)
            hints.append(f"{name}.{k}" + (f" (did you mean {name}.{close}?)" if close else ""))
        raise ConfigError(f"unknown {what} keys: {', '.join(hints)}")
    missing = [f.name for f in dataclasses.fields(cls) if f.name not in values
               and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if missing:
        raise ConfigError(f"{what} section {name!r} needs {', '.join(f'{name}.{m}' for m in missing)}")
    hints = typing.get_type_hints(cls)
    for k, v in values.items():
        check_type(f"{name}.{k}", v, hints.get(k))
    kw = {k: (tuple(v) if isinstance(v, list) else dict(v) if isinstance(v, Mapping) else v)
          for k, v in values.items()}
    return cls(**kw)


# ---- config files and overrides ----------------------------------------------------------------------
def load_config_file(spec: str, flag: str = "--config") -> dict:
    """'configs/x.py:tiny,segment=2' -> `get_config('tiny,segment=2')` as a plain dict. A missing file and a
    ValueError of get_config (an unknown or bad variant) are ConfigErrors naming `flag`."""
    path, _, variant = str(spec).partition(":")
    if not os.path.isfile(path):
        raise ConfigError(f"{flag} {spec}: no such config file {path!r}")
    mod_spec = importlib.util.spec_from_file_location(f"_config_{abs(hash(os.path.abspath(path)))}", path)
    mod = importlib.util.module_from_spec(mod_spec)
    mod_spec.loader.exec_module(mod)
    if not callable(getattr(mod, "get_config", None)):
        raise ConfigError(f"{flag} {spec}: {path} defines no get_config(arg)")
    try:
        cfg = mod.get_config(variant)
    except ValueError as e:
        raise ConfigError(f"{flag} {spec}: {e}") from e
    return plain(cfg.to_dict() if hasattr(cfg, "to_dict") else dict(cfg))


def set_override(cfg: dict, key: str, text: str, flag: str) -> None:
    """cfg[a][b][c] = text parsed as the type of the value there (`key` 'a.b.c', a list entry by its index;
    `flag` names the override in errors). Unknown keys are a ConfigError with the closest name; bools take
    true/false/1/0, ints and floats their literals, lists JSON/Python lists or 'x,y', mappings JSON objects;
    an empty (None) value takes JSON or the text."""
    parts = key.split(".")
    if not key or not all(parts):
        raise ConfigError(f"{flag}: expected KEY=VALUE with a dotted KEY like optim.peak_lr")
    node = cfg
    for i, p in enumerate(parts):
        where = ".".join(parts[:i])
        if isinstance(node, list):  # a list entry by index: evaluate.settings.0.decode=bl7
            if not (p.isdigit() and int(p) < len(node)):
                raise ConfigError(f"{flag}: {where} is a list of {len(node)}; {p!r} is not an index of it")
            p = int(p)
        elif not isinstance(node, dict):
            raise ConfigError(f"{flag}: {where} is a value, not a config section")
        elif p not in node:
            close = closest_name(p, node)
            hint = f" (did you mean {'.'.join(parts[:i] + [close])!r}?)" if close else ""
            raise ConfigError(f"{flag}: unknown key {'.'.join(parts[:i + 1])!r}{hint}")
        if i == len(parts) - 1:
            node[p] = parse_value(key, text, node[p], flag)
        else:
            node = node[p]


def parse_value(key: str, text: str, current, flag: str):
    """`text` as the type of `current` (see set_override)."""
    def bad(what):
        return ConfigError(f"{flag}: {key} must be {what}, got {text!r}")
    if isinstance(current, bool):
        low = text.strip().lower()
        if low in ("true", "1", "yes", "on"):
            return True
        if low in ("false", "0", "no", "off"):
            return False
        raise bad("a bool (true/false)")
    if isinstance(current, int):
        try:
            return int(text)
        except ValueError:
            raise bad("an int") from None
    if isinstance(current, float):
        try:
            return float(text)
        except ValueError:
            raise bad("a number") from None
    if isinstance(current, str):
        return text
    literal = _literal(text)
    if isinstance(current, (list, tuple)):
        if not isinstance(literal, (list, tuple)):
            literal = [_literal(t.strip()) for t in text.split(",") if t.strip()]
        return type(current)(literal)
    if isinstance(current, dict):
        if not isinstance(literal, dict):
            raise bad(f"a JSON object like {{\"a\": 1}} (or set one key: {key}.KEY=VALUE)")
        return literal
    return literal


def _literal(text: str):
    """JSON, else a Python literal, else the text itself."""
    try:
        return json.loads(text)
    except ValueError:
        pass
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def plain(x):
    """Mappings -> dicts with str keys, lists/tuples -> lists, recursively (JSON/ml_collections-safe)."""
    if isinstance(x, Mapping):
        return {str(k): plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    return x
