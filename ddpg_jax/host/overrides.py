"""The one parser of `--set KEY=VALUE` and `--grid KEY=V1,V2,...` (train, sweep and the benchmarks).

A key names a field of the static `Config`, of the traced `HParams`, or (with `--model-based`) of
`MBConfig`; dashes may stand for underscores. A value is parsed as the field's type: bools as
1/0, true/false, yes/no, on/off; ints also as 1e5; hidden widths as `400,300` or `400x300` (in a
grid, values of a tuple key are separated by `;`). Errors are one line that names the flag and the
item the user typed. The top-level choices (`env`, `algo`, `preset`) have their own flags and are
refused here, so that a run is never labelled with one task or algorithm and trained on another.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Any

from ddpg_jax.config import CONFIG_KEYS, HPARAM_KEYS, MB_KEYS, Config, ConfigError, HParams, MBConfig

TOP_LEVEL = {"env": "--env", "algo": "--algo", "preset": "--preset"}
TUPLE_KEYS = ("actor_hidden", "critic_hidden")
SET_KEYS = tuple(k for k in CONFIG_KEYS if k not in TOP_LEVEL) + HPARAM_KEYS
"""Keys `--set` and `--grid` accept without `--model-based` (with it, `MB_KEYS` too)."""


def split_item(flag: str, item: str) -> tuple[str, str]:
    """`KEY=VALUE` -> (key with underscores, value text)."""
    if "=" not in item:
        raise ConfigError(f"{flag} expects KEY=VALUE, got {item!r}")
    key, value = item.split("=", 1)
    return key.strip().replace("-", "_"), value.strip()


def parse_value(flag: str, key: str, text: str, current: Any) -> Any:
    """`text` as a value of `current`'s type (bool, int, float, tuple of ints, str)."""
    try:
        if isinstance(current, bool):
            if text.lower() in ("1", "true", "yes", "on"):
                return True
            if text.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if isinstance(current, int):
            return int(float(text)) if float(text).is_integer() else int(text)
        if isinstance(current, float):
            return float(text)
        if isinstance(current, tuple):
            widths = tuple(int(v) for v in text.replace("x", ",").split(",") if v)
            if not widths:
                raise ValueError
            return widths
        return text
    except ValueError:
        kind = "widths like 400,300" if isinstance(current, tuple) else type(current).__name__
        raise ConfigError(f"{flag} {key}={text}: expected a value of type {kind}") from None


def _kind(flag: str, key: str, text: str, mb: MBConfig | None) -> str:
    """ "config", "hparams" or "mb": where `key` lives; a one-line error if nowhere it may be set."""
    if key in TOP_LEVEL:
        raise ConfigError(f"{flag} {key}={text}: choose the {key} with {TOP_LEVEL[key]}, not {flag}")
    if key in MB_KEYS or (key in HPARAM_KEYS and key.startswith("mb_")):
        if mb is None:
            raise ConfigError(f"{flag} {key}={text}: a model-based option; it needs --model-based")
        return "mb" if key in MB_KEYS else "hparams"
    if key in HPARAM_KEYS:
        return "hparams"
    if key in CONFIG_KEYS:
        return "config"
    allowed = sorted(SET_KEYS + (MB_KEYS if mb is not None else ()))
    raise ConfigError(f"{flag} {key}={text}: unknown key {key!r}; allowed: {', '.join(allowed)}")


def _current(kind: str, key: str, cfg: Config, mb: MBConfig | None) -> Any:
    return 0.0 if kind == "hparams" else getattr(cfg if kind == "config" else mb, key)


def apply_sets(
    cfg: Config, hp: HParams, mb: MBConfig | None, items: list[str], *, flag: str = "--set"
) -> tuple[Config, HParams, MBConfig | None]:
    """`--set` items applied to the static config, the traced hyperparameters and (when not None,
    i.e. with `--model-based`) the model-based options."""
    updates: dict[str, dict[str, Any]] = {"config": {}, "hparams": {}, "mb": {}}
    for item in items:
        key, text = split_item(flag, item)
        kind = _kind(flag, key, text, mb)
        updates[kind][key] = parse_value(flag, key, text, _current(kind, key, cfg, mb))
    cfg = dataclasses.replace(cfg, **updates["config"])
    if mb is not None:
        mb = dataclasses.replace(mb, **updates["mb"])
    return cfg, hp._replace(**updates["hparams"]), mb


def apply_overrides(cfg: Config, hp: HParams, items: list[str]) -> tuple[Config, HParams]:
    """`apply_sets` for a run without model-based options."""
    cfg, hp, _ = apply_sets(cfg, hp, None, items)
    return cfg, hp


def parse_grid(
    items: list[str], cfg: Config, mb: MBConfig | None = None
) -> tuple[dict[str, list[Any]], dict[str, list[Any]]]:
    """`--grid KEY=V1,V2,...` items -> (static values: Config and MBConfig keys, traced HParams values).

    Static keys make one compile per value; traced keys and the seeds share one vmapped program.
    """
    static: dict[str, list[Any]] = {}
    traced: dict[str, list[Any]] = {}
    for item in items:
        key, text = split_item("--grid", item)
        kind = _kind("--grid", key, text, mb)
        values = [v for v in (text.split(";") if key in TUPLE_KEYS else text.split(",")) if v]
        if not values:
            raise ConfigError(f"--grid {key}= has no values")
        parsed = [parse_value("--grid", key, v, _current(kind, key, cfg, mb)) for v in values]
        (traced if kind == "hparams" else static)[key] = parsed
    return static, traced


def combos(values: dict[str, list[Any]]) -> list[dict[str, Any]]:
    """Every combination of the grid's values, in the order the keys were given."""
    keys = list(values)
    return [dict(zip(keys, vs, strict=True)) for vs in itertools.product(*(values[k] for k in keys))]


def split_static(point: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(Config fields, MBConfig fields) of a static grid point."""
    return (
        {k: v for k, v in point.items() if k not in MB_KEYS},
        {k: v for k, v in point.items() if k in MB_KEYS},
    )


def label_of(point: dict[str, Any]) -> str:
    """A run directory's label for a grid point: `critic_lr=0.001_actor_hidden=64x64`, or "base"."""
    if not point:
        return "base"
    return "_".join(
        f"{k}={v if not isinstance(v, tuple) else 'x'.join(map(str, v))}" for k, v in point.items()
    )
