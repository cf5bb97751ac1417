"""Command-line options generated from the config dataclasses of :mod:`ipmap.config`, so that
each setting is declared once: there.

The one spelling rule: a field's option is ``--`` plus its name with ``-`` for ``_`` and the
unit suffix (``_m``, ``_s``, ``_deg``, ``_rad``) dropped; the unit is the option's metavar
instead (``voxel_size_m`` -> ``--voxel-size METRES``). A bool field is a ``--name/--no-name``
pair. The default is the dataclass's, the help its field docstring, the choices its
``Literal`` type, and a given value is range-checked against :data:`ipmap.config.RANGES` with
a one-line error naming the option. Older spellings keep working as hidden aliases.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import re
import sys
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import click
from click.core import ParameterSource

from ipmap.config import choices, problem
from ipmap.errors import ConfigError

#: Unit suffixes of field names (SI names, e.g. ``voxel_size_m``) and the metavar each
#: becomes on the command line.
UNITS = {"m": "METRES", "s": "SECONDS", "deg": "DEGREES", "rad": "RADIANS"}


def flag_name(field: str) -> str:
    """The option of config field ``field`` under the one spelling rule."""
    head, _, unit = field.rpartition("_")
    return "--" + (head if head and unit in UNITS else field).replace("_", "-")


def _unit(field: str) -> str | None:
    head, _, unit = field.rpartition("_")
    return UNITS.get(unit) if head else None


@functools.cache
def _module_docs(path: str) -> dict[str, dict[str, str]]:
    """{class name: {field: docstring}} of a module's source, read with ``ast`` (nothing is
    imported or executed)."""
    tree = ast.parse(Path(path).read_text(encoding="utf-8"))
    out: dict[str, dict[str, str]] = {}
    for node in ast.walk(tree):
        if not isinstance(node, ast.ClassDef):
            continue
        docs = out.setdefault(node.name, {})
        body = node.body
        for stmt, nxt in zip(body, [*body[1:], None], strict=True):
            if (
                isinstance(stmt, ast.AnnAssign)
                and isinstance(stmt.target, ast.Name)
                and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)
            ):
                docs[stmt.target.id] = nxt.value.value
    return out


def field_docs(cls: type) -> dict[str, str]:
    """The field docstrings of dataclass ``cls`` (the string literal after each field), so the
    documentation lives in one place: the config classes themselves."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        path = getattr(sys.modules.get(klass.__module__), "__file__", None)
        if path and Path(path).suffix == ".py":  # no source (a frozen build): no comments
            docs.update(_module_docs(path).get(klass.__name__, {}))
    return docs


def plain(doc: str) -> str:
    """A docstring as one line of plain text (reST markup removed)."""
    doc = re.sub(r":[a-z]+:`~?([^`]+)`", r"\1", doc)
    return " ".join(doc.replace("``", "").split())


# -- value types --------------------------------------------------------------------------
class Numbers(click.ParamType):
    """A tuple of numbers written ``a,b,c`` (or, with ``sep="x"``, ``HxW``)."""

    def __init__(self, kind: type, count: int | None, sep: str = ","):
        self.kind, self.count, self.sep = kind, count, sep
        self.name = f"{count or 'N'} {kind.__name__}s"

    def convert(self, value, param, ctx):
        if isinstance(value, tuple | list):
            return tuple(value)
        text = str(value).strip()
        pattern = r"\s*[,x]\s*|\s+" if self.sep == "x" else r"\s*,\s*|\s+"
        parts = re.split(pattern, text.lower())
        try:
            if "" in parts:  # "1,,2": one typo would shift every later value along
                raise ValueError("empty value")
            out = tuple(self.kind(p) for p in parts)
        except ValueError:
            example = "360x640" if self.sep == "x" else "1,2"
            self.fail(
                f"{text!r}: expected {self.kind.__name__}s separated by "
                f"{self.sep!r}, e.g. {example}",
                param,
                ctx,
            )
        if self.count is not None and len(out) != self.count:
            self.fail(f"expected {self.count} numbers, got {len(out)}", param, ctx)
        if not out:
            self.fail("expected one or more numbers", param, ctx)
        return out

    def text(self, value: tuple) -> str:
        return self.sep.join(str(v) for v in value)

    def get_metavar(self, *args: Any, **kwargs: Any) -> str:
        return self.sep.join(["N"] * self.count) if self.count else "N,N,..."


_SCALAR_TYPES: dict[str, click.ParamType] = {
    "int": click.INT,
    "float": click.FLOAT,
    "str": click.STRING,
}


def _param_type(cls: type, field: dataclasses.Field, sep: str) -> click.ParamType | None:
    """The click type of a field from its annotation; None for a bool (a flag pair)."""
    values = choices(cls, field.name)
    if values is not None:
        return click.Choice([str(v) for v in values])
    annotation = str(field.type)
    parts = [p.strip() for p in re.split(r"\|(?![^\[]*\])", annotation) if p.strip() != "None"]
    if parts == ["bool"]:
        return None
    if len(parts) == 1 and parts[0] in _SCALAR_TYPES:
        return _SCALAR_TYPES[parts[0]]
    m = re.fullmatch(r"tuple\[(int|float)((?:, *(?:int|float))*)(, *\.\.\.)?\]", parts[0])
    if len(parts) == 1 and m:
        kind = int if m.group(1) == "int" else float
        count = None if m.group(3) else 1 + m.group(2).count(",")
        return Numbers(kind, count, sep)
    raise TypeError(
        f"{cls.__name__}.{field.name}: no command-line type for {annotation!r}; pass one in types="
    )


# -- the options --------------------------------------------------------------------------
class ConfigOption(click.Option):
    """An option made from a config field: its help is read from the field docstring only when
    shown (``ipmap --help`` stays fast), and hidden aliases stay out of the help."""

    def __init__(
        self,
        decls: list[str],
        *,
        config_cls: type,
        field: str,
        aliases: tuple[str, ...] = (),
        extra_help: str = "",
        **kwargs: Any,
    ):
        self._lazy_help: str | None = kwargs.pop("help", None)
        super().__init__(decls, **kwargs)
        self.config_cls, self.field, self.aliases = config_cls, field, aliases
        self.extra_help = extra_help

    @property
    def help(self) -> str | None:
        if self._lazy_help is None and hasattr(self, "config_cls"):
            doc = plain(field_docs(self.config_cls).get(self.field, ""))
            self._lazy_help = f"{doc}{self.extra_help}" or None
        return self._lazy_help

    @help.setter
    def help(self, value: str | None) -> None:
        self._lazy_help = value

    def get_help_record(self, ctx: click.Context):
        if not self.aliases:
            return super().get_help_record(ctx)
        opts = self.opts
        self.opts = [o for o in opts if o not in self.aliases]
        try:
            return super().get_help_record(ctx)
        finally:
            self.opts = opts


def config_options(
    cls: type,
    fields: Iterable[str] | None = None,
    *,
    exclude: Iterable[str] = (),
    flags: dict[str, str] | None = None,
    aliases: dict[str, tuple[str, ...]] | None = None,
    types: dict[str, click.ParamType] | None = None,
    metavars: dict[str, str] | None = None,
    shown_defaults: dict[str, str] | None = None,
) -> Callable:
    """A decorator adding one option per field of config class ``cls`` (``fields``: these,
    in this order; default all, less ``exclude``). The parameter is named after the field.
    ``flags``: an option name that does not follow :func:`flag_name` (a field whose name says
    little outside its class, e.g. ``TerrainConfig.mode`` is ``--terrain``); ``aliases``:
    older spellings, accepted but not shown; ``types``/``metavars``: for a field the
    annotation does not describe; ``shown_defaults``: the default to show where it is not
    the dataclass's (the program then chooses it)."""
    all_fields = {f.name: f for f in dataclasses.fields(cls)}
    names = list(fields) if fields is not None else [n for n in all_fields if n not in exclude]
    flags, aliases, types = flags or {}, aliases or {}, types or {}
    metavars, shown_defaults = metavars or {}, shown_defaults or {}
    unknown = {*names, *flags, *aliases, *types, *metavars, *shown_defaults} - set(all_fields)
    if unknown:
        raise TypeError(f"{cls.__name__} has no field {', '.join(sorted(unknown))}")
    defaults = cls()
    opts = []
    for name in names:
        f = all_fields[name]
        flag = flags.get(name, flag_name(name))
        metavar = metavars.get(name) or _unit(name)
        ptype = types.get(name) or _param_type(cls, f, "x" if metavar == "HxW" else ",")
        default = getattr(defaults, name)
        extra = ""
        if name in shown_defaults:
            default, extra = None, f"  [default: {shown_defaults[name]}]"
        kw: dict[str, Any] = {
            "config_cls": cls,
            "field": name,
            "aliases": aliases.get(name, ()),
            "extra_help": extra,
        }
        if ptype is None:  # a bool: --name / --no-name
            decls = [
                f"{flag}/--no-{flag[2:]}",
                *(a if "/" in a else f"{a}/--no-{a[2:]}" for a in aliases.get(name, ())),
            ]
            kw["aliases"] = tuple(a.split("/")[0] for a in decls[1:])
            opt = click.option(
                *decls, name, default=default, show_default=default is True, cls=ConfigOption, **kw
            )
        else:
            if isinstance(ptype, Numbers) and isinstance(default, tuple):
                default = ptype.text(default)
            opt = click.option(
                flag,
                *aliases.get(name, ()),
                name,
                type=ptype,
                default=default,
                show_default=default is not None,
                metavar=metavar,
                cls=ConfigOption,
                **kw,
            )
        opts.append(opt)

    def apply(g: Callable) -> Callable:
        for opt in reversed(opts):
            g = opt(g)
        return g

    return apply


def given_values(cls: type, kw: dict) -> dict[str, Any]:
    """Pop the parameters of config class ``cls``'s fields out of a command's keyword
    arguments; return those the user gave (not defaulted), each checked against its range
    (an error names the option). Outside a command, the values that are not None count as
    given."""
    ctx = click.get_current_context(silent=True)
    out = {}
    for f in dataclasses.fields(cls):
        if f.name not in kw:
            continue
        value = kw.pop(f.name)
        if ctx is None:
            if value is None:
                continue
        elif ctx.get_parameter_source(f.name) in (ParameterSource.DEFAULT, None):
            continue
        wrong = problem(cls, f.name, value)
        if wrong is not None:
            raise ConfigError(f"{option_flag(f.name, ctx) or flag_name(f.name)} {wrong}")
        out[f.name] = value
    return out


def make_config(cls: type, kw: dict, base: Any = None) -> Any:
    """``base`` (default ``cls()``) with the options given for ``cls``'s fields applied."""
    return dataclasses.replace(base if base is not None else cls(), **given_values(cls, kw))


def option_flag(name: str, ctx: click.Context | None = None) -> str | None:
    """The primary spelling of the current command's option whose parameter is ``name``."""
    ctx = ctx or click.get_current_context(silent=True)
    if ctx is None:
        return None
    for p in ctx.command.params:
        if isinstance(p, click.Option) and p.name == name:
            shown = [o for o in p.opts if o not in getattr(p, "aliases", ())]
            return shown[0] if shown else p.opts[0]
    return None


def cli_spelling(name: str, *value: Any) -> str | None:
    """How the CLI spells a setting named in an error (see :func:`ipmap.errors.setting`):
    the current command's option, with the value as it is typed (``--overwrite``,
    ``--no-tsdf``, ``--time-source log``); None (the API's ``name=value``) when the command
    has no option for it (it came from a config or project file)."""
    ctx = click.get_current_context(silent=True)
    flag = option_flag(name, ctx)
    if flag is None:
        return None
    if not value or value[0] is True:
        return flag
    v = value[0]
    if v is False:
        param = next(p for p in ctx.command.params if p.name == name)  # type: ignore[union-attr]
        return param.secondary_opts[0] if getattr(param, "secondary_opts", None) else None
    if isinstance(v, list):
        return f"{flag} {','.join(map(str, v))}"
    return f"{flag} {v}"


def option_fields(command: click.Command) -> dict[type, set[str]]:
    """{config class: the fields that have an option} of a command."""
    out: dict[type, set[str]] = {}
    for p in command.params:
        if isinstance(p, ConfigOption):
            out.setdefault(p.config_cls, set()).add(p.field)
    return out


__all__ = [
    "UNITS",
    "ConfigOption",
    "Numbers",
    "cli_spelling",
    "config_options",
    "field_docs",
    "flag_name",
    "given_values",
    "make_config",
    "option_fields",
    "option_flag",
    "plain",
]
