"""Recipes: a config file (`configs/*.py`, optionally `file.py:variant`) and `--config.<key>=<value>`
overrides into one locked ConfigDict, through ml_collections' config flags. Used by train.py, the
benchmarks and the store prebuild."""
from __future__ import annotations

import difflib
import importlib.util
import inspect
import os
import re
import sys

from absl import flags
from ml_collections import ConfigDict, config_flags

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


CONFIG_ITEM = re.compile(r"--config(=|\.|$)")


def parse_with_config(parser, argv: list[str], default: str = DEFAULT_CONFIG) -> tuple:
    """argv -> (the script's own flags parsed by `parser`, the locked config, the overrides
    {key: value}, whether --config was given). `--config=FILE[:variant]` (or `--config FILE`) and
    `--config.<key>=<value>` go to ml_collections' config flag (`config_flags.DEFINE_config_file`,
    lock_config=True): it loads the file, parses each value by the type of its field, applies it
    and locks the config. The rest goes to `parser`. Errors are one line naming the file or key:
    `load_config_file` checks the file first, and an unknown key names the closest one."""
    ours, rest, keys, spec = [], [], [], None
    items = iter(argv)
    for item in items:
        if item == "--config":
            item = f"--config={next(items, '')}"
        if not CONFIG_ITEM.match(item):
            rest.append(item)
        elif item.startswith("--config="):
            ours.append(item)
            spec = item.split("=", 1)[1]
        elif "=" in item:
            ours.append(item)
            keys.append(item[len("--config."):].split("=", 1)[0])
        else:
            raise ValueError(f"{item}: expected --config.<key>=<value>")
    args = parser.parse_args(rest)
    valid = flat_keys(load_config_file(spec or default))
    for key in keys:
        if key not in valid:
            close = difflib.get_close_matches(key, valid, n=1, cutoff=0.0)
            raise ValueError(f"unknown config key {key!r}" + (f"; did you mean {close[0]!r}?" if close else ""))
    values = flags.FlagValues()
    argv = [parser.prog, *ours]
    config_flags.DEFINE_config_file("config", default, flag_values=values, lock_config=True, sys_argv=argv)
    try:
        values(argv)
    except flags.Error as err:  # a value that does not parse as its field's type
        raise ValueError(str(err).splitlines()[0]) from None
    return args, values.config, dict(config_flags.get_override_values(values["config"])), spec is not None
