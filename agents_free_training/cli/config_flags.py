"""Command-line flags generated from the config dataclasses: one flag per field, help from the field's docstring.

Every flag defaults to "unset", so the protocol fills every field you do not give (resolve_config). Errors raised by
the library name fields (`padding_mode='x': ...`); `flag_for_fields` lets the CLI print the flag instead.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import re
import textwrap
from functools import lru_cache
from typing import get_type_hints

from .. import model_config
from ..model_config import ModelConfig
from ..run_config import CHOICES, PROTOCOLS, TrainConfig

MODEL_FIELDS_SET_BY_RUN = {"image_height", "image_width", "num_balls", "seed", "t_ref"}
"""Model fields that follow from the scenes and the run, so they get no flag of their own."""

MODEL_DEST_PREFIX = "model__"
"""argparse dest prefix of model fields (they live in a nested dataclass)."""


def model_choices() -> dict[str, tuple[str, ...]]:
    """ModelConfig fields that take one of a few names, from model_config's constants."""
    names = {"norm": "NORMS", "hourglass_input": "HOURGLASS_INPUTS", "padding_mode": "PADDING_MODES",
             "norm_numerics": "NORM_NUMERICS", "random_share": "RANDOM_SHARES", "random_dist": "RANDOM_DISTS",
             "padding_scope": "PADDING_SCOPES"}
    return {f: tuple(getattr(model_config, c)) for f, c in names.items() if hasattr(model_config, c)}


@lru_cache(maxsize=None)
def field_docs(cls) -> dict[str, str]:
    """Attribute docstrings (the string right under each field) of a dataclass, for --help."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs = {}
    for a, b in zip(body, body[1:]):
        if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(getattr(b, "value", None), ast.Constant):
            docs[a.target.id] = " ".join(str(b.value.value).split())
    return docs


def _shown(value) -> str:
    """A default as --help prints it: what the flag would take (yes/no for a switch, none for unset)."""
    if isinstance(value, bool):
        return "yes" if value else "no"
    if value is None:
        return "none"
    return f"{value:g}" if isinstance(value, float) else str(value)


def default_text(cls, name: str, default_protocol: str = TrainConfig.protocol) -> str:
    """'default: ...' for a field's --help. A field a protocol sets shows each protocol's value, the default
    protocol's first, since the flags themselves default to unset and the protocol fills them."""
    if cls is TrainConfig and name == "protocol":
        return f"default: {default_protocol}"
    own = next(f for f in dataclasses.fields(cls) if f.name == name).default
    if cls is not TrainConfig or not any(name in values for values in PROTOCOLS.values()):
        return f"default: {_shown(own)}"
    by = {p: _shown(values.get(name, own)) for p, values in PROTOCOLS.items()}
    if len(set(by.values())) == 1:
        return f"default: {by[default_protocol]} (every protocol)"
    others = ", ".join(f"{p} {v}" for p, v in by.items() if p != default_protocol)
    return f"default: {default_protocol} {by[default_protocol]}; by --protocol: {others}"


def _optional_str(s: str) -> str | None:
    return None if s.lower() == "none" else s


def _add_field(group, cls, f, dest: str, choices: dict[str, tuple[str, ...]],
               default_protocol: str = TrainConfig.protocol) -> None:
    tp = get_type_hints(cls)[f.name]
    flag = "--" + f.name.replace("_", "-")
    doc = field_docs(cls).get(f.name, "").replace("%", "%%")  # argparse %-formats help text
    help_text = f"{doc} ({default_text(cls, f.name, default_protocol)})".lstrip()
    if tp is bool:
        group.add_argument(flag, dest=dest, action=argparse.BooleanOptionalAction, default=None, help=help_text)
        return
    kw: dict = {"default": None, "help": help_text}
    if f.name in choices:
        kw.update(choices=choices[f.name], metavar="{" + ",".join(choices[f.name]) + "}")
    elif tp in (int, float):
        kw.update(type=tp, metavar=tp.__name__.upper())
    elif tp == (str | None):
        kw.update(type=_optional_str, metavar="DIR")
    elif tp is str:
        kw.update(metavar="TEXT")
    else:
        raise TypeError(f"{cls.__name__}.{f.name}: no command-line form for type {tp}")
    group.add_argument(flag, dest=dest, **kw)


def add_model_arguments(p: argparse.ArgumentParser, skip: tuple[str, ...] = ()) -> None:
    """One flag per ModelConfig knob (those not set by the scenes and the run, and not in `skip`)."""
    m = p.add_argument_group("model (the study's knobs)")
    for f in dataclasses.fields(ModelConfig):
        if f.name not in MODEL_FIELDS_SET_BY_RUN and f.name not in skip:
            _add_field(m, ModelConfig, f, MODEL_DEST_PREFIX + f.name, model_choices())


def add_config_arguments(p: argparse.ArgumentParser, default_protocol: str = TrainConfig.protocol) -> None:
    """One flag per TrainConfig and ModelConfig field (defaults unset: unset fields come from the protocol, which
    is default_protocol when --protocol is not given)."""
    g = p.add_argument_group("run configuration (unset fields come from --protocol)")
    for f in dataclasses.fields(TrainConfig):
        if f.name != "model":
            _add_field(g, TrainConfig, f, f.name, CHOICES, default_protocol)
    add_model_arguments(p)


def overrides_from_args(a: argparse.Namespace) -> dict:
    """The config fields given on the command line, as resolve_config's overrides (model knobs under "model")."""
    train_fields = {f.name for f in dataclasses.fields(TrainConfig)}
    out, model = {}, {}
    for k, v in vars(a).items():
        if v is None:
            continue
        if k.startswith(MODEL_DEST_PREFIX):
            model[k[len(MODEL_DEST_PREFIX):]] = v
        elif k in train_fields:
            out[k] = v
    if model:
        out["model"] = model
    return out


def flag_for_fields(parser: argparse.ArgumentParser) -> dict[str, str]:
    """Field or dest name -> the long flag that sets it, over a parser and its subcommands."""
    out: dict[str, str] = {}
    for action in parser._actions:  # argparse has no public accessor for a parser's actions
        longs = [s for s in action.option_strings if s.startswith("--")]
        if longs:
            name = action.dest[len(MODEL_DEST_PREFIX):] if action.dest.startswith(MODEL_DEST_PREFIX) else action.dest
            out.setdefault(name, longs[0])
    return out


_LEADING_FIELD = re.compile(r"^([a-z_][a-z0-9_]*)=")


def message_for_cli(message: str, flags: dict[str, str]) -> str:
    """`videos=0: ...` -> `--videos 0: ...` when `videos` is a flag of the command (a positional's name is dropped:
    `root='x': ...` -> `'x': ...`); `force=True` in the text -> `--force` where the command has that flag."""
    m = _LEADING_FIELD.match(message)
    if m and m.group(1) in flags:
        flag = flags[m.group(1)]
        message = f"{flag} {message[m.end():]}" if flag else message[m.end():]
    if "force" in flags:
        message = message.replace("force=True", flags["force"]).replace("with force", f"with {flags['force']}")
    return message
