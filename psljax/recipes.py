"""Recipes: a config file (`configs/*.py`, optionally `file.py:variant`) and `--config.<key>=<value>`
overrides into one ConfigDict, the way ml_collections' config flags read them. Used by train.py,
the benchmarks and the GPU scripts."""
from __future__ import annotations

import ast
import difflib
import importlib.util
import inspect
import os
import sys

from ml_collections import ConfigDict

DEFAULT_CONFIG = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs", "default.py")


def load_config_file(spec: str) -> ConfigDict:
    """'path.py' or 'path.py:variant' -> get_config() or get_config(variant) of that file;
    ValueError naming the file when it has no get_config or does not take (or needs) a variant."""
    path, _, arg = spec.partition(":")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"--config={spec}: no such file {path!r}")
    root = os.path.dirname(os.path.abspath(__file__))
    if root not in sys.path:
        sys.path.insert(0, root)
    mod_spec = importlib.util.spec_from_file_location(f"_config_{os.path.basename(path)[:-3]}", path)
    module = importlib.util.module_from_spec(mod_spec)
    try:
        mod_spec.loader.exec_module(module)
    except SyntaxError as err:
        raise ValueError(f"--config={spec}: {path} line {err.lineno}: {err.msg}") from None
    get_config = getattr(module, "get_config", None)
    if not callable(get_config):
        raise ValueError(f"--config={spec}: {path} defines no get_config() (a recipe returns its ConfigDict from it)")
    params = inspect.signature(get_config).parameters.values()
    if arg and not params:
        raise ValueError(f"--config={spec}: {path} has no variants (its get_config takes no argument); "
                         f"drop ':{arg}'")
    if not arg and any(p.default is p.empty for p in params):
        raise ValueError(f"--config={spec}: get_config of {path} needs a variant: --config={path}:<variant>")
    try:
        config = get_config(arg) if arg else get_config()
    except TypeError as err:  # ml_collections refuses a value of the wrong type for a recipe field
        raise ValueError(f"--config={spec}: get_config() of {path} failed: {err}") from None
    if not isinstance(config, ConfigDict):
        raise ValueError(f"--config={spec}: get_config() of {path} returned a {type(config).__name__}, "
                         f"not an ml_collections ConfigDict")
    return config


def flat_keys(config: ConfigDict, prefix: str = "") -> list[str]:
    out = []
    for k, v in config.items():
        name = f"{prefix}{k}"
        out.extend(flat_keys(v, name + ".") if isinstance(v, ConfigDict) else [name])
    return out


def _parse_value(text: str, current, key: str):
    """Command-line text -> a value of the type of `current` (ml_collections override style)."""
    if isinstance(current, bool):
        if text.lower() in ("true", "1", "yes"):
            return True
        if text.lower() in ("false", "0", "no"):
            return False
        raise ValueError(f"--config.{key}={text}: expected true or false")
    if isinstance(current, str):
        return None if text == "None" else text  # e.g. clip.pretrained=None: random weights
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError) as err:
        if current is None:
            return text
        raise ValueError(f"--config.{key}={text}: not a {type(current).__name__} literal") from err
    if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if isinstance(current, (tuple, list)) and isinstance(value, (tuple, list)):
        value = tuple(value)
    if current is not None and not isinstance(value, type(current)):
        raise ValueError(f"--config.{key}={text}: expected a {type(current).__name__}, got {type(value).__name__}")
    return value


def parse_with_overrides(parser, argv: list[str]) -> tuple:
    """(parser's namespace of argv without the --config.<key>=<value> items, those items) for
    `apply_overrides`: the command lines of train.py, the benchmarks and the store prebuild."""
    overrides = [a for a in argv if a.startswith("--config.")]
    return parser.parse_args([a for a in argv if not a.startswith("--config.")]), overrides


def apply_overrides(config: ConfigDict, overrides: list[str]) -> ConfigDict:
    """Apply '--config.a.b=value' overrides; an unknown key is an error naming the closest one."""
    valid = flat_keys(config)
    for item in overrides:
        body = item[len("--config."):]
        key, sep, text = body.partition("=")
        if not sep:
            raise ValueError(f"{item}: expected --config.<key>=<value>")
        if key not in valid:
            close = difflib.get_close_matches(key, valid, n=1, cutoff=0.0)
            raise ValueError(f"unknown config key {key!r}" + (f"; did you mean {close[0]!r}?" if close else ""))
        *sections, field = key.split(".")
        node = config
        for s in sections:
            node = node[s]
        node[field] = _parse_value(text, node[field], key)
    return config
